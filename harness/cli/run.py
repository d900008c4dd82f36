"""`lkfmu run`: the main job, the FMUs co-simulated with the commands on a CAN bus (or, with
--nodes, `lkfmu ecu` and `lkfmu plant` as two processes on one bus)."""

from pathlib import Path

from harness.cli.common import (DEFAULT_FMU_DIR, DEFAULT_SCENARIO, UDP_EXAMPLE, actuator_limits, add_output_options,
                                add_vehicle_map_option, execute, positive)
from harness.cli.paths import check_run_folders
from lkfmu.errors import LkfmuError


def register(commands) -> None:
    sub = commands.add_parser("run", help="co-simulate a scenario with the FMUs (the main job)")
    sub.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO,
                     help=f"a shipped scenario's name or a .toml file (default {DEFAULT_SCENARIO})")
    sub.add_argument("--out", help="run directory (default: a new folder under runs/)")
    sub.add_argument("--step", type=positive, help="largest communication step [s] (default: the scenario's)")
    sub.add_argument("--stop-time", type=positive,
                     help="stop time [s] (default: the scenario's t_end; also sets dt_max = t_end / N_d)")
    sub.add_argument("--vehicle-fmu", help="an external vehicle FMU in place of VehicleDynamics.fmu "
                                           "(inputs delta, beta; outputs X, Y, psi, vx, vy, r)")
    add_vehicle_map_option(sub)
    sub.add_argument("--fmu-dir", default=str(DEFAULT_FMU_DIR),
                     help=f"where the FMUs are built when missing or stale (default {DEFAULT_FMU_DIR})")
    sub.add_argument("--can", default="virtual",
                     help="the bus: virtual (default, in-process), socketcan:vcan0, any python-can "
                          "INTERFACE:CHANNEL, or none (commands straight to the vehicle)")
    sub.add_argument("--state-over-can", action="store_true",
                     help="the controller takes the vehicle state from the bus as well")
    sub.add_argument("--fault", action="append", default=[], metavar="KIND[:key=value,...]",
                     help="inject faults: drop, delay, corrupt, replay, spoof, forge; keys rate, start, end, at, "
                          "message, delay, seed (repeatable; see harness/can/faults.py)")
    sub.add_argument("--actuator", type=actuator_limits, metavar="key=value,...",
                     help="actuator limits, e.g. max_steering_rate=2,stale_cycles=5")
    sub.add_argument("--secoc-key", metavar="FILE", help="authenticate the commands (AUTOSAR SecOC profile 1) "
                                                         "with the AES-128 key in FILE: 16 raw bytes or 32 hex digits")
    sub.add_argument("--realtime", action="store_true", help="pace to the wall clock")
    sub.add_argument("--nodes", action="store_true",
                     help="run `lkfmu ecu` and `lkfmu plant` as two processes on the --can bus "
                          f"(socketcan:vcan0, or {UDP_EXAMPLE} in a network namespace)")
    sub.add_argument("--time-scale", type=positive, default=1.0, metavar="S",
                     help="with --nodes: wall seconds per simulated second (default 1)")
    add_output_options(sub)
    sub.set_defaults(func=cmd_run, records_run=True)


def _reject(options: dict, why: str) -> None:
    """An LkfmuError naming the options given (option: its value, or whether it is given) that
    the run would ignore, and `why`."""
    given = [option for option, value in options.items() if value]
    if given:
        raise LkfmuError(f"{' and '.join(given)} {why}")


def cmd_run(args) -> int:
    check_run_folders(args)
    if args.nodes:  # ecu and plant as two processes (harness/nodes/launcher.py)
        from harness.nodes.launcher import run_nodes

        _reject({"--vehicle-map": args.vehicle_map, "--plot": args.plot},
                "cannot reach the nodes of --nodes (give `lkfmu plant` the map; plot OUT/plant after the run)")
        return run_nodes(args)
    _reject({"--time-scale": args.time_scale != 1.0},
            "can pace only the nodes of --nodes (an in-process run keeps to the wall clock with --realtime)")
    from harness.can.codec import FrameCodec
    from harness.can.faults import parse_fault
    from harness.can.loop import CanOptions
    from harness.can.secoc import load_key
    from harness.cosim import CosimOptions, cosimulate, parse_vehicle_map, with_overrides
    from lkfmu.fmu.build import build_fmus
    from lkfmu.scenario import resolve_scenario

    if args.can == "none":
        _reject({"--fault": args.fault, "--state-over-can": args.state_over_can, "--realtime": args.realtime,
                 "--secoc-key": args.secoc_key, "--actuator": args.actuator}, "would need a bus (not --can none)")
    scenario = resolve_scenario(args.scenario)
    codec = FrameCodec() if args.fault else None
    for text in args.fault:  # every input checked before the run directory exists
        parse_fault(text, codec)
    scenario = with_overrides(scenario, args.step, args.stop_time)
    secoc_key = load_key(args.secoc_key) if args.secoc_key else None
    vehicle_map = parse_vehicle_map(args.vehicle_map)
    fmu_dir = Path(args.fmu_dir)
    fmus = build_fmus(fmu_dir, names=("LaneKeepingController",) if args.vehicle_fmu else
                      ("LaneKeepingController", "VehicleDynamics"))
    can = None if args.can == "none" else CanOptions(
        bus=args.can, state_over_can=args.state_over_can, faults=tuple(args.fault),
        limits=args.actuator or actuator_limits(""), realtime=args.realtime, secoc_key=secoc_key)

    def start(sinks, progress):
        options = CosimOptions(
            controller_fmu=fmus["LaneKeepingController"],
            vehicle_fmu=Path(args.vehicle_fmu) if args.vehicle_fmu else fmus["VehicleDynamics"],
            cache=fmu_dir / ".extracted", vehicle_map=vehicle_map, can=can, log_directory=sinks[0].directory)
        return cosimulate(scenario, options, sinks=sinks, progress=progress)

    return execute(scenario, args, start)
