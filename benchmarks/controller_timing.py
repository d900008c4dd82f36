"""Controller time per sample, and real-time factors in-process and in FMU co-simulation.

    python benchmarks/controller_timing.py [--solver lm|lbfgsb] [--repeat N] [--no-cosim]

Pinned to one core. Per scenario and over all samples: controller wall time per sample
(median, p99, max), the in-process run's real-time factor (simulated / wall time) and the
co-simulation's (both FMUs through the fmpy master), so the FMU and master overhead shows.
The first run of each kind is a warm-up (numba loads its cache, FMUs are extracted).
"""

import argparse
import dataclasses
import os
import tempfile
from pathlib import Path

import numpy as np

from harness.cosim import CosimOptions, cosimulate
from lkfmu.fmu.build import build_fmus
from lkfmu.scenario import resolve_scenario, shipped_scenarios
from lkfmu.simulation import run_closed_loop


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solver", default="lm", choices=("lm", "lbfgsb"))
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-cosim", action="store_true", help="skip the FMU co-simulation")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    folder = Path(tempfile.mkdtemp(prefix="lkfmu_bench_"))
    options = None
    if not args.no_cosim:
        fmus = build_fmus(folder)
        options = CosimOptions(fmus["LaneKeepingController"], fmus["VehicleDynamics"], folder / "cache")
    print(f"solver {args.solver}, one core, {args.repeat} timed runs per scenario")
    print(f"{'scenario':16s}{'samples':>9s}{'median ms':>11s}{'p99 ms':>9s}{'max ms':>9s}"
          f"{'RTF':>8s}{'RTF FMU':>9s}")
    every = []
    for name in shipped_scenarios():
        scenario = resolve_scenario(name)
        if args.solver != "lm":
            scenario = dataclasses.replace(
                scenario, controller=dataclasses.replace(scenario.controller, solver=args.solver))
        run_closed_loop(scenario)  # warm-up
        solve, rtf = [], []
        for _ in range(args.repeat):
            result = run_closed_loop(scenario)
            solve.append(result.trace.column("solve_time", "samples"))
            rtf.append(scenario.t_end / result.wall_time)
        cosim_rtf = float("nan")
        if options is not None and args.solver == "lm":  # the FMUs run the scenario's own solver
            cosimulate(scenario, options)  # warm-up
            cosim_rtf = np.median([scenario.t_end / cosimulate(scenario, options).wall_time
                                   for _ in range(args.repeat)])
        solve = np.concatenate(solve) * 1e3
        every.append(solve)
        print(f"{name:16s}{len(solve) // args.repeat:9d}{np.median(solve):11.3f}"
              f"{np.percentile(solve, 99):9.3f}{solve.max():9.3f}{np.median(rtf):8.2f}{cosim_rtf:9.2f}")
    every = np.concatenate(every)
    print(f"{'all':16s}{len(every):9d}{np.median(every):11.3f}{np.percentile(every, 99):9.3f}"
          f"{every.max():9.3f}")


if __name__ == "__main__":
    main()
