"""Real-time factor of `lkfmu run` and the controller's share of its wall time, with the
virtual bus (the default) and without a bus (`--can none`), the run files and the recording.

    python benchmarks/cosim_timing.py [--repeat N] [--reference TREE] [--only NAME ...] [--cpu K]
    python benchmarks/cosim_timing.py --calls [--repeat N]
    python benchmarks/cosim_timing.py --start [--repeat N] [--reference TREE]

Pinned to one core. Each tree (this one; with `--reference`, that checkout beside it, in turn
scenario by scenario) runs in a process of its own: a warm-up run of each kind (it builds the
FMUs into a temporary folder and loads numba's cache), then N timed runs through the command
line's own `main`. Per kind: the real-time factor over the run's wall time (evaluation.json's,
from the FMUs' loading to the end of the stepping), over the process's CPU time of the whole
command (`cpu`: with the scenario's loading and the files' finishing; a host busy with other
jobs inflates it less than the wall time), and `share`: the controller's solve times
(samples.csv) over that wall time; medians of the N runs.

`--calls`: the cost of one FMI call on the vehicle FMU (get the six states, set the command,
a 1 ms doStep, a 20 ms doStep with its 20 states read from `step_states`) through fmpy's
FMU2Slave methods and through the harness's prepared calls (harness/fmu_unit.py), in turn,
medians of N rounds of 2,000 calls each [us].

`--start`: the CPU time of the two FMUs' start in a process that has started them before (a
benchmark's, the test suite's or a library user's next `cosimulate`): both `FmuUnit`s made,
the vehicle started as the master starts it, the controller started; the least of 3 N rounds
[ms], in each tree (this one; with `--reference`, that one first) in a process of its own.
"""

import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

KINDS = {"bus": [], "none": ["--can", "none"]}  # the run's options
SCENARIOS = ("table3", "table4", "table4_mpc", "straight_highway_20")


def measure(name: str, repeat: int) -> dict:
    """The figures of one scenario, in this process: {kind: (RTF, RTF over CPU, share)}."""
    import statistics

    from harness.cli import main

    folder = Path(tempfile.mkdtemp(prefix="lkfmu_cosim_"))
    figures = {}
    for kind, options in KINDS.items():
        rtf, cpu, share = [], [], []
        for k in range(repeat + 1):
            out = folder / f"{kind}{k}"
            started = time.process_time()
            if main(["run", name, "--quiet", "--out", str(out), "--fmu-dir", str(folder / "fmu"), *options]):
                raise SystemExit(f"lkfmu run {name} {' '.join(options)} failed")
            used = time.process_time() - started
            metrics = json.loads((out / "evaluation.json").read_text())["metrics"]
            with open(out / "samples.csv") as file:
                solve = sum(float(row["solve_time"]) for row in csv.DictReader(file))
            if k:  # the first: the warm-up
                wall = metrics["wall_time"]
                rtf.append(metrics["real_time_factor"])
                cpu.append(metrics["real_time_factor"] * wall / used)  # simulated time / CPU time
                share.append(solve / wall)
        figures[kind] = [statistics.median(v) for v in (rtf, cpu, share)]
    return figures


def calls(repeat: int) -> None:
    """Print the per-call figures of `--calls`."""
    import statistics

    from harness.cosim import COMMAND
    from harness.fmu_unit import FmuUnit
    from lkfmu.fmu.build import build_fmus
    from lkfmu.fmu.vehicle import STEP_STATES, decode_states
    from lkfmu.scenario import resolve_scenario
    from lkfmu.vehicle import STATE_NAMES

    folder = Path(tempfile.mkdtemp(prefix="lkfmu_calls_"))
    scenario = resolve_scenario("table4")
    vehicle = FmuUnit(build_fmus(folder / "fmu", names=("VehicleDynamics",))["VehicleDynamics"], "vehicle",
                      folder / "cache")
    vehicle.start(0.0, 1e3, {"scenario": str(Path(scenario.source).resolve())})
    states = [vehicle.variables[n].valueReference for n in STATE_NAMES]
    command = [vehicle.variables[n].valueReference for n in COMMAND]
    clock = [0.0]

    def fmpy_step():
        vehicle.fmu.doStep(currentCommunicationPoint=clock[0], communicationStepSize=1e-3)
        clock[0] += 1e-3

    def prepared_step():
        vehicle.do_step(clock[0], 1e-3)
        clock[0] += 1e-3

    block = [vehicle.variables[STEP_STATES].valueReference]

    def fmpy_sample():
        vehicle.fmu.doStep(currentCommunicationPoint=clock[0], communicationStepSize=20e-3)
        decode_states(vehicle.fmu.getString(block)[0])
        clock[0] += 20e-3

    def prepared_sample():
        vehicle.do_step(clock[0], 20e-3)
        decode_states(vehicle.get_strings((STEP_STATES,))[0])
        clock[0] += 20e-3

    kinds = {"get 6 states": (lambda: vehicle.fmu.getReal(states), lambda: vehicle.get_reals(STATE_NAMES)),
             "set the command": (lambda: vehicle.fmu.setReal(command, [0.0, 0.0]),
                                 lambda: vehicle.set_reals(COMMAND, (0.0, 0.0))),
             "doStep 1 ms": (fmpy_step, prepared_step),
             "doStep 20 ms, states": (fmpy_sample, prepared_sample)}
    print(f"one core, per call [us], medians of {repeat} rounds of 2000 calls (load average "
          f"{' '.join(f'{v:.1f}' for v in os.getloadavg())})")
    print(f"{'call':20s}{'fmpy':>8s}{'prepared':>10s}")
    for name, ways in kinds.items():
        rounds = [[], []]
        for _ in range(repeat):
            for k, call in enumerate(ways):
                started = time.perf_counter()
                for _ in range(2000):
                    call()
                rounds[k].append((time.perf_counter() - started) / 2000 * 1e6)
        print(f"{name:20s}{statistics.median(rounds[0]):8.2f}{statistics.median(rounds[1]):10.2f}")
    vehicle.close()


def start_figures(repeat: int) -> list[float]:
    """The least CPU times [ms] of `--start`'s three parts over 3 * `repeat` rounds."""
    from harness.cosim import start_vehicle, vehicle_units
    from harness.fmu_unit import FmuUnit
    from lkfmu.fmu.build import build_fmus
    from lkfmu.scenario import resolve_scenario

    folder = Path(tempfile.mkdtemp(prefix="lkfmu_start_"))
    scenario = resolve_scenario("table4")
    fmus = build_fmus(folder / "fmu")
    parameters = {"scenario": str(Path(scenario.source).resolve()), "simulation.step": scenario.step,
                  "simulation.t_end": scenario.t_end}
    rounds = []
    for k in range(3 * repeat + 1):  # the first: the process's first start
        marks = [time.process_time()]
        controller = FmuUnit(fmus["LaneKeepingController"], "controller", folder / "cache")
        vehicle = FmuUnit(fmus["VehicleDynamics"], "vehicle", folder / "cache", None, vehicle_units())
        marks.append(time.process_time())
        start_vehicle(vehicle, scenario, scenario.step, print)
        marks.append(time.process_time())
        controller.start(0.0, scenario.t_end, parameters)
        marks.append(time.process_time())
        controller.close()
        vehicle.close()
        if k:
            rounds.append([(b - a) * 1e3 for a, b in zip(marks, marks[1:])])
    return [min(part) for part in zip(*rounds)]


def _row(label: str, figures: dict) -> str:
    return f"{label:28s}" + "".join(f"{rtf:10.2f}{cpu:7.2f}{share:7.0%}" for rtf, cpu, share in figures.values())


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--only", nargs="+", metavar="NAME", help=f"these scenarios (default {' '.join(SCENARIOS)})")
    parser.add_argument("--reference", metavar="TREE", help="also measure this checkout (rows marked ref)")
    parser.add_argument("--cpu", type=int, help="the core to pin to (default: the first allowed)")
    parser.add_argument("--calls", action="store_true", help="the cost of single FMI calls, fmpy's and prepared")
    parser.add_argument("--start", action="store_true", help="the CPU time of the FMUs' start, run after run")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one scenario's figures
    args = parser.parse_args()
    os.sched_setaffinity(0, {args.cpu if args.cpu is not None else min(os.sched_getaffinity(0))})
    here = Path(__file__).resolve().parents[1]
    if args.calls:
        sys.path.insert(0, str(here))  # this tree's harness, not an installed one
        calls(args.repeat)
        return
    if args.start and args.json:
        print(json.dumps(start_figures(args.repeat)))
        return
    if args.start:
        print(f"one core, CPU time [ms], least of {3 * args.repeat} starts after a first (load average "
              f"{' '.join(f'{v:.1f}' for v in os.getloadavg())})")
        print(f"{'tree':8s}{'FmuUnit x2':>12s}{'vehicle':>10s}{'controller':>12s}{'sum':>8s}")
        for label, tree in ([("ref", Path(args.reference).resolve())] if args.reference else []) + [("this", here)]:
            command = [sys.executable, __file__, "--start", "--json", "--repeat", str(args.repeat)]
            env = {**os.environ, "PYTHONPATH": str(tree)}
            output = subprocess.run(command, env=env, cwd=tempfile.gettempdir(), check=True,
                                    capture_output=True, text=True).stdout
            parts = json.loads(output.splitlines()[-1])
            print(f"{label:8s}" + "".join(f"{v:{w}.1f}" for v, w in zip(parts, (12, 10, 12))) + f"{sum(parts):8.1f}")
        return
    names = args.only or SCENARIOS
    if args.json:
        print(json.dumps(measure(names[0], args.repeat)))
        return
    print(f"one core, medians of {args.repeat} timed runs (load average "
          f"{' '.join(f'{v:.1f}' for v in os.getloadavg())}); share = the controller's solve time / wall time")
    print(f"{'scenario':28s}" + "".join(f"{'RTF ' + kind:>10s}{'cpu':>7s}{'share':>7s}" for kind in KINDS))
    for name in names:
        for label, tree in ([("ref", Path(args.reference).resolve())] if args.reference else []) + [("", here)]:
            command = [sys.executable, __file__, "--json", "--only", name, "--repeat", str(args.repeat)]
            env = {**os.environ, "PYTHONPATH": str(tree)}
            output = subprocess.run(command, env=env, cwd=tempfile.gettempdir(), check=True,
                                    capture_output=True, text=True).stdout
            print(_row(f"{name} ({label})" if label else name, json.loads(output.splitlines()[-1])), flush=True)
    print(f"(load average at the end {' '.join(f'{v:.1f}' for v in os.getloadavg())})")


if __name__ == "__main__":
    main()
