"""What recording costs: real-time factors of in-process runs with and without run.rrd.

    python benchmarks/recording_overhead.py [--repeat N] [--reference TREE] [SCENARIO ...]
                                            (default: every shipped one)

Pinned to one core. Both variants write the CSV files (RunFiles); the difference is the Rerun
recorder alone (medians of N interleaved pairs, after a warm-up of each). Besides the real-time
factors and the recording's share of a recorded run's wall time: the recording's cost per run in
ms of wall time and of the process's CPU time (all threads: rerun encodes and writes in its own),
which a host busy with other jobs inflates less, and the recorder alone (`alone`): one run's sink
calls (rows, samples, events) replayed into fresh recorders, each opened, fed and closed as in
the run, without the simulation's noise around it (medians of N after a warm-up; rerun's
encoder threads on the same core). The target is a recording cost of at most 20 % of a run's
time. `--reference TREE` runs the same measurement on another checkout (e.g. main's) in a
subprocess, scenario by scenario in turn with this one, and prints both rows one above the other.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def timed(scenario, folder: Path, record: bool) -> tuple[float, float]:
    """Wall and CPU time of one run with its files (and the recording), their closing included."""
    from harness.recording import RerunRecorder
    from harness.rundir import RunFiles
    from lkfmu.simulation import run_closed_loop

    files = RunFiles(folder, "")
    sinks = [files] + ([RerunRecorder(folder / "run.rrd", scenario, "")] if record else [])
    started, cpu = time.perf_counter(), time.process_time()
    run_closed_loop(scenario, sinks=sinks)
    for sink in sinks:
        sink.close()
    return time.perf_counter() - started, time.process_time() - cpu


class _Calls:
    """A sink that keeps the calls it gets, to hand them to a recorder later."""

    def __init__(self):
        self.calls = []

    def add_steps(self, rows):
        self.calls.append(("add_steps", (np.array(rows),)))

    def add_samples(self, rows):
        self.calls.append(("add_samples", ([dict(row) for row in rows],)))

    def event(self, *args):
        self.calls.append(("event", args))

    def close(self):
        pass


def replayed(scenario, calls: _Calls, path: Path) -> tuple[float, float]:
    """Wall and CPU time of a recorder fed one run's sink calls, its close included."""
    from harness.recording import RerunRecorder

    started, cpu = time.perf_counter(), time.process_time()
    recorder = RerunRecorder(path, scenario, "")
    for method, args in calls.calls:
        getattr(recorder, method)(*args)
    recorder.close()
    return time.perf_counter() - started, time.process_time() - cpu


def measure(name: str, repeat: int) -> dict:
    """Median wall and CPU times of `repeat` interleaved pairs of runs and of the recorder alone,
    in this process."""
    from lkfmu.scenario import resolve_scenario
    from lkfmu.simulation import run_closed_loop

    scenario = resolve_scenario(name)
    root = Path(tempfile.mkdtemp(prefix="lkfmu_recording_"))
    timed(scenario, root / "warm-plain", False)
    timed(scenario, root / "warm", True)
    pairs = [(timed(scenario, root / f"p{k}", False), timed(scenario, root / f"r{k}", True))
             for k in range(repeat)]  # interleaved, so that drift hits both alike
    (plain, plain_cpu), (recorded, recorded_cpu) = np.median(pairs, axis=0)
    calls = _Calls()
    run_closed_loop(scenario, sinks=[calls])
    alone = [replayed(scenario, calls, root / f"a{k}.rrd") for k in range(repeat + 1)][1:]  # after a warm-up
    (alone, alone_cpu) = np.median(alone, axis=0)
    return {"t_end": scenario.t_end, "plain": plain, "recorded": recorded,
            "cost_cpu": float(np.median([r[1] - p[1] for p, r in pairs])), "alone": alone, "alone_cpu": alone_cpu}


def _row(label: str, figures: dict) -> str:
    plain, recorded = figures["plain"], figures["recorded"]
    return (f"{label:22s}{figures['t_end'] / plain:11.2f}{figures['t_end'] / recorded:14.2f}"
            f"{(recorded - plain) * 1e3:12.1f}{figures['cost_cpu'] * 1e3:10.1f}{(recorded - plain) / recorded:9.1%}"
            f"{figures['alone'] * 1e3:10.1f}{figures['alone_cpu'] * 1e3:10.1f}")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--reference", metavar="TREE", help="also measure this checkout (rows marked ref)")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one scenario's figures
    parser.add_argument("scenario", nargs="*", help="shipped scenario names (default: all)")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    if args.json:
        print(json.dumps(measure(args.scenario[0], args.repeat)))
        return
    from lkfmu.scenario import shipped_scenarios

    print(f"one core, medians of {args.repeat} interleaved pairs; cost = recorded - plain run, "
          f"share = cost / recorded run (wall time)")
    print(f"{'scenario':22s}{'RTF plain':>11s}{'RTF recorded':>14s}{'cost ms':>12s}{'cpu ms':>10s}{'share':>9s}"
          f"{'alone ms':>10s}{'cpu ms':>10s}")
    totals = {"ref": [0.0, 0.0], "": [0.0, 0.0]}
    for name in args.scenario or shipped_scenarios():
        rows = []
        if args.reference:
            command = [sys.executable, __file__, "--json", "--repeat", str(args.repeat), name]
            env = {**os.environ, "PYTHONPATH": str(Path(args.reference).resolve())}
            output = subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout
            rows.append(("ref", json.loads(output.splitlines()[-1])))
        rows.append(("", measure(name, args.repeat)))
        for tag, figures in rows:
            totals[tag][0] += figures["plain"]
            totals[tag][1] += figures["recorded"]
            print(_row(f"{name} ({tag})" if tag else name, figures), flush=True)
    for tag, (plain, recorded) in totals.items():
        if recorded:
            print(f"{'all' + (f' ({tag})' if tag else ''):22s}{'':25s}{(recorded - plain) * 1e3:12.1f}{'':10s}"
                  f"{(recorded - plain) / recorded:9.1%}")


if __name__ == "__main__":
    main()
