"""The controller's node (commands and status out, feedback in) and the vehicle's node.

Commands and status go out on every new controller sample and, while a sample holds, again
every GenMsgCycleTime (CyclicAndOnChange in the DBC). Each frame advances its message's rolling
counter; with SecOC on (harness/can/secoc.py) the command messages are authenticated. The
vehicle node sends the state when the controller takes it from the bus.

The controller takes a feedback frame (`receive`) only when its length and E2E CRC are right (the
DBC ranges of the feedback signals span their raw values); it keeps the latest value of each state. Everything else is
counted: rejected feedback by reason, and frames not for it (other IDs, its own messages, frames
of no DBC message) as ignored. The vehicle node reads nothing and ignores every frame.
"""

import math

from harness.can.codec import FrameCodec
from harness.can.feedback import FEEDBACK
from harness.can.network import CanNetwork
from harness.timing import TimingFigures
from lkfmu.vehicle import STATE_NAMES

COMMAND_MESSAGES = ("SteeringCommand", "BrakeCommand", "ControllerStatus", "ControllerRisk")
NONE_TIME = 655.35  # the DBC's "none" for TLC and TTC
ECU_STATES = ("not_reported", "waiting_for_feedback", "active", "request_dropped")  # ControllerStatus.EcuState
FEEDBACK_REASONS = ("bad_length", "bad_checksum")  # every raw value is in its signal's DBC range


class _Counters:
    def __init__(self):
        self.values = {}

    def next(self, name: str) -> int:
        self.values[name] = self.values.get(name, -1) + 1
        return self.values[name]


class ControllerNode:
    """Encodes the controller FMU's outputs into frames; decodes the vehicle's feedback."""

    def __init__(self, network: CanNetwork, codec: FrameCodec, secoc=None):
        self.network = network
        self.codec = codec
        self.secoc = secoc  # a SecOcSender, or None
        self.counters = _Counters()
        self.cycle = codec.cycle_time("SteeringCommand")
        self.next_cyclic = 0.0
        self.signals: dict[str, dict] = {}
        self.state: dict[str, float] = {}
        self.feedback_rejected = {reason: 0 for reason in FEEDBACK_REASONS}
        self.ignored = 0
        self.cyclic_lateness = TimingFigures()  # real-time runs: wall send time - due time

    def new_sample(self, t: float, outputs: dict, request: bool = True) -> None:
        """A new sample: its commands, then its status and risk (`send_commands`, `send_status`)."""
        self.send_commands(t, outputs["delta"], outputs["beta"], request)
        self.send_status(t, outputs)

    def send_commands(self, t: float, delta: float, beta: float, request: bool = True) -> None:
        """A new sample's commands: out at once, and the cycle restarts. `request` False sends
        them with SteerRequest and BrakeRequest cleared (a bus node whose inputs failed)."""
        self.signals["SteeringCommand"] = {"SteeringAngle": delta, "SteerRequest": int(request)}
        self.signals["BrakeCommand"] = {"BrakingRatio": beta, "BrakeRequest": int(request)}
        self._send(t, COMMAND_MESSAGES[:2])
        self.next_cyclic = t + self.cycle

    def send_status(self, t: float, outputs: dict) -> None:
        """The sample's status and risk, sent after its commands (a bus node sends the commands
        first and computes the risk while they travel)."""
        self.signals["ControllerStatus"] = {"Cost": outputs["cost"], "SampleLength": outputs["dt"],
                                            "SolverStatus": outputs["solver_status"],
                                            "LaneDepartureWarning": outputs["lane_departure_warning"],
                                            "CollisionWarning": outputs["collision_warning"],
                                            "EcuState": ECU_STATES.index(outputs.get("ecu_state", "active"))}
        self.signals["ControllerRisk"] = {"TimeToLaneCrossing": min(outputs["tlc"], NONE_TIME),
                                          "TimeToCollision": min(outputs["ttc"], NONE_TIME),
                                          "ObstacleClearance": outputs["obstacle_clearance"]}
        self._send(t, COMMAND_MESSAGES[2:])

    def cyclic_due(self, until: float) -> list[float]:
        """The times the held sample's frames are due again before `until`."""
        count = max(0, math.ceil((until - self.next_cyclic) / self.cycle - 1e-9))
        return [self.next_cyclic + k * self.cycle for k in range(count)]

    def due(self, t: float) -> bool:
        """Whether the held sample's frames are due again at t."""
        return bool(self.signals) and t >= self.next_cyclic - 1e-12

    def tick(self, t: float) -> None:
        """Repeat the held sample's frames when a cycle time has passed."""
        while self.due(t):
            if self.network.realtime:
                self.cyclic_lateness.add(self.network.wall_time() - self.next_cyclic)
            self._send(t, COMMAND_MESSAGES)
            self.next_cyclic += self.cycle

    def _send(self, t: float, names) -> None:
        for name in names:
            frame = self.codec.encode(name, self.signals[name], self.counters.next(name), self.secoc)
            self.network.transmit("controller", name, frame, t)

    def read_feedback(self) -> dict[str, float]:
        """The latest state from the bus, after taking every frame that has arrived."""
        for frame in self.network.receive("controller"):
            self.receive(frame)
        return self.state

    def receive(self, frame) -> bool:
        """Take one frame; True when it updated the state."""
        decoded = self.codec.decode(frame)
        if decoded is None or decoded.name not in FEEDBACK:
            self.ignored += 1
            return False
        if decoded.counter is None or not decoded.checksum_ok:
            self.feedback_rejected["bad_length" if decoded.counter is None else "bad_checksum"] += 1
            return False
        for signal, state_name in FEEDBACK[decoded.name].items():
            self.state[state_name] = float(decoded.signals[signal])
        return True


class VehicleNode:
    """Sends the vehicle state (VehicleMotion, VehiclePose, VehicleYaw)."""

    def __init__(self, network: CanNetwork, codec: FrameCodec):
        self.network = network
        self.codec = codec
        self.counters = _Counters()
        self.ignored = 0

    def send_state(self, t: float, state) -> None:
        values = dict(zip(STATE_NAMES, state))
        values["psi"] = math.remainder(values["psi"], 2 * math.pi)
        for name, signals in FEEDBACK.items():
            frame = self.codec.encode(name, {s: values[n] for s, n in signals.items()}, self.counters.next(name))
            self.network.transmit("vehicle", name, frame, t)

    def drain(self) -> None:
        """The vehicle reads nothing from the bus; its queue is emptied so it never fills."""
        self.ignored += len(self.network.receive("vehicle"))
