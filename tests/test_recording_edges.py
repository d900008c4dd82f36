"""The recording where a run ends badly: killed with SIGKILL (no handler, nothing closed) once
it has stepped, it still reads back with its scenario, its road and the events so far; without
a usable rerun-sdk, or where its file cannot be made, the run says so in one line (exit 2)."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from test_recording import events, read_rrd

ROOT = Path(__file__).parents[1]

# a real run of table4 whose third sink kills the process at its first step rows past the
# initial state's, once run.rrd has stopped growing (or after 30 s without one)
CHILD = """
import os, signal, sys, time
from pathlib import Path
from harness.recording import RerunRecorder
from harness.rundir import RunFiles, write_geometry
from lkfmu.scenario import resolve_scenario
from lkfmu.simulation import run_closed_loop

out = Path(sys.argv[1])
scenario = resolve_scenario("table4")
text = Path(scenario.source).read_text()

class Killer:
    rows = 0
    def add_samples(self, rows): pass
    def event(self, time, level, text): pass
    def add_steps(self, rows):
        self.rows += len(rows)
        if self.rows < 2:
            return
        sizes, deadline = [], time.monotonic() + 30
        while time.monotonic() < deadline and not (len(sizes) > 5 and sizes[-1] == sizes[-6] > 0):
            path = out / "run.rrd"
            sizes.append(path.stat().st_size if path.exists() else 0)
            time.sleep(0.1)
        os.kill(os.getpid(), signal.SIGKILL)

files = RunFiles(out, text)
write_geometry(out / "geometry.json", scenario)
run_closed_loop(scenario, [files, RerunRecorder(out / "run.rrd", scenario, text), Killer()])
"""


def test_a_run_killed_after_its_first_step_leaves_a_readable_recording(tmp_path):
    out = tmp_path / "killed"
    done = subprocess.run([sys.executable, "-c", CHILD, str(out)], cwd=ROOT, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == -signal.SIGKILL, done.stderr
    assert not (out / "evaluation.json").exists()
    assert (out / "run.rrd").exists(), "a killed run left no recording"
    rrd = read_rrd(out / "run.rrd")
    entities = rrd["entities"]
    scenario_text = entities["/scenario"]["TextDocument:text"][0][0]
    assert (out / "scenario.toml").read_text() in scenario_text
    centre = json.loads((out / "geometry.json").read_text())["centre"]  # the road, as the plots draw it
    (strip,) = entities["/world/road/centre"]["LineStrips2D:strips"][0]
    assert len(strip) == len(centre) > 10 and max(abs(a - b) for p, q in zip(strip, centre) for a, b in zip(p, q)) < 1e-5
    assert "/world/road/lane_margins" in entities and "/world/obstacles" in entities
    logged = [text for *_, text in events(rrd)]
    written = [line.split(None, 2)[2] for line in (out / "events.log").read_text().splitlines()]
    # the events logged before the first step rows: the start, and table4's lane departure and
    # slip constraints at its initial state, as events.log has them (the recording orders them by
    # time only)
    assert written[0] == "scenario table4 started" and "lane departure" in written[1]
    assert sorted(logged) == sorted(written[:len(logged)]) and len(logged) >= 4


BLOCKED = """
import sys
sys.modules["rerun"] = None  # as if rerun-sdk were not installed: import rerun fails, find_spec finds none
from harness.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _run(tmp_path, code, *argv, pythonpath=str(ROOT)):
    return subprocess.run([sys.executable, "-c", code, *argv], cwd=tmp_path, capture_output=True, text=True,
                          timeout=600, env={**os.environ, "PYTHONPATH": pythonpath})


def test_without_rerun_a_run_says_so_before_it_starts(tmp_path):
    done = _run(tmp_path, BLOCKED, "simulate", "table4", "--out", str(tmp_path / "run"), "--quiet")
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "rerun-sdk (not installed)" in done.stderr and "--no-recording" in done.stderr
    assert not (tmp_path / "run").exists()  # refused at set-up: no run directory
    done = _run(tmp_path, BLOCKED, "simulate", "table4", "--out", str(tmp_path / "plain"), "--quiet", "--no-recording")
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "plain" / "evaluation.json").exists() and not (tmp_path / "plain" / "run.rrd").exists()


def test_a_rerun_that_cannot_be_imported_ends_the_run_in_one_line(tmp_path):
    """An installed rerun whose import fails (here a package of that name that raises) ends the
    run at its first steps with the import's reason, exit 2, the rows so far in the files."""
    broken = tmp_path / "broken" / "rerun"
    broken.mkdir(parents=True)
    (broken / "__init__.py").write_text('raise ImportError("libsomething.so: cannot open shared object file")')
    code = "import sys\nfrom harness.cli import main\nsys.exit(main(sys.argv[1:]))"
    out = tmp_path / "run"
    done = _run(tmp_path, code, "simulate", "table4", "--out", str(out), "--quiet",
                pythonpath=f"{broken.parent}{os.pathsep}{ROOT}")
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1 and "libsomething.so" in done.stderr and "--no-recording" in done.stderr
    assert (out / "events.log").read_text().splitlines()[0].split()[2:4] == ["scenario", "table4"]


def test_a_recording_whose_folder_is_gone_at_its_first_steps_says_so(tmp_path):
    """The file opens at the run's first steps: where its folder has gone by then (removed,
    unmounted) the run ends in one error naming the file, not in rerun's RuntimeError."""
    import numpy as np

    from harness.recording import RerunRecorder
    from lkfmu.errors import LkfmuError
    from lkfmu.scenario import resolve_scenario
    from lkfmu.trace import STEP_COLUMNS

    folder = tmp_path / "run"
    folder.mkdir()
    recorder = RerunRecorder(folder / "run.rrd", resolve_scenario("table4"), "")
    folder.rmdir()
    rows = np.zeros((2, len(STEP_COLUMNS)))
    rows[:, STEP_COLUMNS.index("time")] = [0.0, 0.001]
    with pytest.raises(LkfmuError) as raised:
        recorder.add_steps(rows)
    assert str(folder / "run.rrd") in str(raised.value) and "\n" not in str(raised.value)
    assert not folder.exists()
