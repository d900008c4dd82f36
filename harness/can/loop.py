"""The co-simulated loop closed through the bus: controller -> bus -> actuator -> vehicle.

The master asks `CanLoop` for the command the vehicle gets over each communication step; with
`state_over_can` the controller also takes its state from the vehicle's frames (quantised by
the DBC) under the ECU's feedback rules (harness/can/feedback.py): it decides from the newest
complete feedback set and, while the feedback is stale or bad, sends its commands with the
request bits clear (an event says why; the report counts the drops); with `secoc_key` the
command messages are authenticated (harness/can/secoc.py). Actuator events (rejections,
fallback, recovery) go to the run's events.
"""

import gc
import time
from dataclasses import dataclass, field

from harness.can.actuator import ActuatorLimits, ActuatorNode
from harness.can.codec import FrameCodec
from harness.can.faults import parse_fault
from harness.can.feedback import ControllerFeedback
from harness.can.network import CanNetwork, FrameLog, parse_bus
from harness.can.nodes import NONE_TIME, ControllerNode, VehicleNode
from harness.can.secoc import PROFILE, SecOcReceiver, SecOcSender


@dataclass(frozen=True)
class CanOptions:
    bus: str = "virtual"  # python-can INTERFACE[:CHANNEL]
    state_over_can: bool = False
    faults: tuple = ()  # fault specifications (harness.can.faults)
    limits: ActuatorLimits = field(default_factory=ActuatorLimits)
    realtime: bool = False  # pace to the wall clock; frames leave on their cycle
    secoc_key: bytes | None = field(default=None, repr=False)  # AES-128 key: authenticate commands


class CanLoop:
    def __init__(self, options: CanOptions, log_directory, events):
        self.codec = FrameCodec()
        faults = [parse_fault(text, self.codec) for text in options.faults]
        log = FrameLog(log_directory, parse_bus(options.bus)[1]) if log_directory is not None else None
        self.network = CanNetwork(options.bus, self.codec, faults, log)
        key = options.secoc_key
        self.secoc = key is not None
        self.controller = ControllerNode(self.network, self.codec, SecOcSender(key, self.codec) if key else None)
        self.vehicle = VehicleNode(self.network, self.codec)
        self.actuator = ActuatorNode(self.codec, options.limits, events,
                                     SecOcReceiver(key, self.codec) if key else None)
        self.state_over_can = options.state_over_can
        self.feedback = ControllerFeedback(self.codec, events) if options.state_over_can else None
        self.initial_state = None  # what the controller is given before its first feedback set
        self.cycle = self.controller.cycle
        self.network.realtime = options.realtime
        # only the harness's nodes talk, and not on the wall clock: a step may be skipped (`holds`)
        self.closed = parse_bus(options.bus)[0] == "virtual" and not options.realtime
        self._clock_started = False

    def wait_until(self, t: float) -> None:
        """Real time: return when the wall clock reaches simulation time t (sleep, then spin).

        The clock starts at the first call, after the first sample has been decided (the one
        that pays for loading numba's compiled kernels)."""
        if not self.network.realtime:
            return
        if not self._clock_started:
            gc.freeze()  # no collector pauses in the paced loop; `close` turns it back on
            gc.disable()
            self.network.start_clock(True, offset=t)
            self._clock_started = True
        remaining = t - self.network.wall_time()
        if remaining > 0.002:
            time.sleep(remaining - 0.002)
        while self.network.wall_time() < t:
            pass

    def controller_state(self, t: float, state) -> list[float]:
        """The state the controller sees: the plant's, or the newest complete feedback set decoded
        from the vehicle's frames (before the first: the first state it was given)."""
        if self.initial_state is None:
            self.initial_state = list(state)
        if not self.state_over_can:
            return list(state)
        self.vehicle.send_state(t, state)
        self.network.release(t)  # delayed frames due now, before the controller reads
        self.feedback.take(self.network.receive("controller"), t)
        return self.feedback.state() or self.initial_state

    def new_sample(self, t: float, outputs: dict) -> None:
        """The sample's frames; with the feedback not valid (`ControllerFeedback.check`) its
        commands go out as 0 with the request bits clear, as `lkfmu ecu` sends them."""
        if self.feedback is not None and self.feedback.check(t) is not None:
            outputs = {**outputs, "delta": 0.0, "beta": 0.0, "tlc": NONE_TIME, "ttc": NONE_TIME}
            self.controller.send_commands(t, 0.0, 0.0, request=False)
            self.controller.send_status(t, outputs)
            return
        self.controller.new_sample(t, outputs)

    def command(self, t: float, h: float) -> tuple[float, float]:
        """Cyclic frames, delayed frames, the actuator's reading of the bus, its command."""
        self.controller.tick(t)
        self.network.release(t)
        for frame in self.network.receive("actuator"):
            self.actuator.receive(frame, t)
        self.vehicle.drain()
        if not self.state_over_can:
            self.controller.read_feedback()
        return self.actuator.command(t, h)

    def holds(self, t: float, h: float) -> bool:
        """Whether `command(t, h)` would change nothing and send nothing, so that the master may
        go on without it: on the virtual bus outside real time (no frame can come from elsewhere,
        and `command` drained every queue), no cyclic or delayed frame due by t, and the actuator
        holding its command (`ActuatorNode.holds`: no rate limit acting, no fallback or recovery due)."""
        return (self.closed and not self.controller.due(t) and not self.network.injector.waiting(t)
                and self.actuator.holds(t, h))

    def report(self) -> dict:
        actuator = self.actuator.report
        return {"bus": f"{self.network.interface}:{self.network.channel}",
                "frames": sum(self.network.sent.values()),
                "state_over_can": self.state_over_can, "secoc": PROFILE if self.secoc else None,
                "accepted": actuator.accepted, "lost_frames": actuator.lost_frames,
                "rejected": dict(actuator.rejected), "fallbacks": actuator.fallbacks,
                "recoveries": actuator.recoveries, "faults_injected": dict(self.network.injector.injected),
                "feedback_rejected": dict(self.controller.feedback_rejected),
                **(self.feedback.report() if self.feedback else {}),
                "foreign_frames": dict(self.network.foreign),
                "ignored": {"actuator": actuator.ignored, "controller": self._controller_ignored(),
                            "vehicle": self.vehicle.ignored}, **self._timing()}

    def _controller_ignored(self) -> int:
        """Frames of no feedback message the controller's input passed over (with the state over the
        bus its feedback rule reads them, else the controller node)."""
        return self.feedback.input.report.ignored if self.feedback else self.controller.ignored

    def _timing(self) -> dict:
        late = self.controller.cyclic_lateness.figures()  # counted in real-time runs only
        return {"cyclic_frame_lateness_ms": late} if late else {}

    def close(self) -> None:
        if self._clock_started:
            gc.enable()
            gc.unfreeze()
        self.network.close()
