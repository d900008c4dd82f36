"""The Rerun recording read back, its durability under SIGINT and SIGTERM, and the PNG figures."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import require_tool
from csvfiles import read_rows
from harness.cli import main
from harness.recording import SAMPLE_SIGNALS, STEP_SIGNALS
from lkfmu.scenario import resolve_scenario


def read_rrd(path: Path) -> dict:
    """entity path -> {column name: list of values} over all chunks, the chunks' row counts per
    entity, and the store entries."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    entities: dict[str, dict[str, list]] = {}
    chunk_rows: dict[str, list[int]] = {}
    for chunk in reader.stream():
        table = chunk.to_record_batch()
        chunk_rows.setdefault(str(chunk.entity_path), []).append(table.num_rows)
        columns = entities.setdefault(str(chunk.entity_path), {})
        for name in table.schema.names:
            if name in ("log_time", "rerun.controls.RowId"):
                continue
            column = table.column(name)
            values = column.cast("int64").to_pylist() if name in ("sim_time", "step") else column.to_pylist()
            columns.setdefault(name, []).extend(values)
    return {"entities": entities, "chunk_rows": chunk_rows, "recordings": reader.recordings(),
            "blueprints": reader.blueprints()}


def texts(entity: dict, column: str) -> list[str]:
    """The strings of a text column (one list per row)."""
    return [value for row in entity[column] for value in row]


def _scalars(entity: dict) -> np.ndarray:
    order = np.argsort(entity["step"], kind="stable")
    return np.array([v[0] for v in entity["Scalars:scalars"]])[order], np.array(entity["sim_time"])[order] * 1e-9


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "run"
    assert main(["simulate", "table4", "--out", str(out), "--plot", "--quiet"]) == 0
    return out, read_rrd(out / "run.rrd")


def test_the_recording_holds_the_world_signals_events_and_texts(run):
    _, rrd = run
    entities = set(rrd["entities"])
    expected = {"/world/road/centre", "/world/road/ideal_line", "/world/road/lane_margins", "/world/obstacles",
                "/world/vehicle/footprint", "/world/vehicle/cog", "/events", "/scenario", "/evaluation",
                "/signals/speed/vmax", "/signals/slip/limit_upper", "/signals/slip/limit_lower"}
    expected |= {f"/{e}" for e in STEP_SIGNALS.values()} | {f"/{e}" for e in SAMPLE_SIGNALS.values()}
    assert expected <= entities, expected - entities
    assert [r.application_id for r in rrd["recordings"]] == ["lkfmu"]
    assert rrd["blueprints"], "the layout is stored in the file"


def _blueprint_views(path: Path) -> dict:
    """View name -> contents queries, from the blueprint stored in a recording."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    names, queries = {}, {}
    for chunk in reader.stream(store=reader.blueprints()[0]):
        table = chunk.to_record_batch()
        view = str(chunk.entity_path).split("/")[2] if str(chunk.entity_path).startswith("/view/") else None
        if "ViewBlueprint:display_name" in table.schema.names:
            names[view] = table.column("ViewBlueprint:display_name").to_pylist()[0][0]
        if "ViewContents:query" in table.schema.names:
            queries[view] = table.column("ViewContents:query").to_pylist()[0]
    return {names[view]: queries.get(view) for view in names}


def test_the_stored_layout_pairs_the_papers_figures(run):
    out, _ = run
    views = _blueprint_views(out / "run.rrd")
    assert {"X-Y path", "Vehicle", "Events", "Cost (eq. 25)", "Orientation error and deviation",
            "Steering angle", "Braking ratio", "Front and rear slip angles", "Sample length dt",
            "Speed and vmax", "Risk", "Scenario", "Evaluation"} <= set(views)
    # the trail view shows the CoG history but not every past footprint
    assert views["X-Y path"] == ["+ $origin/**", "- /world/vehicle/footprint"]


def test_timelines_and_values_equal_the_csv_files(run):
    out, rrd = run
    steps, samples = read_rows(out / "timeseries.csv"), read_rows(out / "samples.csv")
    entities = rrd["entities"]
    for column, entity in STEP_SIGNALS.items():
        values, times = _scalars(entities[f"/{entity}"])
        assert len(values) == len(steps)
        expected = np.array([float(row[column]) for row in steps])
        expected[~np.isfinite(expected)] = np.nan
        np.testing.assert_array_equal(values, expected)
        np.testing.assert_allclose(times, [float(row["time"]) for row in steps], atol=1e-9)
    assert sorted(entities["/signals/errors/lateral_deviation"]["step"]) == list(range(len(steps)))
    for column, entity in SAMPLE_SIGNALS.items():
        values, times = _scalars(entities[f"/{entity}"])
        assert len(values) == len(samples)
        np.testing.assert_array_equal(values, [float(row[column]) for row in samples])
    footprints = entities["/world/vehicle/footprint"]
    assert len(footprints["sim_time"]) == len(steps)


@pytest.mark.parametrize("paced", [False, True])
def test_rows_go_out_in_full_batches(tmp_path, paced):
    # rerun's file encoder keeps an index entry per chunk until the file closes: a long run's
    # memory grows with the number of chunks, so every chunk but the last holds a full batch;
    # a paced loop's recorder sends them from a thread of its own, the same rows
    from harness.recording import RerunRecorder
    from harness.rundir import RunFiles
    from lkfmu.simulation import run_closed_loop

    batch = 1000
    scenario = resolve_scenario("table4")
    files = RunFiles(tmp_path / "run", "")
    recorder = RerunRecorder(tmp_path / "run.rrd", scenario, "", batch_rows=batch, paced=paced)
    run_closed_loop(scenario, sinks=[files, recorder])
    files.close()
    recorder.close()
    rrd = read_rrd(tmp_path / "run.rrd")
    counts = {"step": len(read_rows(tmp_path / "run" / "timeseries.csv")),
              "sample": len(read_rows(tmp_path / "run" / "samples.csv"))}
    assert counts["step"] > 2 * batch
    for kind, entities in (("step", [*STEP_SIGNALS.values(), "world/vehicle/footprint", "world/vehicle/cog"]),
                           ("sample", SAMPLE_SIGNALS.values())):
        full, last = divmod(counts[kind], batch)
        expected = [batch] * full + ([last] if last else [])
        for entity in entities:
            static = [1] if entity.startswith("world/") else []  # the vehicle's colours, logged once
            assert sorted(rrd["chunk_rows"][f"/{entity}"]) == sorted(static + expected), entity
    deviation, times = _scalars(rrd["entities"]["/signals/errors/lateral_deviation"])
    rows = read_rows(tmp_path / "run" / "timeseries.csv")
    assert np.array_equal(deviation, [float(row["lateral_deviation"]) for row in rows])
    assert np.allclose(times, [float(row["time"]) for row in rows], rtol=0, atol=1e-9)


def test_a_paced_recorder_whose_send_failed_says_so_when_it_closes(tmp_path):
    from harness.recording import RerunRecorder

    def broken(*args):
        raise OSError("disk full")
    recorder = RerunRecorder(tmp_path / "run.rrd", resolve_scenario("straight_3"), "", batch_rows=10, paced=True)
    recorder._send = broken
    for k in range(25):
        recorder.add_step({name: float(k) for name in recorder.step_rows.index})
    with pytest.raises(OSError, match="disk full"):
        recorder.close()
    assert recorder.closed and recorder.stream is None


def test_the_evaluation_names_the_recording_and_is_stored_in_it(run):
    out, rrd = run
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert evaluation["recording"]["recording_id"] == rrd["recordings"][0].recording_id
    text = texts(rrd["entities"]["/evaluation"], "TextDocument:text")[0]
    assert f'"rms_lateral_deviation": {evaluation["metrics"]["rms_lateral_deviation"]}' in text
    assert "table4" in texts(rrd["entities"]["/scenario"], "TextDocument:text")[0]
    events = texts(rrd["entities"]["/events"], "TextLog:text")
    assert "scenario table4 started" in events[0] and "ended: completed" in events[-1]
    assert any("lane departure" in e for e in events)


def test_the_figures_exist_decode_and_are_not_blank(run):
    from matplotlib.image import imread

    out, _ = run
    for name in ("path", "cost", "errors", "commands", "slip", "sample_length"):
        image = imread(out / f"{name}.png")
        assert image.shape[0] > 200 and image.shape[1] > 400
        assert image[..., :3].std() > 0.05, name  # more than a blank canvas


LONG = """
name = "long"
[road]
type = "straight"
[initial]
vx = 6.0
y = 0.5
[controller]
n_divisions = 2000
vmax = 6.0
weights = [0.75, 0.45, 0.1, 0.1]
[simulation]
t_end = 300.0
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_run_leaves_a_complete_recording(tmp_path, signum):
    rerun = require_tool("rerun", "verifies the .rrd (rerun-sdk's CLI)")
    # the CLI sends usage data unless opted out (it is on CI): a test sends nothing off this machine
    subprocess.run([rerun, "analytics", "disable"], capture_output=True, timeout=60)
    scenario = tmp_path / "long.toml"
    scenario.write_text(LONG)
    out = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "harness.cli", "simulate", str(scenario), "--out", str(out),
                                "--quiet"], cwd=Path(__file__).parents[1], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline:  # interrupt well into the run
        if (out / "samples.csv").exists() and len((out / "samples.csv").read_text().splitlines()) > 300:
            break
        time.sleep(0.2)
    process.send_signal(signum)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err[-2000:]
    done = subprocess.run([rerun, "rrd", "verify", str(out / "run.rrd")], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert evaluation["status"] == "interrupted"
    steps = read_rows(out / "timeseries.csv")
    rrd = read_rrd(out / "run.rrd")
    assert len(rrd["entities"]["/signals/errors/lateral_deviation"]["step"]) == len(steps) > 1000
    assert float(steps[-1]["time"]) < 300.0
    assert any("interrupted" in e for e in texts(rrd["entities"]["/events"], "TextLog:text"))


def test_view_without_a_display_says_what_to_run(run, capsys, monkeypatch):
    out, _ = run
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(out)]) == 0
    assert f"rerun {out / 'run.rrd'}" in capsys.readouterr().out
    assert main(["view", str(out.parent / "nowhere")]) == 2


def test_recordings_in_one_process_each_carry_the_layout_and_leave_no_threads(run, tmp_path):
    """A long-lived process (a sweep, a notebook) records run after run: each file has its own
    recording and the layout, and the SDK's stream threads go with each closed recorder."""
    import os

    from harness.recording import RerunRecorder

    def threads():
        return len(os.listdir("/proc/self/task"))

    scenario = resolve_scenario("straight_3")
    recorder = RerunRecorder(tmp_path / "warm.rrd", scenario, "")
    recorder.finish({})
    before = threads()
    for k in range(3):
        recorder = RerunRecorder(tmp_path / f"{k}.rrd", scenario, "", paced=k == 1)  # a paced one's sender too
        recorder.finish({"run": k})
    assert threads() == before
    files = [read_rrd(tmp_path / f"{k}.rrd") for k in range(3)]
    assert all(len(rrd["recordings"]) == 1 and rrd["blueprints"] for rrd in files)
    assert len({str(rrd["recordings"][0]) for rrd in files}) == 3
    assert _blueprint_views(tmp_path / "2.rrd") == _blueprint_views(run[0] / "run.rrd")
