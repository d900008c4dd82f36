"""Run files that cannot be written: one line naming the file, exit 2, what was written kept and
every other sink closed (harness/rundir.py RunFilesError, harness/cli/common.py execute); rows
kept until their text is made; cells csv_text hands to csv.writer."""

import csv
import io
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harness import rundir
from harness.rundir import RunFiles, csv_text
from lkfmu.trace import STEP_COLUMNS
from test_recording import read_rrd

ROOT = Path(__file__).parents[1]
FULL = Path("/dev/full")  # every write: ENOSPC, as on a full disk


def _lkfmu(*args, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "harness.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=900, env={**os.environ, "PYTHONPATH": str(ROOT)})


@pytest.mark.skipif(not FULL.exists(), reason="no /dev/full on this system")
def test_a_full_disk_mid_run_ends_in_one_line_keeps_the_rows_and_closes_the_recording(tmp_path):
    """events.log on a full disk (a link to /dev/full): the first event, written once the run
    has started, fails; the run says so in one line naming the file, exits 2, and keeps its
    folder: the CSV headers, the scenario and a recording that reads back with the scenario."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "events.log").symlink_to(FULL)
    done = _lkfmu("simulate", "table4", "--out", str(out), "--quiet", cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "events.log" in lines[0] and "No space left on device" in lines[0], done.stderr
    assert (out / "timeseries.csv").read_text().splitlines()[0].split(",") == list(STEP_COLUMNS)
    assert (out / "scenario.toml").read_text() == (ROOT / "lkfmu" / "scenarios" / "table4.toml").read_text()
    rrd = read_rrd(out / "run.rrd")  # closed although the run files' sink failed first
    assert "/scenario" in rrd["entities"] and rrd["blueprints"]
    assert not (out / "evaluation.json").exists()


def test_an_evaluation_that_cannot_be_written_is_said_in_one_line(tmp_path):
    """evaluation.json is a folder: the run's rows are all written, then one line names the
    file, exit 2, the run's files stay."""
    out = tmp_path / "run"
    (out / "evaluation.json").mkdir(parents=True)
    done = _lkfmu("simulate", "table4", "--out", str(out), "--quiet", "--no-recording", cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert "evaluation.json: cannot write the run's files" in line
    rows = (out / "timeseries.csv").read_text().splitlines()
    assert float(rows[-1].split(",")[0]) == pytest.approx(2.0, abs=0.01)  # table4's 2 s, to its end
    assert "ended" in (out / "events.log").read_text().splitlines()[-1]


def test_an_out_folder_that_cannot_be_made_is_said_in_one_line(tmp_path):
    """--out below a regular file: no traceback, one line naming the folder, exit 2."""
    (tmp_path / "file").write_text("")
    done = _lkfmu("simulate", "table4", "--out", str(tmp_path / "file" / "run"), "--quiet", cwd=tmp_path)
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()
    assert line == f"lkfmu: error: --out {tmp_path / 'file' / 'run'}: {tmp_path / 'file'} is not a folder"


def test_rows_whose_text_was_interrupted_are_written_at_close(tmp_path, monkeypatch):
    """A signal's exception while a block's text is made (a second Ctrl-C raises at once)
    leaves the rows kept: close writes them, once."""
    files = RunFiles(tmp_path, "")
    rows = np.arange(3 * len(STEP_COLUMNS), dtype=float).reshape(3, -1)
    files.add_steps(rows)
    files.add_samples([])
    made = rundir.csv_lines

    def interrupted(block):
        monkeypatch.setattr(rundir, "csv_lines", made)
        raise KeyboardInterrupt

    monkeypatch.setattr(rundir, "csv_lines", interrupted)
    with pytest.raises(KeyboardInterrupt):
        files.flush()
    files.close()
    written = (tmp_path / "timeseries.csv").read_text().splitlines()[1:]
    assert written == made(rows).splitlines()


def test_integers_beyond_64_bits_are_written_as_csv_writer_does():
    cells = [[2**63, -2**63 - 1, 1.5, "word"], [2**63 - 1, -2**63, 0.0, "x"]]
    expected = io.StringIO()
    csv.writer(expected).writerows(cells)
    assert csv_text([list(row) for row in cells]) == expected.getvalue()


def _files(folder: Path) -> dict:
    """Every file below `folder` by its relative path, with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_second_run_into_a_used_out_is_refused_before_any_work_and_the_first_run_stays(tmp_path, capsys):
    """A --out that holds a run (any run file, also a --nodes run's ecu/ or plant/) is refused by
    every command that writes a run directory: exit 2, one line naming the folder and the file
    found, nothing built, the first run's files as they were. An empty folder takes a run."""
    from harness.cli import main

    first = tmp_path / "first"
    assert main(["simulate", "straight_3", "--out", str(first), "--quiet"]) == 0
    capsys.readouterr()
    before = _files(first)
    assert {"run.rrd", "scenario.toml", "evaluation.json"} <= set(before)
    nodes = tmp_path / "nodes"
    (nodes / "plant").mkdir(parents=True)
    (nodes / "plant" / "run.rrd").write_bytes(b"a node's recording")
    fmu_dir = tmp_path / "fmu"
    bus = ["--can", "virtual:run10"]
    for folder, found in ((first, "scenario.toml"), (nodes, "plant/run.rrd")):
        for command in (["simulate", "straight_6", "--no-recording"],
                        ["run", "straight_6", "--fmu-dir", str(fmu_dir), "--stop-time", "0.5"],
                        ["run", "straight_6", "--nodes", "--can", "virtual", "--fmu-dir", str(fmu_dir)],  # no bus opened
                        ["ecu", "straight_6", *bus], ["plant", "straight_6", *bus, "--fmu-dir", str(fmu_dir)]):
            assert main([*command, "--out", str(folder), "--quiet"]) == 2, command
            (line,) = capsys.readouterr().err.splitlines()
            assert line == f"lkfmu: error: {folder}: holds a run already ({found}); use a new --out", command
    assert _files(first) == before
    assert not fmu_dir.exists()  # refused before the FMUs were built
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["simulate", "straight_3", "--out", str(empty), "--quiet", "--no-recording"]) == 0
    assert (empty / "timeseries.csv").read_bytes() == before["timeseries.csv"]


SCENARIO = '''# a short run, commented
name = "commented"
description = "straight_3, shorter"

[vehicle]
parameters = "paper"  # the paper's car

[road]
type = "straight"

[initial]
x = 0.01
y = 0.5
vx = 3

[controller]
n_divisions = 75
vmax = 3
weights = [0.75, 0.45, 0.1, 0.1]

[simulation]
t_end = 1.0  # s

[evaluation]
paper_success = true
'''


def _execute(scenario, out: Path) -> int:
    """An in-process run of `scenario` into `out` through `execute`, as `lkfmu run` hands it
    the scenario with its --stop-time and --step."""
    import argparse

    from harness.cli.common import execute
    from lkfmu.simulation import run_closed_loop

    args = argparse.Namespace(out=str(out), quiet=True, no_recording=True, plot=False)
    return execute(scenario, args, lambda sinks, progress: run_closed_loop(scenario, sinks=sinks))


def test_a_run_without_overrides_keeps_the_scenario_files_text(tmp_path):
    """No override, or an override to the file's own value: scenario.toml is the file's text,
    its comments kept."""
    from harness.cosim import with_overrides
    from lkfmu.scenario import load_scenario

    path = tmp_path / "commented.toml"
    path.write_text(SCENARIO)
    scenario = load_scenario(path)
    for k, run in enumerate((scenario, with_overrides(scenario), with_overrides(scenario, stop_time=1.0))):
        assert _execute(run, tmp_path / f"run{k}") == 0
        assert (tmp_path / f"run{k}" / "scenario.toml").read_text() == SCENARIO


def test_a_run_with_stop_time_and_step_overridden_is_reproduced_from_its_scenario_toml(tmp_path):
    """A run with --stop-time and --step overridden writes a scenario.toml that names the
    overrides and holds their values: `lkfmu simulate` of it writes the same timeseries.csv and
    samples.csv (but for the solve time), byte for byte."""
    from harness.cli import main
    from harness.cosim import with_overrides
    from lkfmu.scenario import load_scenario, scenario_tables

    path = tmp_path / "commented.toml"
    path.write_text(SCENARIO)
    run = tmp_path / "run"
    assert _execute(with_overrides(load_scenario(path), step=0.002, stop_time=0.4), run) == 0
    text = (run / "scenario.toml").read_text()
    head = text.splitlines()[0]
    assert head.startswith(f"# '{path}' as this run used it: ")
    assert "simulation.step" in head and "simulation.t_end" in head
    assert scenario_tables(text)["simulation"] == {"t_end": 0.4, "step": 0.002}
    again = tmp_path / "again"
    assert main(["simulate", str(run / "scenario.toml"), "--out", str(again), "--quiet", "--no-recording"]) == 0
    times = np.array([float(row.split(",")[0]) for row in (again / "timeseries.csv").read_text().splitlines()[1:]])
    assert times[-1] == pytest.approx(0.4) and 0.001 < np.diff(times).max() <= 0.002  # the file's 1 s, 0.001 s
    assert (again / "timeseries.csv").read_bytes() == (run / "timeseries.csv").read_bytes()
    samples = [[line.rsplit(",", 1)[0] for line in (folder / "samples.csv").read_text().splitlines()]
               for folder in (run, again)]
    assert samples[0] == samples[1] and len(samples[0]) > 5


def test_a_run_on_a_track_named_relative_to_its_file_is_run_again_from_its_directory(tmp_path):
    """A track named below the scenario file's folder is copied to the same name in the run
    directory (the text kept); one named above it is written by its whole path: both run
    directories' scenario.toml run again to the same rows."""
    from harness.cli import main

    folder = tmp_path / "scenarios"
    (folder / "tracks").mkdir(parents=True)
    track = (ROOT / "lkfmu" / "scenarios" / "tracks" / "curve_r80.csv").read_bytes()
    (folder / "tracks" / "curve.csv").write_bytes(track)
    (tmp_path / "above.csv").write_bytes(track)
    text = SCENARIO.replace('type = "straight"', 'type = "track"\ntrack = "tracks/curve.csv"')
    for name, source in (("below", text), ("above", text.replace("tracks/curve.csv", "../above.csv"))):
        path = folder / f"{name}.toml"
        path.write_text(source)
        run, again = tmp_path / name, tmp_path / f"{name}_again"
        assert main(["simulate", str(path), "--out", str(run), "--quiet", "--no-recording"]) == 0
        written = (run / "scenario.toml").read_text()
        if name == "below":
            assert written == source and (run / "tracks" / "curve.csv").read_bytes() == track
        else:
            assert "road.track" in written.splitlines()[0] and str(tmp_path / "above.csv") in written
        assert main(["simulate", str(run / "scenario.toml"), "--out", str(again), "--quiet", "--no-recording"]) == 0
        assert (again / "timeseries.csv").read_bytes() == (run / "timeseries.csv").read_bytes()


def test_lkfmu_run_with_overrides_is_run_again_from_its_directory_byte_for_byte(tmp_path, fmi2_fmus):
    """`lkfmu run --stop-time --step` through the FMUs, then `lkfmu run RUN_DIR/scenario.toml`:
    the same timeseries.csv and frames.log."""
    fmu_dir = str(fmi2_fmus["VehicleDynamics"].parent)
    first, again = tmp_path / "first", tmp_path / "again"
    done = _lkfmu("run", "straight_3", "--stop-time", "0.5", "--step", "0.002", "--fmu-dir", fmu_dir,
                  "--no-recording", "--quiet", "--out", str(first), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    done = _lkfmu("run", str(first / "scenario.toml"), "--fmu-dir", fmu_dir, "--no-recording", "--quiet",
                  "--out", str(again), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    times = np.array([float(row.split(",")[0]) for row in (first / "timeseries.csv").read_text().splitlines()[1:]])
    assert times[-1] == pytest.approx(0.5) and 0.001 < np.diff(times).max() <= 0.002  # straight_3's: 3 s, 0.001 s
    for name in ("timeseries.csv", "frames.log"):
        assert (again / name).read_bytes() == (first / name).read_bytes(), name
