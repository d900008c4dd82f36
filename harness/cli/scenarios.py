"""`lkfmu scenarios`: the shipped scenarios, one line each."""


def register(commands) -> None:
    sub = commands.add_parser("scenarios", help="list the shipped scenarios")
    sub.set_defaults(func=cmd_scenarios)


def cmd_scenarios(args) -> int:
    from lkfmu.scenario import load_scenario, shipped_scenarios

    for name, path in shipped_scenarios().items():
        scenario = load_scenario(path)
        first_line = scenario.description.strip().splitlines()[0] if scenario.description else ""
        print(f"{name:16s} {first_line}")
    return 0
