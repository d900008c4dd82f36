"""A lane-keeping controller written from the lkfmu DBC alone (python-can, cantools, numpy).

It steers from the camera's lane set and holds a set speed: on every complete feedback set (the
three feedback messages with one counter, every 10 ms) it sends SteeringCommand and BrakeCommand.
Steering: the lane's curvature as feedforward plus a second-order lateral error law,
    delta = L kappa - L (2 zeta w e_c / v + w^2 e_y / v^2),
with e_y the lateral offset, e_c the course error (heading error plus the drift angle atan(vy/vx))
and L the wheelbase; the DBC's steering range is the actuator's limit. Speed: a deceleration
request a = k (v_set - vx), turned into BrakingRatio by ActuatorStatus.AccelerationPerRatio, as
the DBC defines it. It runs until the feedback stops for --idle seconds and prints its report
(frames accepted, ignored, rejected by reason) as JSON.

    python examples/third_party_ecu.py --can udp_multicast:239.74.163.2 --speed 9.5
"""

import math
import time
from pathlib import Path

from dbc_node import NodeBus, Receiver, Sender, arguments, finish, load

DBC = Path(__file__).resolve().parents[1] / "can_dbc" / "lkfmu.dbc"
FEEDBACK = ("VehicleMotion", "VehiclePose", "VehicleYaw")
LANE = ("LaneGeometry", "LanePreview", "ObstacleAhead")
WHEELBASE = 2.9  # m: the rig's vehicle
OMEGA, ZETA, SPEED_GAIN = 1.5, 0.8, 1.0  # lateral error dynamics [rad/s, -], speed loop [1/s]


def steering(lane: dict, motion: dict, limit: float) -> float:
    vx = max(motion["LongitudinalVelocity"], 1.0)
    course = lane["HeadingError"] + math.atan2(motion["LateralVelocity"], vx)
    feedback = 2 * ZETA * OMEGA * course / vx + OMEGA ** 2 * lane["LateralOffset"] / vx ** 2
    delta = WHEELBASE * (lane["Curvature"] - feedback)
    return min(max(delta, -limit), limit)


def main() -> None:
    parser = arguments(__doc__.splitlines()[0])
    parser.add_argument("--speed", type=float, required=True, help="set speed [m/s]")
    parser.add_argument("--idle", type=float, default=3.0, help="wall seconds without feedback that end the run")
    args = parser.parse_args()
    db = load(DBC)
    steer_limit = db.get_message_by_name("SteeringCommand").get_signal_by_name("SteeringAngle").maximum
    brake_limit = db.get_message_by_name("BrakeCommand").get_signal_by_name("BrakingRatio").maximum
    receiver = Receiver(db, "LKA_Controller", FEEDBACK + LANE + ("ActuatorStatus",))
    sender, bus = Sender(db), NodeBus(args.can)
    latest, lane, parts = {}, None, {}
    gain, sets, sent = None, 0, 0
    print("third_party_ecu: listening", flush=True)
    last_feedback = None
    try:
        while last_feedback is None or time.monotonic() - last_feedback < args.idle:
            frame = bus.recv(0.1)
            if frame is None or (taken := receiver.take(frame)) is None:
                continue
            name, signals = taken
            latest[name] = signals
            if name == "ActuatorStatus":
                gain = signals["AccelerationPerRatio"]
            if name in LANE and all(n in latest and latest[n]["Counter"] == signals["Counter"] for n in LANE):
                lane = {k: v for n in LANE for k, v in latest[n].items()}
            if name not in FEEDBACK:
                continue
            last_feedback = time.monotonic()
            parts.setdefault(signals["Counter"], set()).add(name)
            if len(parts[signals["Counter"]]) < len(FEEDBACK) or lane is None:
                continue  # a set is complete when its three messages came (counters advance together)
            parts.clear()
            sets += 1
            motion = latest["VehicleMotion"]
            deceleration = SPEED_GAIN * (motion["LongitudinalVelocity"] - args.speed)
            beta = min(max(-deceleration / (gain or 9.81), -brake_limit), brake_limit)
            bus.send(sender.frame("SteeringCommand", {"SteeringAngle": steering(lane, motion, steer_limit),
                                                      "SteerRequest": 1}))
            bus.send(sender.frame("BrakeCommand", {"BrakingRatio": beta, "BrakeRequest": 1}))
            sent += 2
    finally:
        bus.close()
    report = {"feedback_sets": sets, "frames_sent": sent, **receiver.report()}
    finish(report, args.report)


if __name__ == "__main__":
    main()
