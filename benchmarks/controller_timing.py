"""Controller time per sample, real-time factors and the controller's share of the wall time,
in-process and in FMU co-simulation.

    python benchmarks/controller_timing.py [--solver lm|lbfgsb] [--repeat N] [--no-cosim]
                                           [--only NAME ...] [--reference TREE]

Pinned to one core. Per scenario and over all samples: controller wall time per sample
(median, p99), then real-time factors (simulated / wall time) and the controller's share of the
wall time (its solve times over the run's wall time) of
- `trace`: run_closed_loop alone (the trace kept in memory),
- `simulate`: as `lkfmu simulate` runs it, with the run files (CSV) and the recording (run.rrd),
  their closing included (the recording opens at the run's first steps, or at its close),
- `FMU`: the co-simulation of both FMUs through the fmpy master with the same sinks, as
  `lkfmu run --can none` does.
`cpu`: the real-time factor over the process's CPU time, which a host busy with other jobs
inflates less than the wall time. The first run of each kind is a warm-up (numba loads its cache, FMUs are extracted).
`--reference TREE` runs the same measurement on another checkout (e.g. main's) in a subprocess,
scenario by scenario in turn with this one, and prints both rows one above the other.
"""

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

COLUMNS = ("RTF trace", "cpu", "share", "RTF sim", "cpu", "share", "RTF FMU", "cpu", "share")


def _with_files(folder: Path, scenario):
    from harness.recording import RerunRecorder
    from harness.rundir import RunFiles

    folder.mkdir(parents=True, exist_ok=True)
    return [RunFiles(folder, ""), RerunRecorder(folder / "run.rrd", scenario, "")]


def _timed(run, scenario, repeat: int, folder: Path | None):
    """Median real-time factors (over wall and over CPU time) and controller share of `repeat`
    runs after a warm-up."""
    rtf, cpu, share, solve = [], [], [], None
    for k in range(repeat + 1):
        sinks = _with_files(folder / str(k), scenario) if folder else []
        started, wall = time.process_time(), time.perf_counter()
        result = run(scenario, sinks)
        for sink in sinks:  # the files' and the recording's last writes are the run's too
            sink.close()
        used, wall = time.process_time() - started, time.perf_counter() - wall
        if k:
            times = result.trace.column("solve_time", "samples")
            solve = times if solve is None else np.concatenate([solve, times])
            rtf.append(scenario.t_end / wall)
            cpu.append(scenario.t_end / used)
            share.append(times.sum() / wall)
    return float(np.median(rtf)), float(np.median(cpu)), float(np.median(share)), solve


def measure(name: str, solver: str, repeat: int, cosim: bool) -> dict:
    """The figures of one scenario, in this process."""
    from lkfmu.scenario import resolve_scenario
    from lkfmu.simulation import run_closed_loop

    scenario = resolve_scenario(name)
    if solver != "lm":
        scenario = dataclasses.replace(scenario, controller=dataclasses.replace(scenario.controller, solver=solver))
    folder = Path(tempfile.mkdtemp(prefix="lkfmu_bench_"))

    def in_process(s, sinks):
        return run_closed_loop(s, sinks=sinks)

    trace = _timed(in_process, scenario, repeat, None)
    files = _timed(in_process, scenario, repeat, folder / "sim")
    figures = {"samples": len(trace[3]) // repeat, "median": float(np.median(trace[3]) * 1e3),
               "p99": float(np.percentile(trace[3], 99) * 1e3),
               "values": [*trace[:3], *files[:3], *[float("nan")] * 3]}
    if cosim and solver == "lm":  # the FMUs run the scenario's own solver
        from harness.cosim import CosimOptions, cosimulate
        from lkfmu.fmu.build import build_fmus

        fmus = build_fmus(folder / "fmu")
        options = CosimOptions(fmus["LaneKeepingController"], fmus["VehicleDynamics"], folder / "cache")
        fmu = _timed(lambda s, sinks: cosimulate(s, options, sinks=sinks), scenario, repeat, folder / "fmu_run")
        figures["values"][6:] = fmu[:3]
    return figures


def _row(label: str, figures: dict) -> str:
    values = "".join(f"{v:10.2f}" if k % 3 == 0 else f"{v:6.2f}" if k % 3 == 1 else f"{v:7.0%}"
                     for k, v in enumerate(figures["values"]))
    return f"{label:22s}{figures['samples']:8d}{figures['median']:8.3f}{figures['p99']:8.3f}{values}"


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--solver", default="lm", choices=("lm", "lbfgsb"))
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-cosim", action="store_true", help="skip the FMU co-simulation")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="these shipped scenarios only")
    parser.add_argument("--reference", metavar="TREE", help="also measure this checkout (rows marked ref)")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one scenario's figures
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    from lkfmu.scenario import shipped_scenarios

    names = args.only or list(shipped_scenarios())
    if args.json:
        print(json.dumps(measure(names[0], args.solver, args.repeat, not args.no_cosim)))
        return
    print(f"solver {args.solver}, one core, medians of {args.repeat} timed runs per scenario; "
          f"share = the controller's solve time / wall time")
    print(f"{'scenario':22s}{'samples':>8s}{'med ms':>8s}{'p99 ms':>8s}"
          + "".join(f"{c:>10s}" if k % 3 == 0 else f"{c:>6s}" if k % 3 == 1 else f"{c:>7s}"
                    for k, c in enumerate(COLUMNS)))
    for name in names:
        if args.reference:
            command = [sys.executable, __file__, "--json", "--only", name, "--solver", args.solver,
                       "--repeat", str(args.repeat)] + (["--no-cosim"] if args.no_cosim else [])
            env = {**os.environ, "PYTHONPATH": str(Path(args.reference).resolve())}
            output = subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout
            print(_row(f"{name} (ref)", json.loads(output.splitlines()[-1])), flush=True)
        print(_row(name, measure(name, args.solver, args.repeat, not args.no_cosim)), flush=True)


if __name__ == "__main__":
    main()
