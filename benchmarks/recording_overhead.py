"""What recording costs: real-time factors of in-process runs with and without run.rrd.

    python benchmarks/recording_overhead.py [--repeat N] [SCENARIO ...]   (default: every shipped one)

Pinned to one core. Both variants write the CSV files (RunFiles); the difference is the Rerun
recorder alone (medians of N interleaved pairs). The target is a recording cost of at most 20 % of a
run's time.
"""

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from harness.recording import RerunRecorder
from harness.rundir import RunFiles
from lkfmu.scenario import resolve_scenario, shipped_scenarios
from lkfmu.simulation import run_closed_loop


def timed(scenario, folder: Path, record: bool) -> float:
    files = RunFiles(folder, "")
    sinks = [files] + ([RerunRecorder(folder / "run.rrd", scenario, "")] if record else [])
    started = time.perf_counter()
    run_closed_loop(scenario, sinks=sinks)
    for sink in sinks:
        sink.close()
    return time.perf_counter() - started


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("scenario", nargs="*", help="shipped scenario names (default: all)")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    root = Path(tempfile.mkdtemp(prefix="lkfmu_recording_"))
    print(f"{'scenario':16s}{'RTF plain':>11s}{'RTF recorded':>14s}{'recording cost':>16s}")
    plain_total = recorded_total = 0.0
    for name in args.scenario or shipped_scenarios():
        scenario = resolve_scenario(name)
        timed(scenario, root / f"{name}-warm", True)  # warm-up
        pairs = [(timed(scenario, root / f"{name}-p{k}", False), timed(scenario, root / f"{name}-r{k}", True))
                 for k in range(args.repeat)]  # interleaved, so that drift hits both alike
        plain, recorded = np.median(pairs, axis=0)
        plain_total += plain
        recorded_total += recorded
        print(f"{name:16s}{scenario.t_end / plain:11.2f}{scenario.t_end / recorded:14.2f}"
              f"{(recorded - plain) / recorded:15.1%}")
    print(f"{'all':16s}{'':25s}{(recorded_total - plain_total) / recorded_total:15.1%}")


if __name__ == "__main__":
    main()
