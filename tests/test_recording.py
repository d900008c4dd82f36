"""The Rerun recording read back, its durability under SIGINT and SIGTERM, and the PNG figures."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import require_files, require_tool
from csvfiles import read_rows
from harness.cli import main
from harness.recording import RISK_TIME_CLIP, SAMPLE_SIGNALS, STEP_SIGNALS
from lkfmu.scenario import resolve_scenario
from lkfmu.trace import STEP_COLUMNS


def read_rrd(path: Path) -> dict:
    """entity path -> {column name: list of values} over all chunks (`row_id`: the rows' RowIds,
    which order them as they were logged), the chunks' row counts per entity, and the store entries."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    entities: dict[str, dict[str, list]] = {}
    chunk_rows: dict[str, list[int]] = {}
    for chunk in reader.stream():
        table = chunk.to_record_batch()
        chunk_rows.setdefault(str(chunk.entity_path), []).append(table.num_rows)
        columns = entities.setdefault(str(chunk.entity_path), {})
        for name in table.schema.names:
            if name == "log_time":
                continue
            column = table.column(name)
            values = column.cast("int64").to_pylist() if name in ("sim_time", "step") else column.to_pylist()
            columns.setdefault("row_id" if name == "rerun.controls.RowId" else name, []).extend(values)
    return {"entities": entities, "chunk_rows": chunk_rows, "recordings": reader.recordings(),
            "blueprints": reader.blueprints()}


def texts(entity: dict, column: str) -> list[str]:
    """The strings of a text column (one list per row)."""
    return [value for row in entity[column] for value in row]


def events(rrd: dict) -> list[tuple[float, str, str, str]]:
    """(time, source, level, text) of every event, in time order, those at one time in the order
    they were logged (their RowIds), as the viewer lists them."""
    rows = []
    for path, entity in rrd["entities"].items():
        if path.startswith("/events/"):
            rows += [(time * 1e-9, row_id, path.removeprefix("/events/"), level[0], text[0]) for time, row_id, level, text
                     in zip(entity["sim_time"], entity["row_id"], entity["TextLog:level"], entity["TextLog:text"])]
    return [(time, *rest) for time, _, *rest in sorted(rows, key=lambda row: row[:2])]


def stored_evaluation(path) -> str:
    """The evaluation panel's text of a recording that stores one layout."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert len(reader.blueprints()) == 1
    (text,) = [chunk.to_record_batch().column("TextDocument:text").to_pylist()[0][0]
               for chunk in reader.stream() if str(chunk.entity_path) == "/evaluation"]
    return text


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
    expected = {"/world", "/world/road/centre", "/world/road/ideal_line", "/world/road/lane_margins",
                "/world/obstacles", "/world/obstacles/labels", "/world/vehicle/footprint", "/world/vehicle/footprints",
                "/world/vehicle/cog", "/world/follow", "/events/run", "/events/lane_departure", "/scenario",
                "/evaluation", "/signals/speed/vmax", "/signals/slip/limit_upper", "/signals/slip/limit_lower",
                "/signals/steering/bound_lower", "/signals/steering/bound_upper", "/signals/braking/bound_lower",
                "/signals/braking/bound_upper", "/signals/risk_distance/lane_limit", "/signals/risk_distance/contact"}
    expected |= {f"/{e}" for e in STEP_SIGNALS.values()} | {f"/{e}" for e in SAMPLE_SIGNALS.values()}
    assert expected <= entities, expected - entities
    assert [r.application_id for r in rrd["recordings"]] == ["lkfmu"]
    assert rrd["blueprints"], "the layout is stored in the file"


def stored_layout(path: Path) -> dict:
    """The layout stored in a recording, read back from its blueprint store: view name -> {the
    view's fields and properties, "Archetype:field" -> value}, and the panels under their paths."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    (store,) = reader.blueprints()  # one layout, stored when the recording closed
    fields: dict[str, dict] = {}
    for chunk in reader.stream(store=store):
        table = chunk.to_record_batch()
        entry = fields.setdefault(str(chunk.entity_path), {})
        for name in table.schema.names:
            if ":" in name:
                value = table.column(name).to_pylist()[-1]
                entry[name] = value[0] if isinstance(value, list) and len(value) == 1 else value
    layout = {path: entry for path, entry in fields.items() if not path.startswith("/view/")}
    for path, entry in fields.items():
        if path.startswith("/view/") and "ViewBlueprint:display_name" in entry:
            properties = {key: value for other, more in fields.items() if other.startswith(path + "/")
                          for key, value in more.items()}
            layout[entry["ViewBlueprint:display_name"]] = {**entry, **properties}
    return layout


def view(layout: dict, prefix: str) -> dict:
    """The one view whose name starts with `prefix`."""
    (name,) = [name for name in layout if name.startswith(prefix)]
    return layout[name]


def test_the_stored_layout_opens_on_the_whole_run_framed_on_the_path(run):
    out, rrd = run
    layout = stored_layout(out / "run.rrd")
    steps = read_rows(out / "timeseries.csv")
    assert layout["/time_panel"]["TimePanelBlueprint:timeline"] == "sim_time"
    assert layout["/time_panel"]["TimePanelBlueprint:play_state"] == 3  # following: the cursor at the end
    path = view(layout, "X-Y path")
    assert path["ViewContents:query"] == ["+ /world/**", "- /world/vehicle/footprint"]
    # the trail: everything up to the cursor, on both timelines
    assert path["VisibleTimeRanges:ranges"] == [{"timeline": timeline, "range": {"start": None, "end": 0}}
                                                for timeline in ("sim_time", "step")]
    # framed on the region travelled (in the world's frame: Y flipped, so that it points up)
    bounds = path["VisualBounds2D:range"]
    x, y = np.array([float(r["X"]) for r in steps]), np.array([float(r["Y"]) for r in steps])
    assert bounds["x_range"][0] <= x.min() < x.max() <= bounds["x_range"][1]
    assert bounds["x_range"][1] - bounds["x_range"][0] < 1.5 * (x.max() - x.min()) + 10  # not the whole road
    scale = rrd["entities"]["/world"]["Transform3D:scale"][-1][0]
    assert scale[0] == 1 and scale[1] < 0
    assert bounds["y_range"][0] <= scale[1] * y.max() < scale[1] * y.min() <= bounds["y_range"][1]
    follow = layout["Following the car"]
    assert follow["ViewBlueprint:space_origin"] == "world/follow"
    assert follow["VisualBounds2D:range"]["x_range"] == [-12.0, 12.0]
    events = layout["Events"]["TextLogColumns:text_log_columns"]
    assert [column["kind"] for column in events if column["visible"]] == [2, 1, 3]  # level, source, message
    scenario = resolve_scenario("table4")
    plots = {name: fields for name, fields in layout.items() if fields.get("ViewBlueprint:class_identifier") == "TimeSeries"}
    assert len(plots) == 10 and all("[" in name for name in plots)  # every plot names its unit
    for fields in plots.values():  # the whole run on every time axis, linked
        assert fields["TimeAxis:link"] == 2 and fields["TimeAxis:view_range"] == {"start": None, "end": None}
    steering = view(layout, "Steering angle")["ScalarAxis:range"]
    assert steering[0] < scenario.controller.delta_bounds[0] < scenario.controller.delta_bounds[1] < steering[1]
    speed = view(layout, "Speed")["ScalarAxis:range"]
    speeds = [float(r["speed"]) for r in steps]
    assert speed[0] < min(speeds) < max(speeds) < speed[1]
    risk = view(layout, "Risk: times")["ScalarAxis:range"]
    assert risk[0] <= 0 and RISK_TIME_CLIP < risk[1]


def test_series_carry_units_styles_and_bounds(run):
    _, rrd = run
    entities = rrd["entities"]
    style = {path: entity for path, entity in entities.items() if "SeriesLines:names" in entity}
    assert all("[" in texts(entity, "SeriesLines:names")[0] for entity in style.values())
    held = {path for path, entity in style.items() if entity.get("SeriesLines:interpolation_mode") == [[2]]}
    assert {"/signals/steering/commanded", "/signals/braking/commanded", "/signals/sample_length/dt"} <= held
    assert "/signals/steering/applied" not in held
    colours = {path: entity["SeriesLines:colors"][0][0] for path, entity in style.items()}
    assert colours["/signals/steering/commanded"] != colours["/signals/steering/applied"]
    assert len({colours[f"/signals/cost/{part}"] for part in ("C", "position", "orientation", "speed", "slip")}) == 5
    scenario = resolve_scenario("table4")
    for side, value in zip(("lower", "upper"), scenario.controller.delta_bounds):
        bound, times = _scalars(entities[f"/signals/steering/bound_{side}"])
        assert set(bound) == {value} and times.min() == 0 and times.max() > 1.9


def test_timelines_and_values_equal_the_csv_files(run):
    out, rrd = run
    steps, samples = read_rows(out / "timeseries.csv"), read_rows(out / "samples.csv")
    entities = rrd["entities"]
    for column, entity in STEP_SIGNALS.items():
        values, times = _scalars(entities[f"/{entity}"])
        assert len(values) == len(steps)
        expected = np.array([float(row[column]) for row in steps])
        if column in ("tlc", "ttc"):
            expected = np.minimum(expected, RISK_TIME_CLIP)
        expected[~np.isfinite(expected)] = np.nan
        np.testing.assert_array_equal(values, expected)
        np.testing.assert_allclose(times, [float(row["time"]) for row in steps], atol=1e-9)
    assert sorted(entities["/signals/deviation/lateral_deviation"]["step"]) == list(range(len(steps)))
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
            # and its style (colours, name, radii), logged once
            assert sorted(rrd["chunk_rows"][f"/{entity}"]) == sorted([1] + expected), entity
    deviation, times = _scalars(rrd["entities"]["/signals/deviation/lateral_deviation"])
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
        recorder.add_steps(np.full((1, len(STEP_COLUMNS)), float(k)))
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
    log = events(rrd)
    assert log[0][1:] == ("run", "INFO", "scenario table4 started") and log[-1][1:] == (
        "run", "INFO", "scenario table4 ended: completed")
    assert any(source == "lane_departure" and level == "WARN" and text.startswith("lane departure: footprint")
               for _, source, level, text in log)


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
    while time.time() < deadline:  # interrupt well into the run (60 samples of its 300 s: rrd verify's
        # time grows faster than the file, 2 minutes at 300 samples), and soon after: polled every 0.2 s, the
        # signal landed at up to 27,000 steps, whose verify took 20-26 s of CPU (docs/performance-tests.md)
        if (out / "samples.csv").exists() and len((out / "samples.csv").read_text().splitlines()) > 60:
            break
        time.sleep(0.02)
    process.send_signal(signum)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err[-2000:]
    done = subprocess.run([rerun, "rrd", "verify", str(out / "run.rrd")], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert evaluation["status"] == "interrupted"
    steps = read_rows(out / "timeseries.csv")
    rrd = read_rrd(out / "run.rrd")
    assert len(rrd["entities"]["/signals/deviation/lateral_deviation"]["step"]) == len(steps) > 1000
    assert float(steps[-1]["time"]) < 300.0
    assert any("interrupted" in text for *_, text in events(rrd))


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
    def kinds(layout):
        return sorted(fields["ViewBlueprint:class_identifier"] for name, fields in layout.items() if name[0] != "/")
    assert kinds(stored_layout(tmp_path / "2.rrd")) == kinds(stored_layout(run[0] / "run.rrd"))


def test_a_run_recorded_after_another_stores_what_a_process_of_its_own_stores(run, tmp_path):
    """The layout's rows are built once a process (each run's titles, legends, ranges and bounds
    put in), the series' styles once for each set of series and bounds, the world once for each
    road: a run on another road, without obstacles, recorded after table4's in this process
    stores the layout, styles and world that a process of its own stores for it."""
    def views(path):  # view name -> fields, and the panels; the containers' ids differ by process
        return {name: fields for name, fields in stored_layout(path).items()
                if not name.startswith(("/container/", "/viewport"))}

    def statics(path):  # the series' styles and the world's road and obstacles, by entity, RowIds aside
        return {entity: {name: values for name, values in columns.items() if name != "row_id"}
                for entity, columns in read_rrd(path)["entities"].items()
                if "SeriesLines:names" in columns or entity.startswith(("/world/road/", "/world/obstacles"))}

    assert main(["simulate", "straight_3", "--out", str(tmp_path / "after"), "--quiet"]) == 0
    subprocess.run([sys.executable, "-m", "harness.cli", "simulate", "straight_3", "--out", str(tmp_path / "alone"),
                    "--quiet"], check=True, capture_output=True)
    after, alone = tmp_path / "after" / "run.rrd", tmp_path / "alone" / "run.rrd"
    assert views(after) == views(alone)
    assert view(views(after), "X-Y path")["VisualBounds2D:range"] != view(views(run[0] / "run.rrd"), "X-Y path")[
        "VisualBounds2D:range"]
    assert statics(after) == statics(alone)
    obstacles = {"/signals/risk_time/time_to_collision", "/signals/risk_distance/contact", "/world/obstacles"}
    assert obstacles <= set(statics(run[0] / "run.rrd")) and not obstacles & set(statics(after))
    assert statics(after)["/world/road/centre"] != statics(run[0] / "run.rrd")["/world/road/centre"]


def _like(image: np.ndarray, colour, tolerance: float) -> np.ndarray:
    """Pixels of about the colour's hue (shading darkens it): RGB (H, W, 3) in 0-255."""
    colour = np.array(colour[:3], float)
    brightness = image.sum(-1, keepdims=True) / max(colour.sum(), 1)
    return (np.abs(image - colour * brightness).max(-1) < tolerance) & (brightness[..., 0] > 0.4)


def test_the_viewer_draws_the_trail_where_the_run_went_with_y_up(run, tmp_path):
    """Rendered by rerun's own viewer, headless (software Vulkan will do), as it opens: along
    the CoG path, mapped into the path view by the stored framing, lie the trail's pixels; the
    mirror image (Y down) misses them. The steering plot shows its commanded series."""
    from matplotlib.image import imread

    from harness.recording import COMMANDED_COLOUR, TRAIL_COLOUR, screenshot

    require_tool("rerun", "the viewer (rerun-sdk's CLI)")
    require_files("/usr/share/vulkan/icd.d/*.json", "a Vulkan driver for the viewer (Debian: mesa-vulkan-drivers)")
    out, rrd = run
    layout = stored_layout(out / "run.rrd")
    path = next(name for name in layout if name.startswith("X-Y path"))
    steering = next(name for name in layout if name.startswith("Steering angle"))
    shots = screenshot(out / "run.rrd", tmp_path / "viewer.png", views=(path, steering))
    image = imread(shots[path])[..., :3] * 255
    height, width = image.shape[:2]
    bounds = layout[path]["VisualBounds2D:range"]
    (x0, x1), (y0, y1) = bounds["x_range"], bounds["y_range"]
    scale = min(width / (x1 - x0), height / (y1 - y0))  # the bounds fit the view, aspect kept, centred
    flip = rrd["entities"]["/world"]["Transform3D:scale"][-1][0][1]
    steps = read_rows(out / "timeseries.csv")[::40]
    x, y = np.array([float(r["X"]) for r in steps]), np.array([float(r["Y"]) for r in steps])
    trail = _like(image, TRAIL_COLOUR, 45)

    def hits(world_y):
        columns = np.round(width / 2 + (x - (x0 + x1) / 2) * scale).astype(int)
        rows = np.round(height / 2 + (world_y - (y0 + y1) / 2) * scale).astype(int)
        return np.mean([trail[max(r - 3, 0):r + 4, max(c - 3, 0):c + 4].any() for r, c in zip(rows, columns)])

    assert hits(flip * y) > 0.9, "the trail is not where the run went"
    assert hits(-flip * y) < 0.5, "the mirror image matches as well: Y is not told apart"
    assert trail.sum() > 5 * len(steps)
    plot = imread(shots[steering])[..., :3] * 255
    assert _like(plot, COMMANDED_COLOUR, 45).sum() > 200, "no commanded steering drawn"


def test_a_plant_nodes_recording_has_the_layout_its_steps_and_its_source(tmp_path):
    """A bus node records from a paced loop: the plant has steps but no samples; its events
    come from `plant`. The layout frames what it has."""
    from harness.recording import RerunRecorder
    from lkfmu.simulation import run_closed_loop
    from lkfmu.trace import Trace

    scenario = resolve_scenario("straight_3")
    steps = [row for _, row in zip(range(500), run_closed_loop(scenario).trace.steps)]
    recorder = RerunRecorder(tmp_path / "run.rrd", scenario, "", batch_rows=128, paced=True)
    trace = Trace(scenario, [recorder])
    trace.event(0.0, "info", "plant: scenario straight_3, vehicle vehicle.fmu")
    for start in range(0, len(steps), 7):  # blocks of rows across the batches' ends
        recorder.add_steps(np.array([[row[name] for name in STEP_COLUMNS] for row in steps[start:start + 7]], dtype=float))
    recorder.finish({"scenario": "straight_3", "status": "completed", "success": True})
    rrd, layout = read_rrd(tmp_path / "run.rrd"), stored_layout(tmp_path / "run.rrd")
    assert events(rrd) == [(0.0, "plant", "INFO", "plant: scenario straight_3, vehicle vehicle.fmu")]
    assert len(rrd["entities"]["/signals/speed/speed"]["step"]) == len(steps)
    x = [row["X"] for row in steps]
    bounds = view(layout, "X-Y path")["VisualBounds2D:range"]["x_range"]
    assert bounds[0] <= min(x) < max(x) <= bounds[1]
    assert "ScalarAxis:range" not in view(layout, "Cost")  # no samples: the viewer's own range
    assert texts(rrd["entities"]["/evaluation"], "TextDocument:text")[0].startswith("# Verdict: Success")
