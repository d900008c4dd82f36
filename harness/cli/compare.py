"""`lkfmu compare`: the controller kinds side by side on the same scenarios (harness.compare)."""

import sys

from harness.cli.paths import output_file, output_folder, writing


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
    sub.add_argument("--envelope", action="store_true",
                     help="under each condition of the robustness envelope too (harness.compare.ENVELOPE: mass, "
                          "inertia, friction, cornering stiffness, feedback delay, sensor noise, steering lag; "
                          "docs/robustness.md)")
    sub.add_argument("--map", metavar="PREFIX", help="with --envelope: the map of each kind as PREFIX_KIND.png")
    sub.add_argument("--quiet", action="store_true", help="no progress lines on standard error")
    sub.set_defaults(func=cmd_compare)


def cmd_compare(args) -> int:
    import json

    from harness.compare import ENVELOPE, compare, format_csv, format_table, plot_envelope, scenario_as
    from lkfmu.control import CONTROLLER_KINDS
    from lkfmu.errors import LkfmuError, ScenarioError
    from lkfmu.scenario import shipped_scenarios

    kinds = [k for k in args.kinds.split(",") if k]
    unknown = [k for k in kinds if k not in CONTROLLER_KINDS]
    if unknown or not kinds:
        raise ScenarioError(f"--kinds: unknown kind {unknown[0] if unknown else '(none)'!r} "
                            f"(known: {', '.join(CONTROLLER_KINDS)})")
    if args.map and not args.envelope:
        raise ScenarioError("--map: draws the envelope, give --envelope too")
    # every input and output checked before the first run
    output = output_file(args.output, "--output") if args.output else None
    plot_dir = output_folder(args.plot, "--plot") if args.plot else None
    maps = {kind: output_file(f"{args.map}_{kind}.png", "--map") for kind in kinds} if args.map else {}
    names = args.scenario or list(shipped_scenarios())
    for name in names:
        for kind in kinds:
            scenario_as(name, kind)
    rows = compare(names, kinds, progress=None if args.quiet else lambda row: print(
        f"{row['scenario']} ({row['kind']}, {row['condition']}): {row['verdict']}", flush=True, file=sys.stderr),
        plot_dir=plot_dir, conditions=tuple(ENVELOPE) if args.envelope else ("nominal",))
    text = {"json": lambda: json.dumps(rows, indent=2), "csv": lambda: format_csv(rows),
            "markdown": lambda: format_table(rows, markdown=True), "text": lambda: format_table(rows)}[args.format]()
    if output is None:
        print(text)
    else:
        try:
            with writing(output, "--output"):
                output.write_text(text + ("" if text.endswith("\n") else "\n"))
        except LkfmuError:
            print(text)  # the table is not lost with its file
            raise
    for kind, path in maps.items():  # after the table: a map that cannot be drawn loses no row
        with writing(path, "--map"):
            plot_envelope(rows, path, kind)
    return 0
