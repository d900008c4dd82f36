"""The `lkfmu` command line: thin subcommands over the library and the harness."""

import argparse
import sys
from contextlib import nullcontext
from pathlib import Path

from lkfmu import interrupt
from lkfmu.errors import LkfmuError

DEFAULT_ROOT = Path("runs")
DEFAULT_FMU_DIR = Path("build") / "fmu"
DEFAULT_SCENARIO = "table4"


def _scenario_text(scenario) -> str:
    path = Path(scenario.source)
    return path.read_text() if path.is_file() else ""


def _progress(enabled: bool):
    """A progress bar that appears only on runs longer than a second or so."""
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=1000, delay=1.0, leave=False, file=sys.stderr, disable=not sys.stderr.isatty(),
               bar_format="{l_bar}{bar}| {elapsed}<{remaining}")

    def update(fraction):
        bar.update(round(fraction * 1000) - bar.n)

    return update, bar.close


def cmd_scenarios(args) -> int:
    from lkfmu.scenario import load_scenario, shipped_scenarios

    for name, path in shipped_scenarios().items():
        scenario = load_scenario(path)
        first_line = scenario.description.strip().splitlines()[0] if scenario.description else ""
        print(f"{name:16s} {first_line}")
    return 0


def _execute(scenario, args, start) -> int:
    """Make the run directory, run `start(sinks, progress)` with its sinks and finish the files
    whatever happens, so that an interrupted run leaves readable ones; a set-up that fails
    (an LkfmuError) removes the directory again."""
    import shutil

    from harness.recording import BATCH_ROWS, REALTIME_BATCH_ROWS, RerunRecorder
    from harness.rundir import RunFiles, write_geometry
    from lkfmu.evaluation import evaluate, format_evaluation, write_evaluation
    from lkfmu.simulation import COMPLETED, INTERRUPTED, STOPPED

    if interrupt.pending():
        raise KeyboardInterrupt(interrupt.pending())  # before the run: nothing written
    directory, created = _run_directory(args, scenario)
    text = _scenario_text(scenario)
    sinks = []
    progress, close_progress = _progress(not args.quiet)
    try:
        files = RunFiles(directory, text)
        sinks.append(files)
        write_geometry(directory / "geometry.json", scenario)
        paced = getattr(args, "paced", False) or getattr(args, "realtime", False)  # a bus node or --realtime
        batch = REALTIME_BATCH_ROWS if paced else BATCH_ROWS
        recorder = None if args.no_recording else RerunRecorder(directory / "run.rrd", scenario, text, batch, paced)
        sinks += [recorder] if recorder else []
        result = start(sinks, progress)
    except BaseException as error:
        for sink in sinks:
            sink.close()
        if isinstance(error, LkfmuError) and created:
            shutil.rmtree(directory, ignore_errors=True)
        raise
    finally:
        close_progress()
    files.close()
    evaluation = evaluate(result)
    if recorder:
        evaluation["recording"] = {"file": recorder.path.name, "application_id": "lkfmu",
                                   "recording_id": recorder.recording_id}
    write_evaluation(evaluation, directory / "evaluation.json")
    if recorder:
        recorder.finish(evaluation)
    if args.plot:
        from harness.plots import plot_run

        plot_run(directory)
    if not args.quiet:
        print(format_evaluation(evaluation))
    print(f"run directory: {directory}")
    if result.status == INTERRUPTED:
        return 130
    return 0 if result.status in (COMPLETED, STOPPED) else 1


def _run_directory(args, scenario) -> tuple[Path, bool]:
    """The run directory (made here) and whether it is new (else --out named an existing one)."""
    from harness.rundir import new_run_directory

    if not args.out:
        return new_run_directory(DEFAULT_ROOT, scenario.name), True
    directory = Path(args.out)
    created = not directory.exists()
    directory.mkdir(parents=True, exist_ok=True)
    return directory, created


def cmd_simulate(args) -> int:
    from lkfmu.scenario import resolve_scenario
    from lkfmu.simulation import run_closed_loop

    scenario = resolve_scenario(args.scenario)
    return _execute(scenario, args,
                    lambda sinks, progress: run_closed_loop(scenario, sinks=sinks, progress=progress))


def cmd_build(args) -> int:
    from lkfmu.fmu.build import build_fmus
    from lkfmu.fmu.system import write_system_files

    out = Path(args.out or (DEFAULT_FMU_DIR if args.fmi == 2 else DEFAULT_FMU_DIR.with_name("fmu3")))
    files = build_fmus(out, force=True, fmi=args.fmi)
    if args.fmi == 2:  # fmpy.ssp and libcosim's OSP loader take FMI 2.0 FMUs
        files |= write_system_files(out, files, args.scenario)
    for name, path in files.items():
        print(f"{name}: {path}")
    return 0


def _actuator_limits(text: str):
    import dataclasses

    from harness.can.actuator import ActuatorLimits

    fields = {f.name: f.type for f in dataclasses.fields(ActuatorLimits)}
    values = {}
    for item in filter(None, text.split(",")):
        key, _, value = item.partition("=")
        if key not in fields:
            raise argparse.ArgumentTypeError(f"unknown actuator setting {key!r} (known: {', '.join(fields)})")
        try:
            values[key] = int(value) if fields[key] in (int, "int") else float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"actuator setting {key} needs a number, got {value!r}") from None
    try:
        return ActuatorLimits(**values)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def cmd_run(args) -> int:
    if args.nodes:  # ecu and plant as two processes (harness/nodes/launcher.py)
        from harness.nodes.launcher import run_nodes

        return run_nodes(args)
    from harness.can.codec import FrameCodec
    from harness.can.faults import parse_fault
    from harness.can.loop import CanOptions
    from harness.can.secoc import load_key
    from harness.cosim import CosimOptions, cosimulate, with_overrides
    from lkfmu.fmu.build import build_fmus
    from lkfmu.scenario import resolve_scenario

    scenario = resolve_scenario(args.scenario)
    if args.can == "none" and (args.fault or args.state_over_can or args.realtime or args.secoc_key):
        raise LkfmuError("--fault, --state-over-can, --realtime and --secoc-key need a bus (not --can none)")
    codec = FrameCodec() if args.fault else None
    for text in args.fault:  # every input checked before the run directory exists
        parse_fault(text, codec)
    with_overrides(scenario, args.step, args.stop_time)
    secoc_key = load_key(args.secoc_key) if args.secoc_key else None
    fmu_dir = Path(args.fmu_dir)
    fmus = build_fmus(fmu_dir)
    can = None if args.can == "none" else CanOptions(
        bus=args.can, state_over_can=args.state_over_can, faults=tuple(args.fault),
        limits=args.actuator or _actuator_limits(""), realtime=args.realtime, secoc_key=secoc_key)

    def start(sinks, progress):
        options = CosimOptions(
            controller_fmu=fmus["LaneKeepingController"],
            vehicle_fmu=Path(args.vehicle_fmu) if args.vehicle_fmu else fmus["VehicleDynamics"],
            cache=fmu_dir / ".extracted", step=args.step, stop_time=args.stop_time, can=can,
            log_directory=sinks[0].directory)
        return cosimulate(scenario, options, sinks=sinks, progress=progress)

    return _execute(scenario, args, start)


def cmd_plot(args) -> int:
    from harness.plots import plot_run

    for path in plot_run(Path(args.run_dir)):
        print(path)
    return 0


def cmd_view(args) -> int:
    import os
    import shutil
    import subprocess

    recording = Path(args.run_dir) / "run.rrd"
    if not recording.is_file():
        raise LkfmuError(f"{recording}: no recording (was the run made with --no-recording?)")
    viewer = shutil.which("rerun")
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) or viewer is None:
        print(f"no display here{'' if viewer else ' (and no rerun viewer on PATH)'}. On a machine with one:\n"
              f"    rerun {recording}\n"
              f"or serve the web viewer from here and open the URL it prints in a browser:\n"
              f"    rerun --web-viewer {recording}")
        return 0
    return subprocess.call([viewer, str(recording)])


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lkfmu", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)

    sub = commands.add_parser("scenarios", help="list the shipped scenarios")
    sub.set_defaults(func=cmd_scenarios)

    sub = commands.add_parser("simulate", help="run a scenario in-process (no FMUs, no bus)")
    sub.add_argument("scenario", help="a shipped scenario's name or a scenario .toml file")
    sub.add_argument("--out", help="run directory (default: a new folder under runs/)")
    _output_options(sub)
    sub.set_defaults(func=cmd_simulate, records_run=True)

    sub = commands.add_parser("build", help="build LaneKeepingController.fmu and VehicleDynamics.fmu "
                                            "(and, for FMI 2.0, the system files LaneKeeping.ssp, OspSystemStructure.xml)")
    sub.add_argument("--out", help=f"folder (default {DEFAULT_FMU_DIR}, for FMI 3.0 build/fmu3)")
    sub.add_argument("--fmi", type=int, choices=(2, 3), default=2, help="FMI version (default 2)")
    sub.add_argument("--scenario", default=DEFAULT_SCENARIO,
                     help=f"the system files' parameter values (default {DEFAULT_SCENARIO})")
    sub.set_defaults(func=cmd_build)

    sub = commands.add_parser("run", help="co-simulate a scenario with the FMUs (the main job)")
    sub.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                     help=f"a shipped scenario's name or a .toml file (default {DEFAULT_SCENARIO})")
    sub.add_argument("--out", help="run directory (default: a new folder under runs/)")
    sub.add_argument("--step", type=_positive, help="largest communication step [s] (default: the scenario's)")
    sub.add_argument("--stop-time", type=_positive,
                     help="stop time [s] (default: the scenario's t_end; also sets dt_max = t_end / N_d)")
    sub.add_argument("--vehicle-fmu", help="an external vehicle FMU in place of VehicleDynamics.fmu "
                                           "(inputs delta, beta; outputs X, Y, psi, vx, vy, r)")
    sub.add_argument("--fmu-dir", default=str(DEFAULT_FMU_DIR),
                     help=f"where the FMUs are built when missing or stale (default {DEFAULT_FMU_DIR})")
    sub.add_argument("--can", default="virtual",
                     help="the bus: virtual (default, in-process), socketcan:vcan0, any python-can "
                          "INTERFACE:CHANNEL, or none (commands straight to the vehicle)")
    sub.add_argument("--state-over-can", action="store_true",
                     help="the controller takes the vehicle state from the bus as well")
    sub.add_argument("--fault", action="append", default=[], metavar="KIND[:key=value,...]",
                     help="inject faults: drop, delay, corrupt, replay, spoof, forge; keys rate, start, end, at, "
                          "message, delay, seed (repeatable; see harness/can/faults.py)")
    sub.add_argument("--actuator", type=_actuator_limits, metavar="key=value,...",
                     help="actuator limits, e.g. max_steering_rate=2,stale_cycles=5")
    sub.add_argument("--secoc-key", metavar="FILE", help="authenticate the commands (AUTOSAR SecOC profile 1) "
                                                         "with the AES-128 key in FILE: 16 raw bytes or 32 hex digits")
    sub.add_argument("--realtime", action="store_true", help="pace to the wall clock")
    _output_options(sub)
    sub.set_defaults(func=cmd_run, records_run=True)

    from harness.nodes.commands import add_node_commands  # lkfmu ecu, lkfmu plant, run --nodes

    add_node_commands(commands, sub, _output_options, _actuator_limits)

    sub = commands.add_parser("plot", help="write the paper's figures of a run as PNG")
    sub.add_argument("run_dir")
    sub.set_defaults(func=cmd_plot)

    sub = commands.add_parser("view", help="open a run's recording in the Rerun viewer")
    sub.add_argument("run_dir")
    sub.set_defaults(func=cmd_view)

    from harness.sweep.command import add_commands as add_sweep_commands

    add_sweep_commands(commands)  # sweep, sweep-plot

    from harness.compare import add_parser as add_compare

    add_compare(commands)
    return parser


def _output_options(sub) -> None:
    sub.add_argument("--plot", action="store_true", help="also write the PNG figures (see `lkfmu plot`)")
    sub.add_argument("--no-recording", action="store_true", help="write no run.rrd")
    sub.add_argument("--quiet", action="store_true", help="print only the run directory")


def main(argv=None) -> int:
    """The CLI; `argv` None: the process's own arguments (then signals stay deferred to its end)."""
    args = build_parser().parse_args(argv)
    records_run = getattr(args, "records_run", False)  # a run: signals deferred to its next step
    try:
        with interrupt.deferred_signals(restore=argv is not None) if records_run else nullcontext():
            return args.func(args)
    except LkfmuError as error:
        print(f"lkfmu: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lkfmu: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
