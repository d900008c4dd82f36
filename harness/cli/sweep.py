"""`lkfmu sweep` and `lkfmu sweep-plot`: thin commands over harness.sweep."""

import signal
from contextlib import contextmanager
from pathlib import Path

from harness.cli.common import positive, positive_int
from harness.cli.paths import output_folder
from lkfmu.errors import LkfmuError


def register(commands) -> None:
    sub = commands.add_parser("sweep", help="run a scenario sweep on Dask (one row per case)")
    sub.add_argument("spec", help="a sweep SPEC .toml (or a shipped SPEC's name: lkfmu/sweeps/)")
    sub.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                     help="an existing Dask scheduler (default: a local cluster on 127.0.0.1)")
    sub.add_argument("--workers", type=positive_int,
                     help="local worker processes (default: one per core); with --scheduler: wait for N workers")
    sub.add_argument("--scheduler-timeout", type=positive, default=30.0, metavar="SECONDS",
                     help="how long --scheduler may take to answer, and its workers to join (default 30)")
    sub.add_argument("--out", help="sweep folder (default: a new folder under runs/)")
    sub.add_argument("--resume", action="store_true", help="run only the cases --out has no row for")
    sub.add_argument("--keep-runs", action="store_true", help="a run directory per case under OUT/runs/")
    sub.add_argument("--plot", action="store_true", help="also draw the maps (see `lkfmu sweep-plot`)")
    sub.add_argument("--quiet", action="store_true", help="no progress bar")
    _plot_options(sub)
    sub.set_defaults(func=cmd_sweep)

    sub = commands.add_parser("sweep-plot", help="draw a sweep's success and clearance maps as PNG")
    sub.add_argument("results", help="a sweep folder or its results.parquet")
    _plot_options(sub)
    sub.set_defaults(func=cmd_sweep_plot)


def _plot_options(sub) -> None:
    sub.add_argument("--x", help="the varied field across (default: the SPEC's first)")
    sub.add_argument("--y", help="the varied field up (default: the SPEC's second)")
    sub.add_argument("--panel", help="a heatmap per value of this field (default: the SPEC's third, if any)")


def cmd_sweep(args) -> int:
    from harness.rundir import DEFAULT_ROOT, new_run_directory
    from harness.sweep.plot import map_fields
    from harness.sweep.run import SweepOptions, run_sweep
    from harness.sweep.spec import load_spec

    if args.resume and not args.out:
        raise LkfmuError("--resume needs --out, the folder of the sweep to complete")
    chosen = [option for option in ("x", "y", "panel") if getattr(args, option)]
    if chosen and not args.plot:
        raise LkfmuError(f"{', '.join(f'--{option}' for option in chosen)}: choose the map's fields, give --plot too")
    out = output_folder(args.out, "--out") if args.out else None
    sweep = load_spec(args.spec)  # every case validated: a bad SPEC stops here, before any run
    if args.plot:
        map_fields(sweep.fields, args.x, args.y, args.panel, sweep.source)
    directory = out or new_run_directory(DEFAULT_ROOT, f"sweep-{sweep.name}")
    options = SweepOptions(scheduler=args.scheduler, workers=args.workers, resume=args.resume,
                           keep_runs=args.keep_runs, progress=not args.quiet, timeout=args.scheduler_timeout)
    with _sigterm_as_ctrl_c():
        summary = run_sweep(sweep, directory, options)
    print(f"{sweep.name}: {summary.cases} cases, {summary.skipped} done before, {summary.done} run now, "
          f"{summary.failed} raised{', interrupted' if summary.interrupted else ''}")
    try:
        if args.plot and not summary.interrupted:
            _plot(directory, args)
    finally:  # a map that cannot be drawn still names the folder of the rows
        print(f"sweep directory: {directory}")
    if summary.interrupted:
        return 130
    return 1 if summary.failed else 0


@contextmanager
def _sigterm_as_ctrl_c():
    """SIGTERM stops a sweep as Ctrl-C does: the rows so far are kept, the cluster is stopped."""
    def stop(signum, frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _plot(results, args) -> None:
    from harness.sweep.plot import plot_sweep

    for path in plot_sweep(Path(results), x=args.x, y=args.y, panel=args.panel):
        print(path)


def cmd_sweep_plot(args) -> int:
    _plot(args.results, args)
    return 0
