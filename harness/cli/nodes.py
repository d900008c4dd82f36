"""`lkfmu ecu` and `lkfmu plant`: the controller and the rig as bus nodes in real time."""

from pathlib import Path

from harness.cli.common import (DEFAULT_FMU_DIR, UDP_EXAMPLE, actuator_limits, add_output_options,
                                add_vehicle_map_option, execute, positive)
from harness.cli.paths import check_run_folders


def register(commands) -> None:
    sub = commands.add_parser("ecu", help="the controller as a bus node in real time (feedback in, commands out)")
    _common_options(sub, "ecu")
    sub.add_argument("--feedback-wait", type=positive, default=60.0, metavar="S",
                     help="wall seconds to wait for the first feedback set (and lane set) (default 60)")
    sub.add_argument("--lane-from", choices=("scenario", "bus"), default="scenario",
                     help="the road to steer on: the scenario file's (default), or rebuilt from the camera's "
                          "lane set on the bus (the scenario then gives only the controller's settings)")

    sub = commands.add_parser("plant", help="the rig as a bus node: the vehicle FMU in real time behind the actuator")
    _common_options(sub, "plant")
    sub.add_argument("--vehicle-fmu", help="a vehicle FMU in place of VehicleDynamics.fmu")
    add_vehicle_map_option(sub)
    sub.add_argument("--fmu-dir", default=str(DEFAULT_FMU_DIR),
                     help="where VehicleDynamics.fmu is built when missing or stale")
    sub.add_argument("--step", type=positive, default=1e-3, help="the vehicle's fixed step [s] (default 0.001)")


def _common_options(sub, node: str) -> None:
    sub.add_argument("scenario", help="a shipped scenario's name or a .toml file")
    sub.add_argument("--can", required=True, metavar="INTERFACE:CHANNEL",
                     help=f"the bus shared with the other node, e.g. socketcan:vcan0, socketcan:can0, "
                          f"{UDP_EXAMPLE} (only inside a network namespace of your own)")
    sub.add_argument("--out", help="run directory (default: a new folder under runs/)")
    sub.add_argument("--stop-time", type=positive, help="stop time [s] (default: the scenario's t_end)")
    sub.add_argument("--time-scale", type=positive, default=1.0, metavar="S",
                     help="wall seconds per simulated second (default 1: real time; more for slow machines)")
    sub.add_argument("--actuator", type=actuator_limits, metavar="key=value,...",
                     help="the actuator's rules (the ECU checks its feedback with the counter rules too)")
    sub.add_argument("--secoc-key", metavar="FILE", help="authenticate the commands (AUTOSAR SecOC profile 1) "
                                                         "with the AES-128 key in FILE")
    add_output_options(sub)
    sub.set_defaults(func=lambda args: cmd_node(args, node), records_run=True, paced=True)


def _options(args, directory: Path, node: str, secoc_key):
    from harness.nodes.options import NodeOptions

    extra = {}
    if args.actuator:
        extra["limits"] = args.actuator
    if node == "plant":
        extra.update(step=args.step, fmu_dir=Path(args.fmu_dir))
    else:
        extra.update(feedback_wait=args.feedback_wait, lane_from=args.lane_from)

    def ready():
        print(f"lkfmu {args.command}: listening on {args.can}", flush=True)

    return NodeOptions(bus=args.can, directory=directory, time_scale=args.time_scale,
                       secoc_key=secoc_key, ready=ready, **extra)


def cmd_node(args, node: str) -> int:
    """Check every input, then run the node in a run directory made by `execute` (so that bad
    input leaves none behind and a signal leaves complete files)."""
    from harness.can.secoc import load_key
    from harness.cosim import with_overrides
    from lkfmu.scenario import resolve_scenario

    check_run_folders(args)
    scenario = with_overrides(resolve_scenario(args.scenario), stop_time=args.stop_time)
    secoc_key = load_key(args.secoc_key) if args.secoc_key else None
    if node == "ecu":
        from harness.nodes.ecu import run_ecu

        def start(sinks, progress):
            return run_ecu(scenario, _options(args, sinks[0].directory, node, secoc_key), sinks, progress)
    else:
        from harness.cosim import parse_vehicle_map
        from harness.nodes.plant import run_plant
        from lkfmu.fmu.build import build_fmus

        vehicle_map = parse_vehicle_map(args.vehicle_map)
        fmu = Path(args.vehicle_fmu) if args.vehicle_fmu else build_fmus(Path(args.fmu_dir),
                                                                         names=("VehicleDynamics",))["VehicleDynamics"]

        def start(sinks, progress):
            return run_plant(scenario, _options(args, sinks[0].directory, node, secoc_key), fmu, sinks, progress,
                             vehicle_map)
    return execute(scenario, args, start)
