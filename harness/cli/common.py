"""What the subcommands share: option types, the output options, and `execute`, which runs a
scenario into a run directory whose files are finished whatever happens."""

import argparse
import sys
from pathlib import Path

from lkfmu import interrupt
from lkfmu.errors import LkfmuError

DEFAULT_FMU_DIR = Path("build") / "fmu"
DEFAULT_SCENARIO = "table4"
UDP_EXAMPLE = "udp_multicast:239.74.163.2"  # a bus two processes share (inside a network namespace)


def positive(text: str) -> float:
    """An argparse type: a number > 0."""
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    if not (text.isdigit() and int(text) >= 1):
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return int(text)


def actuator_limits(text: str):
    """An argparse type: `key=value,...` of harness.can.actuator.ActuatorLimits."""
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


def add_vehicle_map_option(sub) -> None:
    """--vehicle-map, for a foreign vehicle FMU's names (harness.cosim.parse_vehicle_map)."""
    sub.add_argument("--vehicle-map", metavar="NAME=OURS,...",
                     help="the --vehicle-fmu's names for ours, e.g. steering_angle=delta,yaw_rate=r; values are "
                          "converted where the FMU declares units (docs/fmi-hosts.md)")


def add_output_options(sub) -> None:
    """--plot, --no-recording and --quiet of every command that records a run."""
    sub.add_argument("--plot", action="store_true", help="also write the PNG figures (see `lkfmu plot`)")
    sub.add_argument("--no-recording", action="store_true", help="write no run.rrd")
    sub.add_argument("--quiet", action="store_true", help="print only the run directory")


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


def _close(sinks, raised: BaseException) -> None:
    """Close every sink, each whatever the others do: `raised`, the error that stopped the run,
    is the one raised; a sink that cannot close for another reason says so in one line."""
    from harness.rundir import RunFilesError

    for sink in sinks:
        try:
            sink.close()
        except Exception as error:  # noqa: BLE001 - the others still close
            if not (isinstance(error, RunFilesError) and isinstance(raised, RunFilesError)):  # the same disk
                print(f"lkfmu: {' '.join(str(error).splitlines())}", file=sys.stderr)


def execute(scenario, args, start) -> int:
    """Make the run directory, run `start(sinks, progress)` with its sinks and finish the files
    whatever happens, so that an interrupted run leaves readable ones; a set-up that fails
    (an LkfmuError before the run's first event or row) removes the directory again. The exit
    status: 0 completed or stopped, 1 failed, 130 interrupted."""
    import shutil

    from harness.recording import BATCH_ROWS, REALTIME_BATCH_ROWS, RerunRecorder
    from harness.rundir import RunFiles, copy_track, run_directory, run_files_error, scenario_text, write_geometry
    from lkfmu.evaluation import evaluate, format_evaluation, write_evaluation
    from lkfmu.simulation import COMPLETED, INTERRUPTED, STOPPED

    if interrupt.pending():
        raise KeyboardInterrupt(interrupt.pending())  # before the run: nothing written
    text = scenario_text(scenario)
    directory, created = run_directory(args.out, scenario.name)
    sinks, files = [], None
    progress, close_progress = _progress(not args.quiet)
    try:
        files = RunFiles(directory, text)
        sinks.append(files)
        write_geometry(directory / "geometry.json", scenario)
        copy_track(directory, scenario)
        paced = getattr(args, "paced", False) or getattr(args, "realtime", False)  # a bus node or --realtime
        batch = REALTIME_BATCH_ROWS if paced else BATCH_ROWS
        recorder = None if args.no_recording else RerunRecorder(directory / "run.rrd", scenario, text, batch, paced)
        sinks += [recorder] if recorder else []
        result = start(sinks, progress)
    except BaseException as error:
        _close(sinks, error)
        if isinstance(error, LkfmuError) and created and not (files and files.started):
            shutil.rmtree(directory, ignore_errors=True)  # found at set-up: no run; a run's files stay
        raise
    finally:
        close_progress()
    try:
        files.close()
        evaluation = evaluate(result)
        if recorder:
            evaluation["recording"] = {"file": recorder.path.name, "application_id": "lkfmu",
                                       "recording_id": recorder.recording_id}
        try:
            write_evaluation(evaluation, directory / "evaluation.json")
        except OSError as error:
            raise run_files_error(directory / "evaluation.json", error) from error
        if recorder:
            recorder.finish(evaluation)
    except BaseException as error:
        _close(sinks, error)
        raise
    if args.plot:
        from harness.plots import plot_run

        plot_run(directory)
    if not args.quiet:
        print(format_evaluation(evaluation))
    print(f"run directory: {directory}")
    if result.status == INTERRUPTED:
        return 130
    if result.status in (COMPLETED, STOPPED):
        return 0
    print(f"lkfmu: run ended {result.status}: {' '.join(result.message.splitlines())}", file=sys.stderr)
    return 1
