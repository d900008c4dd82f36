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
    assert str(tmp_path / "file" / "run") in line and "cannot write the run's files" in line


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
