"""`lkfmu simulate`: a scenario in-process, without FMUs or a bus."""

from harness.cli.common import add_output_options, execute
from harness.cli.paths import check_run_folders


def register(commands) -> None:
    sub = commands.add_parser("simulate", help="run a scenario in-process (no FMUs, no bus)")
    sub.add_argument("scenario", help="a shipped scenario's name or a scenario .toml file")
    sub.add_argument("--out", help="run directory (default: a new folder under runs/)")
    add_output_options(sub)
    sub.set_defaults(func=cmd_simulate, records_run=True)


def cmd_simulate(args) -> int:
    from lkfmu.scenario import resolve_scenario
    from lkfmu.simulation import run_closed_loop

    check_run_folders(args)
    scenario = resolve_scenario(args.scenario)
    return execute(scenario, args, lambda sinks, progress: run_closed_loop(scenario, sinks=sinks, progress=progress))
