"""Running a sweep on Dask: every case a task, in-process on a worker (`run_closed_loop` and
`evaluate`, as `lkfmu simulate` runs it), rows written by the client as cases finish.

By default a `distributed.LocalCluster` of worker processes (one per core, one thread each,
listening on 127.0.0.1) is started and stopped with the sweep; `scheduler` connects to an
existing cluster instead (`dask scheduler` and `dask worker` processes, which must import this
lkfmu and, for `keep_runs` or track files, share the file system). A worker that dies mid-case
is noticed by the scheduler, which runs its cases again elsewhere (up to Dask's
`distributed.scheduler.allowed-failures`, 3, after which the case records KilledWorker). A
case that raises records its error and the sweep goes on.
"""

import copy
import json
import logging
import os
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from lkfmu.errors import LkfmuError
from harness.sweep.results import (CSV_NAME, ResultsWriter, error_row, read_journal, results_schema,
                                   row_from_evaluation, sweep_file)

SPEC_COPY, SWEEP_JSON, RUNS = "sweep.toml", "sweep.json", "runs"


@dataclass(frozen=True)
class SweepOptions:
    scheduler: str | None = None  # tcp://HOST:PORT of an existing cluster; None: a LocalCluster
    workers: int | None = None  # LocalCluster: its processes (default: one per core); else: wait for as many
    resume: bool = False  # run only the cases without a row in the folder's results
    keep_runs: bool = False  # a run directory per case under runs/CASE_ID
    progress: bool = True
    timeout: float = 30.0  # s: for --scheduler to answer, and for its workers to join


@dataclass(frozen=True)
class SweepSummary:
    cases: int  # in the SPEC
    skipped: int  # had a row already (resume)
    done: int  # rows written by this run
    failed: int  # of those, cases that raised
    interrupted: bool


def run_case(data: dict, base_dir: str, run_dir: str | None = None, where: str = "sweep case") -> dict:
    """One case on a worker: validate, simulate and evaluate its scenario; its row's figures."""
    started = time.perf_counter()
    evaluation = run_scenario(data, base_dir, run_dir, where)
    return {**row_from_evaluation(evaluation), "wall_time": time.perf_counter() - started, "error": None}


def run_scenario(data: dict, base_dir: str, run_dir: str | None = None, where: str = "sweep case") -> dict:
    """Validate scenario data, simulate it in-process and return its evaluation; with `run_dir`,
    the run's files (and evaluation.json) there."""
    from harness.rundir import RunFiles, write_geometry
    from lkfmu.evaluation import evaluate, write_evaluation
    from lkfmu.scenario import scenario_from_data
    from lkfmu.simulation import run_closed_loop

    scenario = scenario_from_data(copy.deepcopy(data), where, Path(base_dir))
    files = recorder = None
    if run_dir is not None:  # a kept run: its files and run.rrd
        import tomli_w

        from harness.recording import RerunRecorder

        text = tomli_w.dumps(data)
        files = RunFiles(Path(run_dir), text)
        write_geometry(Path(run_dir) / "geometry.json", scenario)
        recorder = RerunRecorder(Path(run_dir) / "run.rrd", scenario, text)
    try:
        result = run_closed_loop(scenario, sinks=[files, recorder] if files else [])
    except BaseException:
        if recorder is not None:
            recorder.close()
        raise
    finally:
        if files is not None:
            files.close()
    evaluation = evaluate(result)
    if files is not None:
        write_evaluation(evaluation, Path(run_dir) / "evaluation.json")
        recorder.finish(evaluation)
    return evaluation


def _check_folder(sweep, directory: Path, resume: bool) -> None:
    """A new sweep needs a folder without one; a resume must find the same sweep there."""
    record = directory / SWEEP_JSON
    if resume:
        if not record.is_file():
            raise LkfmuError(f"{directory}: nothing to resume (no {SWEEP_JSON})")
        before = json.loads(record.read_text())
        if before["context"] != sweep.context or before["fields"] != list(sweep.fields):
            raise LkfmuError(f"{directory}: was swept with another base scenario, [fixed] overrides or "
                             f"varied fields ({before['spec']}); resume with that SPEC or use a new --out")
    elif record.exists():
        raise LkfmuError(f"{directory}: holds a sweep already (use --resume, or a new --out)")


def _describe_folder(sweep, directory: Path) -> None:
    """The sweep folder with a copy of the SPEC and what the sweep is (sweep.json)."""
    described = {"name": sweep.name, "spec": sweep.source, "scenario": str(sweep.scenario_path),
                 "design": sweep.design, "fields": list(sweep.fields), "cases": len(sweep.cases),
                 "context": sweep.context}
    for name, text in ((SPEC_COPY, sweep.text), (SWEEP_JSON, json.dumps(described, indent=2) + "\n")):
        with sweep_file(directory / name):
            directory.mkdir(parents=True, exist_ok=True)
            (directory / name).write_text(text)


def connect(options: SweepOptions):
    """A Dask client of the existing cluster at `options.scheduler`, or of a LocalCluster started here;
    and that LocalCluster (None for an existing one), for the caller to close."""
    from distributed import Client, LocalCluster

    if options.scheduler:
        _probe(options.scheduler, options.timeout)
        try:
            client = Client(options.scheduler, timeout=f"{options.timeout}s")
        except (OSError, TimeoutError, ValueError) as error:
            raise LkfmuError(f"--scheduler {options.scheduler}: cannot connect: {error}") from error
        workers = options.workers or 1  # a scheduler without workers would hold the cases forever
        try:
            client.wait_for_workers(workers, timeout=options.timeout)
        except TimeoutError as error:
            client.close()
            raise LkfmuError(f"--scheduler {options.scheduler}: fewer than {workers} worker"
                             f"{'s' if workers > 1 else ''} after {options.timeout:g} s (start `dask worker "
                             f"{options.scheduler}`, or allow longer)") from error
        return client, None
    cluster = LocalCluster(n_workers=options.workers or os.cpu_count(), threads_per_worker=1,
                           processes=True, host="127.0.0.1", scheduler_port=0, silence_logs=logging.ERROR,
                           # their HTTP servers (metrics, health) too: loopback, any free port
                           dashboard_address="127.0.0.1:0", worker_dashboard_address="127.0.0.1:0")
    client = Client(cluster)
    client.run(_ignore_ctrl_c)
    return client, cluster


def _probe(address: str, timeout: float) -> None:
    """LkfmuError unless a Dask scheduler answers at `address` within `timeout` seconds: a port
    that accepts TCP and never answers held distributed.Client past its own connect timeout."""
    import asyncio

    from distributed.comm import connect

    async def identity():
        comm = await connect(address, timeout=timeout)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    try:
        answer = asyncio.run(asyncio.wait_for(identity(), timeout))
    except (OSError, TimeoutError, ValueError) as error:
        raise LkfmuError(f"--scheduler {address}: no Dask scheduler answered within {timeout:g} s "
                         f"({type(error).__name__}{': ' + str(error) if str(error) else ''})") from error
    if not (isinstance(answer, dict) and answer.get("type") == "Scheduler"):
        raise LkfmuError(f"--scheduler {address}: answered, but not as a Dask scheduler")


def _ignore_ctrl_c() -> None:
    """In a local worker: Ctrl-C in the terminal reaches the workers too; the sweep stops them."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _collect(client, sweep, todo, directory: Path, writer: ResultsWriter, options: SweepOptions) -> None:
    """Submit the cases and write each row as its case finishes."""
    from distributed import as_completed
    from tqdm import tqdm

    token = uuid.uuid4().hex[:8]
    base_dir = str(sweep.scenario_path.parent.resolve())
    cases, submitted = {}, []
    for case in todo:
        run_dir = str((directory / RUNS / case.case_id).resolve()) if options.keep_runs else None
        where = f"{sweep.source}: case {case.case_id}"
        submitted.append(client.submit(run_case, case.data, base_dir, run_dir, where, pure=False,
                                       key=f"lkfmu-case-{case.case_id}-{token}"))
        cases[submitted[-1].key] = case
    raised = failed = 0
    with tqdm(total=len(todo), unit="case", desc=sweep.name, file=sys.stderr, disable=not options.progress,
              dynamic_ncols=True, postfix=_tally(0, 0)) as bar:
        for future in as_completed(submitted):
            case = cases[future.key]
            if future.status == "finished":
                figures = future.result()
            else:
                raised += 1
                figures = error_row(future.exception() if future.status == "error"
                                    else LkfmuError(f"the task was {future.status}"))
            failed += figures["success"] is not True
            writer.add({"case_id": case.case_id, **case.values, **figures})
            future.release()
            bar.update(1)
            bar.set_postfix_str(_tally(failed, raised))


def _tally(failed: int, raised: int) -> str:
    """The progress bar's count: cases whose verdict failed, of which those that raised."""
    return f"failed {failed} (raised {raised})"


def run_sweep(sweep, directory: Path, options: SweepOptions) -> SweepSummary:
    """Run every case of a validated sweep (the missing ones with `resume`) into `directory`."""
    directory = Path(directory)
    _check_folder(sweep, directory, options.resume)
    schema = results_schema(sweep)
    before = read_journal(directory / CSV_NAME, schema) if options.resume else None
    finished = {row["case_id"] for row in before or []}
    todo = [case for case in sweep.cases if case.case_id not in finished]
    client = cluster = writer = None
    interrupted = False
    try:
        if todo:  # connected before anything is written: an unreachable scheduler leaves no folder
            try:
                client, cluster = connect(options)
            except LkfmuError:
                if not options.resume and directory.is_dir() and not any(directory.iterdir()):
                    directory.rmdir()  # the command made it for this sweep
                raise
        _describe_folder(sweep, directory)
        writer = ResultsWriter(directory, schema, before)
        if todo:
            _collect(client, sweep, todo, directory, writer, options)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if writer is not None:
            writer.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    new = writer.rows[len(finished):] if writer is not None else []
    return SweepSummary(len(sweep.cases), len(sweep.cases) - len(todo), len(new),
                        sum(row["status"] == "error" for row in new), interrupted)
