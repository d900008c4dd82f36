"""Sweeps given what new users give them (issue 18.9): huge designs, binary SPECs, schedulers
that do not answer or have no workers, torn results files. Loopback only (127.0.0.1)."""

import socket
import threading
import time

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from harness.cli import main
from harness.sweep.results import CSV_NAME, ResultsWriter, read_journal, results_schema
from harness.sweep.run import SweepOptions, connect, run_sweep
from harness.sweep.spec import MAX_CASES, SpecError, parse_spec
from lkfmu.errors import LkfmuError

HEAD = 'name = "s"\nscenario = "table4"\n'


@pytest.mark.parametrize("body", [
    'design = "random"\nsamples = 10000000\n[vary]\n"initial.vx" = { uniform = [6.0, 10.0] }\n',
    '[vary]\n"initial.vx" = { uniform = [6.0, 10.0], samples = 1000000000 }\n',
])
def test_a_design_beyond_the_case_limit_is_refused_before_anything_is_drawn(body):
    """A random design of 1e7 samples grew memory until killed; 1e9 uniform samples took 7.45 GiB."""
    started = time.process_time()
    with pytest.raises(SpecError, match=str(MAX_CASES)):
        parse_spec(HEAD + body, "s.toml")
    assert time.process_time() - started < 5  # refused from the numbers, not after drawing them


def test_a_binary_spec_is_a_one_line_error(tmp_path, capsys):
    path = tmp_path / "spec.toml"
    path.write_bytes(bytes(range(256)) * 4)
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "not UTF-8 text" in error and str(path) in error


@pytest.fixture
def silent_port():
    """A port on 127.0.0.1 that accepts TCP connections and never sends a byte."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    accepted = []
    thread = threading.Thread(target=lambda: accepted.extend(iter(lambda: server.accept(), None)), daemon=True)
    thread.start()
    yield server.getsockname()[1]
    server.close()


def _refused_port() -> int:
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nothing listens there now
    return port


def test_a_scheduler_that_never_answers_is_given_up_after_the_bound(silent_port):
    """It hung 400 s and on, despite distributed's 30 s connect timeout."""
    started = time.monotonic()
    with pytest.raises(LkfmuError, match="no Dask scheduler answered within 2 s"):
        connect(SweepOptions(scheduler=f"tcp://127.0.0.1:{silent_port}", timeout=2.0))
    assert time.monotonic() - started < 60  # the bound, plus a loaded host's slack


def test_a_refused_scheduler_port_leaves_no_sweep_folder(tmp_path):
    sweep = parse_spec(HEAD + '[vary]\n"initial.vx" = [8.0]\n', "s.toml")
    folder = tmp_path / "sweep-s"
    folder.mkdir()  # as the command makes it under runs/
    with pytest.raises(LkfmuError, match="no Dask scheduler answered"):
        run_sweep(sweep, folder, SweepOptions(scheduler=f"tcp://127.0.0.1:{_refused_port()}", timeout=2.0))
    assert not folder.exists()


def test_a_scheduler_without_workers_is_given_up_after_the_bound():
    from distributed import LocalCluster

    with LocalCluster(n_workers=0, processes=False, protocol="tcp://", host="127.0.0.1", scheduler_port=0,
                      dashboard_address="127.0.0.1:0") as cluster:
        with pytest.raises(LkfmuError, match="fewer than 1 worker after 2 s"):
            connect(SweepOptions(scheduler=cluster.scheduler_address, timeout=2.0))


def _journal(tmp_path):
    sweep = parse_spec(HEAD + '[vary]\n"initial.vx" = [8.0, 10.0, 12.0]\n', "s.toml")
    schema = results_schema(sweep)
    writer = ResultsWriter(tmp_path, schema)
    for case in sweep.cases[:2]:
        writer.add({"case_id": case.case_id, **case.values, "status": "error", "success": False,
                    "error": "ValueError: a message\nover two lines"})
    writer.close()
    return sweep, schema, tmp_path / CSV_NAME


@pytest.mark.parametrize("torn", ["short", "number", "boolean"])
def test_a_torn_row_ending_in_a_newline_is_run_again_and_no_row_is_lost(tmp_path, torn):
    """A short row counted its case as done (nulls in results.parquet); a number cut mid-way raised."""
    sweep, schema, path = _journal(tmp_path)
    third = sweep.cases[2]
    line = {"short": f"{third.case_id},12.0,completed\n",
            "number": f"{third.case_id},12.0,completed,true,,,,0.2e,,,,,,,,,,,,,,\n",
            "boolean": f"{third.case_id},12.0,completed,tr,,,,,,,,,,,,,,,,,,\n"}[torn]
    with open(path, "a") as handle:
        handle.write(line)
    rows = read_journal(path, schema)
    assert [row["case_id"] for row in rows] == [case.case_id for case in sweep.cases[:2]]
    assert rows[0]["error"] == "ValueError: a message over two lines"  # a row is one line
    assert line in path.read_text()  # nothing cut from the file


def test_a_refused_resume_leaves_a_torn_header_as_it_was(tmp_path):
    """A torn header made the refused resume empty results.csv to 0 bytes."""
    sweep, schema, path = _journal(tmp_path)
    path.write_text("case_id,initial.v")
    with pytest.raises(LkfmuError, match="not this sweep's"):
        read_journal(path, schema)
    assert path.read_text() == "case_id,initial.v"


def test_the_cli_gives_up_on_a_refused_scheduler_after_its_bound_and_leaves_no_folder(tmp_path, monkeypatch, capsys):
    """A refused port took 39-52 s to say so and left an empty runs/sweep-* folder."""
    spec = tmp_path / "s.toml"
    spec.write_text(HEAD + '[vary]\n"initial.vx" = [8.0]\n')
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", str(spec), "--scheduler", f"tcp://127.0.0.1:{_refused_port()}",
                 "--scheduler-timeout", "2", "--quiet"]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "within 2 s" in error
    assert not list(tmp_path.glob("runs/sweep-*"))


@pytest.mark.parametrize("damage, words", [
    (lambda folder: (folder / "results.parquet").write_bytes(b"garbage\n"), "results.parquet: not a readable Parquet"),
    (lambda folder: (folder / "results.parquet").write_bytes((folder / "results.parquet").read_bytes()[:300]),
     "results.parquet: not a readable Parquet"),
    (lambda folder: pq.write_table(pa.table({"a": [1]}), folder / "results.parquet"), "not a sweep's results"),
    (lambda folder: (folder / "results.parquet").unlink(), "no such results file"),
    (lambda folder: (folder / "map-initial.vx-none.png").mkdir(), "map-initial.vx-none.png: cannot write the figure"),
])
def test_sweep_plot_of_a_damaged_folder_is_a_one_line_error_naming_the_file(tmp_path, capsys, damage, words):
    """A file that is not Parquet raised pyarrow's ArrowInvalid."""
    _journal(tmp_path)
    damage(tmp_path)
    assert main(["sweep-plot", str(tmp_path)]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and words in error and "Traceback" not in error, error


@pytest.mark.parametrize("name", [CSV_NAME, "results.parquet.tmp"])
def test_a_folder_in_the_place_of_a_results_file_is_an_error_naming_it(tmp_path, name):
    """A folder named results.csv raised IsADirectoryError from the writer."""
    sweep = parse_spec(HEAD + '[vary]\n"initial.vx" = [8.0]\n', "s.toml")
    (tmp_path / name).mkdir()
    with pytest.raises(LkfmuError, match=f"{tmp_path}/results.*: cannot write the sweep's files"):
        ResultsWriter(tmp_path, results_schema(sweep))
