"""SIGINT and SIGTERM at random instants end a run as `interrupted` (exit 130) with every file
complete and consistent: evaluation.json, events.log, the CSV files, the frame logs and a
run.rrd that `rerun rrd verify` accepts (issue 9).

Each run is a subprocess of the CLI. The signal goes out a random delay after the process has
installed its handler (read from /proc: before that, Python's start-up is not lkfmu's), so the
instants cover set-up (scenario, FMU build check and loading, bus), FMU code, recording and the
end of the run.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from conftest import require_tool
from csvfiles import read_rows
from harness.cli import main
from lkfmu.fmu.build import build_fmus

ROOT = Path(__file__).resolve().parents[1]
RUNS_PER_MODE = 6  # 18 signalled runs in all, and 3 whole ones
MODES = {
    "simulate": ["simulate", "table4"],
    "run_no_bus": ["run", "table4", "--can", "none", "--stop-time", "0.6"],
    "run_virtual": ["run", "table4", "--can", "virtual", "--stop-time", "0.6"],
}


@pytest.fixture(scope="module")
def fmu_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fmus")
    build_fmus(folder)
    return folder


def _catches_sigterm(pid: int) -> bool:
    """True once the process has a handler for SIGTERM (its SigCgt mask in /proc)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    caught = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt")), 16)
    return bool(caught & (1 << (signal.SIGTERM - 1)))


def _launch(arguments, out: Path, fmu_dir: Path) -> subprocess.Popen:
    extra = ["--fmu-dir", str(fmu_dir)] if arguments[0] == "run" else []
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "harness.cli", *arguments, *extra, "--quiet",
                             "--out", str(out)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_handler(process) -> float:
    started = time.perf_counter()
    while not _catches_sigterm(process.pid):
        assert process.poll() is None, process.communicate()
        assert time.perf_counter() - started < 60, "the CLI never installed its signal handler"
        time.sleep(0.002)
    return time.perf_counter()


def _check_run_directory(out: Path, status: str, over_bus: bool, rerun: str) -> None:
    """Every file there, complete, and consistent with the others and with the status."""
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert evaluation["status"] == status
    events = (out / "events.log").read_text().splitlines()
    assert events[0].split()[2:4] == ["scenario", "table4"] and events[-1].endswith(f"ended: {status}")
    steps, samples = read_rows(out / "timeseries.csv"), read_rows(out / "samples.csv")
    assert steps and all(len(row) == len(steps[0]) and None not in row.values() for row in steps)
    last_time = float(steps[-1]["time"])
    if evaluation["metrics"] is not None:
        assert evaluation["metrics"]["samples"] == len(samples)
        assert evaluation["metrics"]["simulated_time"] == pytest.approx(last_time, abs=1e-12)
    assert float(events[-1].split()[0]) <= last_time + 1e-6
    if over_bus:
        frames = list(can.LogReader(str(out / "frames.log")))
        assert evaluation["can"]["frames"] == len(frames)
        assert all(frame.timestamp <= last_time + 1e-6 for frame in frames)
        assert len(list(can.LogReader(str(out / "frames.asc")))) == len(frames)
    verified = subprocess.run([rerun, "rrd", "verify", str(out / "run.rrd")], capture_output=True, text=True)
    assert verified.returncode == 0, verified.stderr


@pytest.mark.parametrize("mode", MODES)
def test_signals_at_random_instants_leave_complete_consistent_runs(mode, fmu_dir, tmp_path):
    rerun = require_tool("rerun", "verifies the recordings")
    # the CLI sends usage data unless opted out: a test sends nothing off this machine
    subprocess.run([rerun, "analytics", "disable"], capture_output=True, timeout=60)
    rng = np.random.default_rng(list(MODES).index(mode))
    over_bus = mode == "run_virtual"
    calibration = _launch(MODES[mode], tmp_path / "whole", fmu_dir)
    ready = _wait_for_handler(calibration)
    _, err = calibration.communicate(timeout=120)
    assert calibration.returncode == 0, err
    duration = time.perf_counter() - ready
    _check_run_directory(tmp_path / "whole", "completed", over_bus, rerun)
    outcomes = []
    for k in range(RUNS_PER_MODE):
        out = tmp_path / f"run{k}"
        process = _launch(MODES[mode], out, fmu_dir)
        _wait_for_handler(process)
        time.sleep(rng.uniform(0, 0.9 * duration))
        process.send_signal(rng.choice([signal.SIGINT, signal.SIGTERM]))
        _, err = process.communicate(timeout=120)
        assert "Traceback" not in err, err
        assert process.returncode in (0, 130), err
        if process.returncode == 0:  # the signal came after the last step: the run completed
            _check_run_directory(out, "completed", over_bus, rerun)
        elif out.exists():
            _check_run_directory(out, "interrupted", over_bus, rerun)
        else:  # noted before the run directory was made: nothing written
            assert "interrupted" in err
        outcomes.append(process.returncode)
    print(f"{mode}: {outcomes.count(130)} of {len(outcomes)} runs interrupted, the others completed")
    assert 130 in outcomes, "no run was interrupted: the instants missed every run"


def test_a_bus_that_does_not_open_leaves_no_run_directory(fmu_dir, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "table4", "--can", "nosuchinterface:x", "--fmu-dir", str(fmu_dir),
                 "--out", str(out), "--quiet"]) == 2
    assert "CAN bus" in capsys.readouterr().err
    assert not out.exists()


def _without_solve_time(lines: list[str]) -> list[list[str]]:
    rows = [line.split(",") for line in lines]
    drop = rows[0].index("solve_time")
    return [row[:drop] + row[drop + 1:] for row in rows]


def _lines_written(path: Path) -> int:
    """The line ends in a file written as the run goes (0 before it exists)."""
    return path.read_bytes().count(b"\n") if path.exists() else 0


def test_a_killed_run_leaves_the_first_lines_of_the_whole_run(tmp_path):
    """The run files are written in blocks a tenth of a second of wall time apart: SIGKILL (no
    handler, nothing closed) once the first rows of both row files are out (timeseries.csv's
    block is written before samples.csv's: on a loaded host the kill fell between them) leaves
    the first bytes of what the whole run writes (the last line cut where a write was cut
    short), and no event past their rows."""
    whole = _launch(["simulate", "iso3888_10", "--no-recording"], tmp_path / "whole", None)
    _, err = whole.communicate(timeout=300)
    assert whole.returncode == 0, err
    out = tmp_path / "killed"
    process = _launch(["simulate", "iso3888_10", "--no-recording"], out, None)
    started = time.perf_counter()
    while not all(_lines_written(out / name) >= 3 for name in ("timeseries.csv", "samples.csv")):
        assert process.poll() is None, process.communicate()  # the run ended before its first block
        assert time.perf_counter() - started < 120, "no rows written"
        time.sleep(0.001)
    time.sleep(np.random.default_rng(3).uniform(0, 0.2))
    process.kill()
    process.communicate(timeout=60)
    assert not (out / "evaluation.json").exists()  # killed, not ended
    for name in ("timeseries.csv", "samples.csv"):
        killed, complete = (out / name).read_bytes(), (tmp_path / "whole" / name).read_bytes()
        assert 0 < len(killed) < len(complete), name
        lines, reference = killed.decode().split("\r\n")[:-1], complete.decode().split("\r\n")  # whole lines
        assert len(lines) > 1
        if name == "timeseries.csv":
            assert killed == complete[:len(killed)]
        else:  # the solver's wall times apart
            assert _without_solve_time(lines) == _without_solve_time(reference[:len(lines)])
    steps = (out / "timeseries.csv").read_bytes().decode().split("\r\n")[1:-1]
    events = (out / "events.log").read_text().splitlines()
    assert events[0].split()[2:4] == ["scenario", "iso3888_10"]
    assert all(float(line.split()[0]) <= float(steps[-1].split(",")[0]) + 1e-9 for line in events)
