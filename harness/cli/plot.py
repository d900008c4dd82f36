"""`lkfmu plot`: the paper's figures of a run as PNG."""

from pathlib import Path


def register(commands) -> None:
    sub = commands.add_parser("plot", help="write the paper's figures of a run as PNG")
    sub.add_argument("run_dir")
    sub.set_defaults(func=cmd_plot)


def cmd_plot(args) -> int:
    from harness.plots import plot_run

    for path in plot_run(Path(args.run_dir)):
        print(path)
    return 0
