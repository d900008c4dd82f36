"""`lkfmu build`: the FMUs and, for FMI 2.0, the system files and the kernels compiled ahead of time."""

import sys
from pathlib import Path

from harness.cli.common import DEFAULT_FMU_DIR, DEFAULT_SCENARIO
from harness.cli.paths import output_folder


def register(commands) -> None:
    sub = commands.add_parser("build", help="build LaneKeepingController.fmu and VehicleDynamics.fmu "
                                            "(and, for FMI 2.0, the system files LaneKeeping.ssp, OspSystemStructure.xml)")
    sub.add_argument("--out", help=f"folder (default {DEFAULT_FMU_DIR}, for FMI 3.0 build/fmu3)")
    sub.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    sub.add_argument("--scenario", default=DEFAULT_SCENARIO,
                     help=f"the system files' parameter values (default {DEFAULT_SCENARIO})")
    sub.set_defaults(func=cmd_build)


def cmd_build(args) -> int:
    from lkfmu.fmu.build import build_fmus
    from lkfmu.fmu.system import write_system_files
    from lkfmu.scenario import resolve_scenario

    out = output_folder(args.out or str(DEFAULT_FMU_DIR if args.fmi == 2 else DEFAULT_FMU_DIR.with_name("fmu3")),
                        "--out")
    if args.fmi == 2:
        resolve_scenario(args.scenario)  # the system files' scenario checked before the build
    files = build_fmus(out, force=True, fmi=args.fmi)
    if args.fmi == 2:  # fmpy.ssp and libcosim's OSP loader take FMI 2.0 FMUs
        files |= write_system_files(out, files, args.scenario)
        compile_kernels(out)
    for name, path in files.items():
        print(f"{name}: {path}")
    return 0


def compile_kernels(fmu_dir: Path) -> None:
    """Compile the kernels a run calls ahead of time (lkfmu/_aot.py), found by a short run of
    the FMUs in `fmu_dir` on each of `AOT_SCENARIOS` (Algorithm 1's and the NMPC's) and an
    in-process run of the first, once for these sources and this machine: later runs of either
    controller start without numba (every shipped scenario calls the same kernels with the
    same types). Then what other sources' versions and killed builds left in the cache is
    removed (lkfmu/_aot.py `prune`)."""
    from lkfmu._aot import build, prune
    from lkfmu._jit import AOT_SCENARIOS

    cli = [sys.executable, "-m", "harness.cli"]
    short = ["--stop-time", "0.3", "--quiet", "--no-recording", "--fmu-dir", str(fmu_dir.resolve())]
    line = build([*([*cli, "run", name, *short, "--out", f"run-{name}"] for name in AOT_SCENARIOS),
                  [*cli, "simulate", AOT_SCENARIOS[0], "--quiet", "--no-recording", "--out", "simulate"]])
    for line in (line, prune()):
        if line:
            print(line, file=sys.stderr)
