"""Sweeps on Dask: the same figures as `lkfmu simulate` case by case, on a LocalCluster and on a
real scheduler with two workers; a worker killed mid-sweep, an interrupted sweep resumed.

Every Dask process listens on 127.0.0.1 and is ended by the test that started it.
"""

import copy
import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import psutil
import pyarrow.parquet as pq
import pytest
import tomli_w

from harness.cli import main
from harness.sweep.spec import apply_override, load_spec
from lkfmu.evaluation import evaluate
from lkfmu.scenario import resolve_scenario_path, scenario_from_data
from lkfmu.simulation import run_closed_loop

from conftest import require_tool
from csvfiles import read_rows
from test_recording import stored_evaluation

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
TABLE4 = tomllib.loads(resolve_scenario_path("table4").read_text())
VX, EPSILON = [8.0, 11.0], [0.1, 0.4]
TIMING = {"time_per_sample_ms", "time_per_sample_p99_ms", "wall_time"}


def spec_text(t_end: float, vx=VX, name="tiny") -> str:
    return (f'name = "{name}"\nscenario = "table4"\n[fixed]\n"simulation.t_end" = {t_end}\n'
            f'[vary]\n"initial.vx" = {vx}\n"obstacles.1.epsilon" = {EPSILON}\n')


def figures_of(evaluation: dict) -> dict:
    """The row figures read from an evaluation.json, by the evaluation's own names."""
    m, table = evaluation["metrics"], evaluation["paper_table"]
    failed = [check["check"] for check in evaluation["verdict"]["checks"] if not check["success"]]
    return {"status": evaluation["status"], "success": evaluation["success"],
            "failed_checks": ",".join(failed) or None, "paper_table_success": evaluation["paper_table_success"],
            "vehicle_motion": table[0]["success"],
            "rms_deviation": m["rms_lateral_deviation"], "max_deviation": m["max_lateral_deviation"],
            "final_deviation": m["final_lateral_deviation"], "max_lane_exceedance": m["max_lane_exceedance"],
            "max_cog_offset": m["max_cog_offset"], "min_clearance": m["min_obstacle_clearance"],
            "front_slip_peak": max(abs(v) for v in table[3]["value"]),
            "rear_slip_peak": max(abs(v) for v in table[4]["value"]),
            "final_speed": m["final_speed"], "samples": m["samples"], "error": None}


def case_scenario(t_end: float, vx: float, epsilon: float) -> dict:
    """The case's scenario built by hand from table4.toml."""
    data = copy.deepcopy(TABLE4)
    data["simulation"]["t_end"] = t_end
    data["initial"]["vx"] = vx
    data["obstacles"][0]["epsilon"] = epsilon
    return data


def read_results(directory: Path) -> tuple[list[dict], list[dict]]:
    return read_rows(directory / "results.csv"), pq.read_table(directory / "results.parquet").to_pylist()


def by_values(rows: list[dict]) -> dict:
    return {(row["initial.vx"], row["obstacles.1.epsilon"]): row for row in rows}


def assert_same_figures(rows: list[dict], expected: dict):
    assert set(by_values(rows)) == set(expected)
    for key, row in by_values(rows).items():
        figures = {name: value for name, value in row.items() if name in expected[key]}
        assert figures == expected[key], key  # every figure, to the bit
        assert all(row[name] > 0 for name in TIMING)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> dict:
    """Each case of the tiny sweep (t_end 0.4 s) run by `lkfmu simulate`: (vx, epsilon) -> figures."""
    folder = tmp_path_factory.mktemp("simulate")
    expected = {}
    for vx in VX:
        for epsilon in EPSILON:
            path = folder / f"case_{vx}_{epsilon}.toml"
            path.write_text(tomli_w.dumps(case_scenario(0.4, vx, epsilon)))
            out = folder / path.stem
            assert main(["simulate", str(path), "--out", str(out), "--no-recording", "--quiet"]) == 0
            expected[(vx, epsilon)] = figures_of(json.loads((out / "evaluation.json").read_text()))
    return expected


def in_process(t_end: float, vx_values) -> dict:
    """Figures of each case run in this process (the reference of the longer sweeps)."""
    return {(vx, epsilon): figures_of(evaluate(run_closed_loop(scenario_from_data(case_scenario(t_end, vx, epsilon)))))
            for vx in vx_values for epsilon in EPSILON}


def test_local_cluster_sweep_equals_simulate_case_by_case(tmp_path, simulated):
    spec = tmp_path / "tiny.toml"
    spec.write_text(spec_text(0.4))
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--workers", "2", "--quiet",
                 "--keep-runs"]) == 0
    journal, table = read_results(tmp_path / "out")
    assert len(journal) == len(table) == 4 and len({r["case_id"] for r in journal}) == 4
    assert_same_figures(table, simulated)
    # the kept run of a case is the run `simulate` makes of it
    for row in table:
        kept = tmp_path / "out" / "runs" / row["case_id"]
        assert figures_of(json.loads((kept / "evaluation.json").read_text())) == {
            k: v for k, v in row.items() if k in simulated[(row["initial.vx"], row["obstacles.1.epsilon"])]}
        scenario = tomllib.loads((kept / "scenario.toml").read_text())
        assert scenario == case_scenario(0.4, row["initial.vx"], row["obstacles.1.epsilon"])
        assert stored_evaluation(kept / "run.rrd").startswith("# Verdict: ")  # and its recording
    # the cluster's processes are gone with the sweep
    left = [p for p in psutil.Process().children(recursive=True) if p.pid not in before]
    alive = [p for p in left if p.is_running() and p.status() != psutil.STATUS_ZOMBIE
             and "resource_tracker" not in " ".join(p.cmdline())]  # multiprocessing's, lives with this process
    assert not alive, [p.cmdline() for p in alive]


def test_the_local_cluster_listens_on_loopback_only():
    from harness.sweep.run import SweepOptions, connect

    client, cluster = connect(SweepOptions(workers=1))
    try:
        processes = [psutil.Process()] + psutil.Process().children(recursive=True)
        listening = [socket.laddr for process in processes for socket in process.net_connections(kind="inet")
                     if socket.status == psutil.CONN_LISTEN]
        assert len(listening) >= 3  # the scheduler's, the worker's, their HTTP servers
        assert all(address.ip == "127.0.0.1" for address in listening), listening
    finally:
        client.close()
        cluster.close()


class DaskCluster:
    """`dask scheduler` and `dask worker` processes on 127.0.0.1, ended by `stop`."""

    def __init__(self, folder: Path, workers: int):
        dask = require_tool("dask", "the dask CLI comes with the dask package")
        self.file = folder / "scheduler.json"
        # the HTTP server (metrics, health) listens even without a dashboard: on loopback too
        loopback = ["--host", "127.0.0.1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0"]
        self.processes = [subprocess.Popen(
            [dask, "scheduler", *loopback, "--port", "0", "--scheduler-file", str(self.file)], env=ENV,
            cwd=folder, stdout=subprocess.DEVNULL, stderr=open(folder / "scheduler.log", "w"))]
        try:
            self.address = self._address(deadline=time.monotonic() + 60)
            assert self.address.startswith("tcp://127.0.0.1:")
            for k in range(workers):
                self.processes.append(subprocess.Popen(
                    [dask, "worker", *loopback, "--scheduler-file", str(self.file), "--nthreads", "1",
                     "--no-nanny", "--name", f"worker-{k}"], env=ENV, cwd=folder,
                    stdout=subprocess.DEVNULL, stderr=open(folder / f"worker-{k}.log", "w")))
        except BaseException:
            self.stop()
            raise

    def _address(self, deadline: float) -> str:
        """The scheduler's address, once its file is written in full."""
        while time.monotonic() < deadline:
            try:
                return json.loads(self.file.read_text())["address"]
            except (FileNotFoundError, json.JSONDecodeError, KeyError):
                time.sleep(0.1)
        raise AssertionError(f"no scheduler address in {self.file} after 60 s")

    def stop(self):
        for process in reversed(self.processes):  # the workers first, while their scheduler listens
            process.terminate()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


@pytest.fixture
def cluster(tmp_path):
    started = DaskCluster(tmp_path, workers=2)
    yield started
    started.stop()


def test_sweep_on_a_dask_scheduler_with_two_workers_gives_the_same_table(tmp_path, cluster, simulated):
    spec = tmp_path / "tiny.toml"
    spec.write_text(spec_text(0.4))
    assert main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--scheduler", cluster.address,
                 "--workers", "2", "--quiet"]) == 0
    journal, table = read_results(tmp_path / "out")
    assert len(journal) == len(table) == 4
    assert_same_figures(table, simulated)
    assert all(process.poll() is None for process in cluster.processes)  # the sweep leaves the cluster up
    for process in cluster.processes:  # and every Dask socket is on loopback
        for socket in psutil.Process(process.pid).net_connections(kind="inet"):
            assert socket.laddr.ip == "127.0.0.1", socket


def _wait_for_rows(directory: Path, count: int, process, timeout: float = 300):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert process.poll() is None, "the sweep ended before it was disturbed"
        path = directory / "results.csv"
        if path.is_file() and len(path.read_text().splitlines()) > count:
            return
        time.sleep(0.01)
    raise AssertionError(f"no {count} rows in {timeout} s")


def end_tree(process) -> None:
    """Kill a sweep process left running by a failed test, and its local cluster's processes."""
    if process.poll() is None:
        children = psutil.Process(process.pid).children(recursive=True)
        process.kill()
        for child in children:
            child.kill()
        process.wait()


def sweep_process(spec: Path, out: Path, *options: str):
    return subprocess.Popen([sys.executable, "-m", "harness.cli", "sweep", str(spec), "--out", str(out),
                             "--quiet", *options], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def test_a_worker_killed_mid_sweep_loses_no_case_and_writes_no_row_twice(tmp_path, cluster):
    from distributed import Client

    vx = [8.0, 9.0, 10.0, 11.0]
    spec = tmp_path / "kill.toml"
    spec.write_text(spec_text(2.0, vx, name="kill"))
    out = tmp_path / "out"
    sweep = sweep_process(spec, out, "--scheduler", cluster.address, "--workers", "2")
    try:
        _wait_for_rows(out, 1, sweep)
        with Client(cluster.address, timeout="30s") as client:
            busy = {}
            deadline = time.monotonic() + 60
            while not busy and time.monotonic() < deadline:
                busy = {addr: keys for addr, keys in client.processing().items() if keys}
                time.sleep(0.01)
            assert busy, "no worker holds a case"
            name = client.scheduler_info()["workers"][next(iter(busy))]["name"]
        victim = cluster.processes[1 + int(name.removeprefix("worker-"))]
        victim.kill()  # SIGKILL: no goodbye to the scheduler
        stdout, stderr = sweep.communicate(timeout=300)
    finally:
        end_tree(sweep)
    assert sweep.returncode == 0, stderr
    assert [process.poll() is not None for process in cluster.processes].count(True) == 1
    assert victim.poll() is not None
    journal, table = read_results(out)
    ids = [row["case_id"] for row in journal]
    assert len(ids) == len(set(ids)) == 8 == len(table)
    assert all(row["status"] == "completed" for row in table)
    assert_same_figures(table, in_process(2.0, vx))


def test_resume_after_an_interrupted_sweep_completes_it_without_duplicates(tmp_path):
    vx = [8.0, 9.0, 10.0, 11.0]
    spec = tmp_path / "stop.toml"
    spec.write_text(spec_text(2.0, vx, name="stop"))
    out = tmp_path / "out"
    sweep = sweep_process(spec, out, "--workers", "1")
    try:
        _wait_for_rows(out, 1, sweep)
        workers = psutil.Process(sweep.pid).children(recursive=True)
        assert workers, "the local cluster has no worker process"
        sweep.send_signal(signal.SIGTERM)
        stdout, stderr = sweep.communicate(timeout=120)
    finally:
        end_tree(sweep)
    assert sweep.returncode == 130, stderr
    assert "interrupted" in stdout
    gone, alive = psutil.wait_procs(workers, timeout=30)
    assert not alive, f"worker processes left running: {alive}"
    journal, table = read_results(out)
    assert 1 <= len(journal) < 8 and len(table) == len(journal)  # the parquet holds what the journal holds
    first = {row["case_id"] for row in journal}

    assert main(["sweep", str(spec), "--out", str(out), "--resume", "--workers", "2", "--quiet"]) == 0
    journal, table = read_results(out)
    ids = [row["case_id"] for row in journal]
    assert len(ids) == len(set(ids)) == 8 == len(table) and first <= set(ids)
    assert {case.case_id for case in load_spec(str(spec)).cases} == set(ids)
    assert_same_figures(table, in_process(2.0, vx))


def test_resume_refuses_a_changed_sweep(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "sweep.json").write_text(json.dumps({"context": "0" * 16, "fields": ["initial.vx"], "spec": "old.toml"}))
    spec = tmp_path / "s.toml"
    spec.write_text(spec_text(0.4))
    assert main(["sweep", str(spec), "--out", str(out), "--resume", "--quiet"]) == 2
    assert "was swept with another base scenario" in capsys.readouterr().err
    assert not (out / "results.csv").exists()


def test_apply_override_counts_obstacles_from_one():
    data = copy.deepcopy(TABLE4)
    data["obstacles"].append(dict(data["obstacles"][0], name="second"))
    apply_override(data, "obstacles.2.epsilon", 0.3)
    assert data["obstacles"][1]["epsilon"] == 0.3 and data["obstacles"][0]["epsilon"] == 0.1


def test_a_case_that_raises_records_its_error_and_the_sweep_goes_on(tmp_path):
    import logging

    from distributed import LocalCluster

    from harness.sweep.run import SweepOptions, run_sweep
    from harness.sweep.spec import parse_spec

    for name in ("a.csv", "b.csv"):
        (tmp_path / name).write_text("X,Y\n0,0\n30,0.5\n60,2\n90,4.5\n")
    (tmp_path / "track.toml").write_text(
        'name = "track"\n[road]\ntype = "track"\ntrack = "a.csv"\n[initial]\nvx = 5.0\n'
        '[controller]\nn_divisions = 10\nvmax = 5.0\nweights = [0.75, 0.45, 0.1, 0.1]\n[simulation]\nt_end = 0.2\n')
    sweep = parse_spec('name = "tracks"\nscenario = "track.toml"\n[vary]\n"road.track" = ["a.csv", "b.csv"]\n',
                       str(tmp_path / "tracks.toml"), tmp_path)
    (tmp_path / "b.csv").unlink()  # validated, then gone: as on a worker without the shared file system
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False,  # in this process: inproc://
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster:
        summary = run_sweep(sweep, tmp_path / "out",
                            SweepOptions(scheduler=cluster.scheduler_address, progress=False))
    assert (summary.done, summary.failed, summary.interrupted) == (2, 1, False)
    rows = {row["road.track"]: row for row in read_results(tmp_path / "out")[1]}
    assert rows["a.csv"]["status"] == "completed" and rows["a.csv"]["error"] is None
    failed = rows["b.csv"]
    assert failed["status"] == "error" and failed["success"] is False and failed["rms_deviation"] is None
    error = failed["error"]
    assert error.startswith("ScenarioError: ") and "b.csv: cannot read" in error, error
    assert f"tracks.toml: case {failed['case_id']}" in error  # the SPEC and the case
