"""`lkfmu compare`: the controller kinds side by side on the same scenarios (harness.compare)."""

import sys
from pathlib import Path


def register(commands) -> None:
    sub = commands.add_parser("compare", help="run the controller kinds on the same scenarios, one table")
    sub.add_argument("scenario", nargs="*", help="shipped scenario names or .toml files (default: all shipped)")
    sub.add_argument("--kinds", default="paper,mpc", help="comma-separated controller kinds (default paper,mpc)")
    sub.add_argument("--format", choices=("text", "markdown", "json", "csv"), default="text")
    sub.add_argument("--json", dest="format", action="store_const", const="json", help="same as --format json")
    sub.add_argument("--csv", dest="format", action="store_const", const="csv", help="same as --format csv")
    sub.add_argument("--output", help="write the table to this file instead of standard output")
    sub.add_argument("--plot", metavar="DIR", help="also write each run's files under DIR and, per scenario, "
                                                   "the kinds' paths and commands overlaid as PNG")
    sub.add_argument("--quiet", action="store_true", help="no progress lines on standard error")
    sub.set_defaults(func=cmd_compare)


def cmd_compare(args) -> int:
    import json

    from harness.compare import compare, format_csv, format_table
    from lkfmu.control import CONTROLLER_KINDS
    from lkfmu.errors import ScenarioError
    from lkfmu.scenario import shipped_scenarios

    kinds = [k for k in args.kinds.split(",") if k]
    unknown = [k for k in kinds if k not in CONTROLLER_KINDS]
    if unknown or not kinds:
        raise ScenarioError(f"--kinds: unknown kind {unknown[0] if unknown else '(none)'!r} "
                            f"(known: {', '.join(CONTROLLER_KINDS)})")
    names = args.scenario or list(shipped_scenarios())
    rows = compare(names, kinds, progress=None if args.quiet else lambda row: print(
        f"{row['scenario']} ({row['kind']}): {row['verdict']}", flush=True, file=sys.stderr),
        plot_dir=Path(args.plot) if args.plot else None)
    text = {"json": lambda: json.dumps(rows, indent=2), "csv": lambda: format_csv(rows),
            "markdown": lambda: format_table(rows, markdown=True), "text": lambda: format_table(rows)}[args.format]()
    if args.output:
        Path(args.output).write_text(text + ("" if text.endswith("\n") else "\n"))
    else:
        print(text)
    return 0
