"""The `lkfmu` command line: thin subcommands over the library and the harness, a module each
(harness/cli/<command>.py, each with `register(commands)`); harness/cli/common.py holds what
they share."""

import argparse
import sys
from contextlib import nullcontext

from harness.cli import build, compare, dbc, nodes, plot, run, scenarios, simulate, sweep, view
from lkfmu import interrupt
from lkfmu.errors import LkfmuError

SUBCOMMANDS = (scenarios, simulate, build, run, nodes, plot, view, sweep, compare, dbc)  # in the order of --help


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lkfmu", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for module in SUBCOMMANDS:
        module.register(commands)
    return parser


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
    except BrokenPipeError:  # the reader went away (`lkfmu scenarios | head`): nothing more to say
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 0
