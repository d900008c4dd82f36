"""The command line of the bus nodes: `lkfmu ecu`, `lkfmu plant` and `lkfmu run --nodes`."""

from pathlib import Path

UDP_EXAMPLE = "udp_multicast:239.74.163.2"


def add_node_commands(commands, run, output_options, actuator_limits) -> None:
    """Register `ecu` and `plant` and the --nodes options of `run` (harness/cli.py's helpers
    for the output options and --actuator are passed in)."""

    def common(sub, node: str) -> None:
        sub.add_argument("scenario", help="a shipped scenario's name or a .toml file")
        sub.add_argument("--can", required=True, metavar="INTERFACE:CHANNEL",
                         help=f"the bus shared with the other node, e.g. socketcan:vcan0, socketcan:can0, "
                              f"{UDP_EXAMPLE} (only inside a network namespace of your own)")
        sub.add_argument("--out", help="run directory (default: a new folder under runs/)")
        sub.add_argument("--stop-time", type=_positive, help="stop time [s] (default: the scenario's t_end)")
        sub.add_argument("--time-scale", type=_positive, default=1.0, metavar="S",
                         help="wall seconds per simulated second (default 1: real time; more for slow machines)")
        sub.add_argument("--actuator", type=actuator_limits, metavar="key=value,...",
                         help="the actuator's rules (the ECU checks its feedback with the counter rules too)")
        sub.add_argument("--secoc-key", metavar="FILE", help="authenticate the commands (AUTOSAR SecOC profile 1) "
                                                             "with the AES-128 key in FILE")
        output_options(sub)
        sub.set_defaults(func=lambda args: _run_node(args, node), records_run=True, paced=True)

    sub = commands.add_parser("ecu", help="the controller as a bus node in real time (feedback in, commands out)")
    common(sub, "ecu")
    sub.add_argument("--feedback-wait", type=_positive, default=60.0, metavar="S",
                     help="wall seconds to wait for the first feedback set (default 60)")

    sub = commands.add_parser("plant", help="the rig as a bus node: the vehicle FMU in real time behind the actuator")
    common(sub, "plant")
    sub.add_argument("--vehicle-fmu", help="a vehicle FMU in place of VehicleDynamics.fmu")
    sub.add_argument("--fmu-dir", default=str(Path("build") / "fmu"),
                     help="where VehicleDynamics.fmu is built when missing or stale")
    sub.add_argument("--step", type=_positive, default=1e-3, help="the vehicle's fixed step [s] (default 0.001)")

    run.add_argument("--nodes", action="store_true",
                     help="run `lkfmu ecu` and `lkfmu plant` as two processes on the --can bus "
                          f"(socketcan:vcan0, or {UDP_EXAMPLE} in a network namespace)")
    run.add_argument("--time-scale", type=_positive, default=1.0, metavar="S",
                     help="with --nodes: wall seconds per simulated second (default 1)")


def _positive(text: str) -> float:
    from harness.cli import _positive as positive

    return positive(text)


def _options(args, directory: Path, node: str, secoc_key):
    from harness.nodes.options import NodeOptions

    extra = {}
    if args.actuator:
        extra["limits"] = args.actuator
    if node == "plant":
        extra.update(step=args.step, fmu_dir=Path(args.fmu_dir))
    else:
        extra["feedback_wait"] = args.feedback_wait

    def ready():
        print(f"lkfmu {args.command}: listening on {args.can}", flush=True)

    return NodeOptions(bus=args.can, directory=directory, time_scale=args.time_scale,
                       secoc_key=secoc_key, ready=ready, **extra)


def _run_node(args, node: str) -> int:
    """Check every input, then run the node in a run directory made by the CLI's `_execute`
    (so that bad input leaves none behind and a signal leaves complete files)."""
    from harness.can.secoc import load_key
    from harness.cli import _execute
    from harness.cosim import with_overrides
    from lkfmu.scenario import resolve_scenario

    scenario = with_overrides(resolve_scenario(args.scenario), stop_time=args.stop_time)
    secoc_key = load_key(args.secoc_key) if args.secoc_key else None
    if node == "ecu":
        from harness.nodes.ecu import run_ecu

        def start(sinks, progress):
            return run_ecu(scenario, _options(args, sinks[0].directory, node, secoc_key), sinks, progress)
    else:
        from harness.nodes.plant import run_plant
        from lkfmu.fmu.build import build_fmus

        fmu = Path(args.vehicle_fmu) if args.vehicle_fmu else build_fmus(Path(args.fmu_dir))["VehicleDynamics"]

        def start(sinks, progress):
            return run_plant(scenario, _options(args, sinks[0].directory, node, secoc_key), fmu, sinks, progress)
    return _execute(scenario, args, start)
