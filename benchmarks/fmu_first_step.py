"""The first doStep of each FMU in a fresh host process, as a foreign host sees it.

    python benchmarks/fmu_first_step.py [--fmu-dir DIR] [--runs N] [--fmi 2|3]

Each run starts a new Python process in which lkfmu is not importable (the FMU runs the copy it
carries, as in any host but lkfmu's harness), extracts both FMUs into a new temporary folder
(as fmpy and libcosim do), instantiates and initialises them with fmpy's low-level API and
times fmi2ExitInitializationMode (where the models load their compiled kernels) and the first
doStep, of the vehicle and then of the controller (it decides its first sample there). The first run on a machine compiles the kernels
into the per-user cache (lkfmu/_jit.py); later runs load them from there.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r'''
import json, sys, tempfile, time
sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
sys.path[:] = [p for p in sys.path if "__editable__" not in p and p not in ("", ".")]
from fmpy import extract, read_model_description, instantiate_fmu

STATE = {"X": 0.01, "Y": -1.0, "psi": 0.0, "vx": 10.0, "vy": 1.0, "r": 0.0}
times = {}
for path, inputs in ((sys.argv[1], {"delta": 0.03, "beta": -0.2}), (sys.argv[2], STATE)):
    description = read_model_description(path)
    unzipped = extract(path, tempfile.mkdtemp(prefix="host_unzip_"))
    fmu = instantiate_fmu(unzipped, description, "CoSimulation")
    refs = {v.name: v.valueReference for v in description.modelVariables}
    if description.fmiVersion == "2.0":
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal([refs[n] for n in inputs], list(inputs.values()))
    else:
        fmu.enterInitializationMode(startTime=0.0)
        fmu.setFloat64([refs[n] for n in inputs], list(inputs.values()))
    started = time.perf_counter()
    fmu.exitInitializationMode()
    initialised = time.perf_counter()
    fmu.doStep(0.0, 0.001)
    times[description.modelName] = (initialised - started, time.perf_counter() - initialised)
    fmu.terminate()
    fmu.freeInstance()
print(json.dumps(times))
'''


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fmu-dir", help="use the FMUs there (default: build them into a temporary folder)")
    parser.add_argument("--runs", type=int, default=4)
    parser.add_argument("--fmi", type=int, choices=(2, 3), default=2)
    args = parser.parse_args()
    if args.fmu_dir:
        folder = Path(args.fmu_dir)
    else:
        from lkfmu.fmu.build import build_fmus

        folder = Path(tempfile.mkdtemp(prefix="lkfmu_bench_"))
        build_fmus(folder, fmi=args.fmi)
    fmus = [str(folder / f"{name}.fmu") for name in ("VehicleDynamics", "LaneKeepingController")]
    print(f"first doStep in a fresh host process, FMI {args.fmi}, {args.runs} runs, pinned to one core")
    print("milliseconds: exitInitializationMode (it loads the kernels), first doStep")
    print(f"{'run':>4s}{'vehicle init':>14s}{'doStep':>8s}{'controller init':>17s}{'doStep':>8s}")
    for run in range(args.runs):
        done = subprocess.run(["taskset", "-c", "1", sys.executable, "-c", CHILD, *fmus], capture_output=True,
                              text=True, cwd=tempfile.gettempdir(), env={**os.environ, "PYTHONPATH": ""})
        if done.returncode != 0:
            raise SystemExit(f"run {run} failed:\n{done.stderr[-3000:]}")
        times = json.loads(done.stdout.strip().splitlines()[-1])
        (vehicle_init, vehicle_step), (controller_init, controller_step) = (
            times["VehicleDynamics"], times["LaneKeepingController"])
        print(f"{run:4d}{vehicle_init * 1e3:14.1f}{vehicle_step * 1e3:8.2f}{controller_init * 1e3:17.1f}"
              f"{controller_step * 1e3:8.2f}")


if __name__ == "__main__":
    main()
