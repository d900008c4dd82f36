"""Controller time per sample and real-time factor over the shipped scenarios.

    python benchmarks/controller_timing.py [--solver lm|lbfgsb] [--repeat N]

Pinned to one core. Prints, per scenario and over all samples: controller wall time per sample
(median, p99, max) and the closed-loop run's real-time factor (simulated / wall time). The
first run of each scenario is a warm-up (numba compiles or loads its cache) and is not counted.
"""

import argparse
import dataclasses
import os

import numpy as np

from lkfmu.scenario import resolve_scenario, shipped_scenarios
from lkfmu.simulation import run_closed_loop


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solver", default="lm", choices=("lm", "lbfgsb"))
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    print(f"solver {args.solver}, one core, {args.repeat} timed runs per scenario")
    print(f"{'scenario':16s}{'samples':>9s}{'median ms':>11s}{'p99 ms':>9s}{'max ms':>9s}{'RTF':>8s}")
    every = []
    for name in shipped_scenarios():
        scenario = resolve_scenario(name)
        scenario = dataclasses.replace(
            scenario, controller=dataclasses.replace(scenario.controller, solver=args.solver))
        run_closed_loop(scenario)  # warm-up
        solve, rtf = [], []
        for _ in range(args.repeat):
            result = run_closed_loop(scenario)
            solve.append(result.trace.column("solve_time", "samples"))
            rtf.append(scenario.t_end / result.wall_time)
        solve = np.concatenate(solve) * 1e3
        every.append(solve)
        print(f"{name:16s}{len(solve) // args.repeat:9d}{np.median(solve):11.3f}"
              f"{np.percentile(solve, 99):9.3f}{solve.max():9.3f}{np.median(rtf):8.2f}")
    every = np.concatenate(every)
    print(f"{'all':16s}{len(every):9d}{np.median(every):11.3f}{np.percentile(every, 99):9.3f}"
          f"{every.max():9.3f}")


if __name__ == "__main__":
    main()
