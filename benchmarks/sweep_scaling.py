"""Sweep throughput on Dask: cases per second with 1 and 2 local workers, and the scheduling
overhead per case against the case's own run time.

Each case is Table 4 (t_end 2 s, about 0.3 s of work) at another initial speed and detour depth.
Every cluster's workers run one case each before the timing starts, so that loading the
compiled kernels (numba's cache, a few seconds per fresh process) is not counted. The sweep
itself runs exactly as `lkfmu sweep --scheduler ADDRESS` does (run_sweep: submit, collect,
write the CSV and Parquet rows).

    python benchmarks/sweep_scaling.py [--cases 24] [--workers 1 2] [--t-end 2.0]
    python benchmarks/sweep_scaling.py --spec table4_obstacle [--cases N] [--workers 2] [--reference TREE [--rounds N]]

`--spec` takes a shipped SPEC (or a SPEC file) instead, its first N cases when --cases is given.
`--reference TREE` first measures the same on another checkout (e.g. main's) in a subprocess,
then this one, so that both sets of figures come from one run on the same host load; `--rounds N`
measures the two in turn N times (a shared host's load drifts within a run).

Overhead per case = (elapsed x workers - the cases' own wall times) / cases: everything a
worker-slot spends outside a case (scheduling, transfer, the client's writing, idle at the end).
On a machine shared with other jobs the cases themselves slow down when more workers compete
for the cores; "speed-up at equal case time" scales the speed-up by that slow-down (case time
with N workers / with 1), i.e. what the scheduling alone leaves of the ideal N.
"""

import argparse
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from harness.sweep.run import SweepOptions, run_case, run_sweep
from harness.sweep.spec import load_spec, parse_spec
from harness.sweep.results import read_results


def sweep_text(cases: int, t_end: float) -> str:
    speeds = [round(7.0 + 6.0 * k / max(cases // 2 - 1, 1), 4) for k in range(cases // 2)]
    return (f'name = "bench"\nscenario = "table4"\n[fixed]\n"simulation.t_end" = {t_end}\n'
            f'[vary]\n"initial.vx" = {speeds}\n"obstacles.1.epsilon" = [0.1, 0.3]\n')


def timed_sweep(sweep, workers: int, folder: Path) -> dict:
    import logging

    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0", worker_dashboard_address="127.0.0.1:0",
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        warm = sweep.cases[0]
        client.run(run_case, warm.data, str(sweep.scenario_path.parent))  # load the kernels everywhere
        started = time.perf_counter()
        run_sweep(sweep, folder, SweepOptions(scheduler=cluster.scheduler_address, progress=False))
        elapsed = time.perf_counter() - started
    rows = read_results(folder)[0].to_pylist()
    assert len(rows) == len(sweep.cases) and all(r["status"] == "completed" for r in rows)
    own = [r["wall_time"] for r in rows]
    overhead = (elapsed * workers - sum(own)) / len(rows)
    return {"workers": workers, "elapsed": elapsed, "rate": len(rows) / elapsed,
            "case": statistics.mean(own), "overhead": overhead}


def _spin(_=None) -> float:
    """Seconds for a fixed plain-Python loop (no I/O, no memory traffic)."""
    started = time.perf_counter()
    total = 0
    for i in range(10_000_000):
        total += i
    return time.perf_counter() - started


def machine_ceiling(workers: int) -> float:
    """The speed-up the machine itself gives `workers` CPU-bound processes against one: what
    bounds any sweep here, whatever its scheduling."""
    with ProcessPoolExecutor(workers) as pool:
        alone = min(pool.submit(_spin).result() for _ in range(2))
        together = max(pool.map(_spin, range(workers)))
    return workers * alone / together


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", type=int, default=24)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--t-end", type=float, default=2.0)
    parser.add_argument("--spec", help="a shipped SPEC or a SPEC file in place of the generated one")
    parser.add_argument("--reference", metavar="TREE", help="measure this checkout first (printed as the reference)")
    parser.add_argument("--rounds", type=int, default=1, help="with --reference: the reference and this tree in turn, N times")
    args = parser.parse_args()
    if not args.reference:
        measure(args)
        return
    import os
    import subprocess

    given, own = sys.argv[1:], []
    while given:  # the arguments without --reference TREE and --rounds N
        word, given = given[0], given[1:]
        if word in ("--reference", "--rounds"):
            given = given[1:]
        elif not word.startswith(("--reference=", "--rounds=")):
            own.append(word)
    command = [sys.executable, __file__, *own]
    env = {**os.environ, "PYTHONPATH": str(Path(args.reference).resolve())}
    for round_ in range(1, args.rounds + 1):
        print(f"round {round_}, reference {args.reference}:", flush=True)
        subprocess.run(command, env=env, check=True)
        print(f"round {round_}, this tree:", flush=True)
        measure(args)


def measure(args) -> None:
    """The figures of this tree (the one on sys.path)."""
    if args.spec:
        import dataclasses

        sweep = load_spec(args.spec)
        cases = sweep.cases[:args.cases] if "--cases" in sys.argv else sweep.cases
        sweep = dataclasses.replace(sweep, cases=cases)
    else:
        sweep = parse_spec(sweep_text(args.cases, args.t_end), "<benchmark>")
    base = str(sweep.scenario_path.parent)
    run_case(sweep.cases[0].data, base)
    started = time.perf_counter()
    for case in sweep.cases:
        run_case(case.data, base)
    serial = time.perf_counter() - started
    print(f"{len(sweep.cases)} cases of " + (f"SPEC {sweep.name}" if args.spec else f"Table 4, t_end {args.t_end} s"))
    print(f"in-process, one after another: {len(sweep.cases) / serial:.2f} cases/s "
          f"({serial / len(sweep.cases) * 1e3:.0f} ms per case)")
    print(f"{'workers':>7} {'elapsed s':>9} {'cases/s':>8} {'speed-up':>8} {'case ms':>8} "
          f"{'overhead ms':>11} {'overhead %':>10} {'speed-up at equal case time':>27}")
    first = None
    with tempfile.TemporaryDirectory() as folder:
        for workers in args.workers:
            result = timed_sweep(sweep, workers, Path(folder) / f"w{workers}")
            first = first or result
            print(f"{workers:>7} {result['elapsed']:>9.2f} {result['rate']:>8.2f} "
                  f"{result['rate'] / first['rate']:>8.2f} {result['case'] * 1e3:>8.0f} "
                  f"{result['overhead'] * 1e3:>11.1f} {100 * result['overhead'] / result['case']:>10.1f} "
                  f"{result['rate'] / first['rate'] * result['case'] / first['case']:>27.2f}")
    for workers in args.workers[1:]:
        print(f"this machine's own ceiling for {workers} CPU-bound processes (a plain loop, alone and "
              f"{workers} at once): {machine_ceiling(workers):.2f}x")


if __name__ == "__main__":
    main()
