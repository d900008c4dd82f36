"""A vehicle rig written from the lkfmu DBC alone (python-can, cantools, numpy).

A single-track vehicle with linear tyres (not lkfmu's model: the controller must cope) runs in
real time (--time-scale wall seconds per simulated second) in 1 ms steps behind an actuator that
follows the DBC's rules: command frames checked (length, E2E CRC, range, counter), unarmed until
the first accepted command, then the commands applied through the slew limits MaxSteeringRate
and MaxBrakingRate while their request bit is set, and the fallback (steering 0, braking
FallbackBrakingRatio) when a command message had no accepted frame for its GenMsgTimeoutTime,
until RecoveryFrames frames of each command message have been accepted since.
Every 10 ms it sends the feedback set and ActuatorStatus. At the end it writes its report
(frames accepted, ignored, rejected by reason, when it fell back, the final state) as JSON.

    python examples/third_party_plant.py --can udp_multicast:239.74.163.2 --state 0.01,-1,0,10,1,0 --stop-time 2
"""

import math
import time
from pathlib import Path

import numpy as np

from dbc_node import NodeBus, Receiver, Sender, arguments, attribute, finish, load

DBC = Path(__file__).resolve().parents[1] / "can_dbc" / "lkfmu.dbc"
COMMANDS = {"SteeringCommand": ("SteeringAngle", "SteerRequest"), "BrakeCommand": ("BrakingRatio", "BrakeRequest")}
M, JZ, LF, LR, C_AXLE, G = 2050.0, 3344.0, 1.43, 1.47, 160_000.0, 9.81  # kg, kg m^2, m, m, N/rad, m/s^2
STEP = 1e-3  # s


def derivatives(s: np.ndarray, delta: float, beta: float) -> np.ndarray:
    """d/dt of (X, Y, psi, vx, vy, r): single track, linear tyres, a_x = beta g."""
    x, y, psi, vx, vy, r = s
    fyf = C_AXLE * (delta - math.atan2(vy + LF * r, vx))
    fyr = C_AXLE * -math.atan2(vy - LR * r, vx)
    return np.array([vx * math.cos(psi) - vy * math.sin(psi), vx * math.sin(psi) + vy * math.cos(psi), r,
                     vy * r + beta * G - fyf * math.sin(delta) / M, -vx * r + (fyf * math.cos(delta) + fyr) / M,
                     (LF * fyf * math.cos(delta) - LR * fyr) / JZ])


def main() -> None:
    parser = arguments(__doc__.splitlines()[0])
    parser.add_argument("--state", required=True, help="X,Y,psi,vx,vy,r at the start")
    parser.add_argument("--stop-time", type=float, required=True, help="simulated seconds")
    parser.add_argument("--time-scale", type=float, default=1.0, help="wall seconds per simulated second")
    args = parser.parse_args()
    db = load(DBC)
    actuator = db.get_node_by_name("Actuator")
    rates = {"SteeringCommand": attribute(db, actuator, "MaxSteeringRate"),
             "BrakeCommand": attribute(db, actuator, "MaxBrakingRate")}
    fallback = {"SteeringCommand": 0.0, "BrakeCommand": attribute(db, actuator, "FallbackBrakingRatio")}
    recovery = attribute(db, actuator, "RecoveryFrames")
    timeout = {name: attribute(db, db.get_message_by_name(name), "GenMsgTimeoutTime") / 1000 for name in COMMANDS}
    every = round(db.get_message_by_name("VehicleMotion").cycle_time / 1000 / STEP)
    receiver, sender, bus = Receiver(db, "Actuator", COMMANDS), Sender(db), NodeBus(args.can)
    state = np.array([float(v) for v in args.state.split(",")])
    command, applied, last = dict.fromkeys(COMMANDS, 0.0), dict.fromkeys(COMMANDS, 0.0), {}
    mode, fallbacks, since = "unarmed", [], dict.fromkeys(COMMANDS, 0)  # since: accepted since the fallback
    print("third_party_plant: listening", flush=True)
    start = time.perf_counter()
    try:
        for k in range(round(args.stop_time / STEP)):
            t = k * STEP
            while time.perf_counter() - start < t * args.time_scale:
                time.sleep(0.0002)
            if k % every == 0:
                x, y, psi, vx, vy, r = state
                for name, signals in (("VehicleMotion", {"LongitudinalVelocity": vx, "LateralVelocity": vy, "YawRate": r}),
                                      ("VehiclePose", {"PositionX": x, "PositionY": y}),
                                      ("VehicleYaw", {"YawAngle": math.remainder(psi, 2 * math.pi)}),
                                      ("ActuatorStatus", {"ActuatorState": ("unarmed", "active", "fallback").index(mode),
                                                          "SteeringAngleApplied": applied["SteeringCommand"],
                                                          "BrakingRatioApplied": applied["BrakeCommand"],
                                                          "AccelerationPerRatio": G})):
                    bus.send(sender.frame(name, signals))
            while (frame := bus.recv(0.0)) is not None:
                if (taken := receiver.take(frame)) is not None:
                    name, signals = taken
                    value, request = COMMANDS[name]
                    command[name], last[name] = signals[value] if signals[request] else 0.0, t
                    since[name] += 1
                    mode = "active" if mode == "unarmed" else mode
            if mode != "unarmed":  # armed: a message not received yet counts from the first command
                first = min(last.values())
                stale = any(t - last.get(name, first) > timeout[name] + 1e-9 for name in COMMANDS)
                if stale and mode == "active":
                    mode, since = "fallback", dict.fromkeys(COMMANDS, 0)
                    fallbacks.append(t)
                elif mode == "fallback" and not stale and min(since.values()) >= recovery:
                    mode = "active"
            for name in COMMANDS:
                goal = fallback[name] if mode == "fallback" else command[name]
                applied[name] += min(max(goal - applied[name], -rates[name] * STEP), rates[name] * STEP)
            state = state + STEP * derivatives(state, applied["SteeringCommand"], applied["BrakeCommand"])
            state[3] = max(state[3], 0.1)  # braked to (almost) rest
    finally:
        bus.close()
    report = {"fallback_times": fallbacks, "mode": mode, "final_state": state.tolist(), **receiver.report()}
    finish(report, args.report)


if __name__ == "__main__":
    main()
