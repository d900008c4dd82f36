"""The controller's feedback rules, shared by `lkfmu ecu` and the in-process controller node.

Each feedback frame (VehicleMotion, VehiclePose, VehicleYaw) is checked with the actuator's
rules (harness/can/actuator.py): length, E2E CRC and the E2E counter state machine. The inputs
are not valid (`FeedbackInput.problem`) when a feedback message has had no valid frame for
FEEDBACK_TIMEOUT_CYCLES cycle times (10, as opendbc's CANParser: `stale_feedback`), after
MAX_BAD_FRAMES rejected feedback frames in a row (`bad_frames`), and, after either, until every
feedback message has had `recovery_frames` valid frames in a row (`recovering`). A controller
whose inputs are not valid drops its request (REQUEST_DROPS names why).
"""

from harness.can.actuator import ActuatorLimits, ActuatorNode, _Channel
from harness.can.codec import COUNTER_MODULUS, FrameCodec
from lkfmu.vehicle import STATE_NAMES

FEEDBACK = {  # message: {signal: state name}
    "VehicleMotion": {"LongitudinalVelocity": "vx", "LateralVelocity": "vy", "YawRate": "r"},
    "VehiclePose": {"PositionX": "X", "PositionY": "Y"},
    "VehicleYaw": {"YawAngle": "psi"},
}
FEEDBACK_TIMEOUT_CYCLES = 10  # no valid frame of a feedback message for this many cycles: stale
MAX_BAD_FRAMES = 3  # rejected feedback frames in a row that drop the request
REQUEST_DROPS = ("stale_feedback", "bad_frames", "model_domain_error")


class FeedbackInput(ActuatorNode):
    """The actuator's frame checks applied to the feedback messages: length, E2E CRC, counter.

    `receive(frame, t)` is the actuator's; what differs is the set of messages and that a
    feedback frame has no command value to range-check (every raw value is in its DBC range).
    `node` names the receiver in the events ("ecu", "controller"); `messages` are the ones it
    checks (the feedback; the camera's lane set for an ECU that steers from it), `what` their name
    in the events."""

    def __init__(self, codec: FrameCodec, limits: ActuatorLimits, events, start: float, node: str = "ecu",
                 messages=tuple(FEEDBACK), what: str = "feedback"):
        super().__init__(codec, limits, lambda t, level, text: events(t, level, _worded(text, node, what)),
                         start=start)
        self.what = what
        self.channels = {name: _Channel(start) for name in messages}
        self.cycle = {name: codec.cycle_time(name) for name in messages}
        self.good_run = {name: 0 for name in messages}  # accepted frames in a row
        self.bad_run = 0  # rejected frames in a row, any feedback message
        self.signals: dict[str, dict] = {}  # the last accepted frame's signals per message
        self.last_accepted: str | None = None  # the message of the frame accepted last

    def _check(self, frame, decoded):
        if decoded.counter is None:
            return "bad_length", 0, 0.0
        if not decoded.checksum_ok:
            return "bad_checksum", 0, 0.0
        return None, 0, 0.0

    def _accept(self, decoded, channel, freshness, value, t) -> None:
        super()._accept(decoded, channel, freshness, value, t)
        self.signals[decoded.name] = decoded.signals
        self.last_accepted = decoded.name

    def take(self, frame, t: float) -> str | None:
        """Check a frame: the feedback message it updated, or None (rejected or not feedback)."""
        ignored = self.report.ignored
        if self.receive(frame, t):
            self.good_run[self.last_accepted] += 1
            self.bad_run = 0
            return self.last_accepted
        if self.report.ignored == ignored:  # not accepted and not ignored: rejected
            self.bad_run += 1
            self.good_run = dict.fromkeys(self.good_run, 0)
        return None

    def problem(self, t: float, timeout: float, recovering: bool) -> tuple[str, str] | None:
        """Why the inputs are not valid at time t, as (reason, words), or None: a message without
        a valid frame for `timeout` seconds, a run of rejected frames, or (`recovering`, after a
        drop) fewer than recovery_frames valid frames in a row of some message."""
        stale = [name for name, ch in self.channels.items() if t - ch.last_accepted > timeout]
        if stale:
            return "stale_feedback", f"no valid {' or '.join(stale)} for {FEEDBACK_TIMEOUT_CYCLES} cycles"
        if self.bad_run >= MAX_BAD_FRAMES:
            return "bad_frames", f"{self.bad_run} rejected {self.what} frames in a row"
        if recovering and min(self.good_run.values()) < self.limits.recovery_frames:
            return "recovering", ""
        return None


class ControllerFeedback:
    """The in-process controller node's state input (`lkfmu run --state-over-can`): the ECU's
    rules on every frame, and the newest complete set, the three messages of one instant (the
    same E2E counter: the vehicle node sends them together).

    `take(frames, t)` reads the frames that arrived by t; `state()` is the newest set's state
    (None before the first); `check(t)` applies the rule at a sample and returns why the request
    is dropped (None: requesting), with an event when the request drops or resumes; `drops`
    counts the drops by reason."""

    def __init__(self, codec: FrameCodec, events, limits: ActuatorLimits = ActuatorLimits()):
        self.events = events
        self.input = FeedbackInput(codec, limits, events, start=0.0, node="controller")
        self.timeout = FEEDBACK_TIMEOUT_CYCLES * codec.cycle_time("VehicleMotion")
        self.pending: dict[int, dict] = {}  # E2E counter: {message: signals}
        self.values: dict[str, float] | None = None
        self.requesting, self.recovering = True, False
        self.drops = dict.fromkeys(REQUEST_DROPS, 0)
        self.resumes = 0

    def take(self, frames, t: float) -> None:
        modulus = COUNTER_MODULUS["P02"]
        for frame in frames:
            name = self.input.take(frame, t)
            if name is None:
                continue
            counter = int(self.input.signals[name]["Counter"])
            parts = self.pending.setdefault(counter, {})
            parts[name] = self.input.signals[name]
            if len(parts) == len(FEEDBACK):  # complete: older sets can no longer be newest
                self.pending = {c: v for c, v in self.pending.items() if 0 < (c - counter) % modulus < modulus // 2}
                self.values = {state: float(parts[message][signal])
                               for message, signals in FEEDBACK.items() for signal, state in signals.items()}

    def state(self) -> list[float] | None:
        return None if self.values is None else [self.values[name] for name in STATE_NAMES]

    def check(self, t: float) -> str | None:
        problem = self.input.problem(t, self.timeout, self.recovering)
        if problem is None and self.values is None:
            problem = "stale_feedback", "no complete feedback set yet"
        if problem is None:
            self.recovering = False
            if not self.requesting:
                self.requesting = True
                self.resumes += 1
                self.events(t, "info", "controller: request resumed, feedback valid again")
            return None
        reason, why = problem
        if self.requesting:
            self.requesting, self.recovering = False, True
            self.drops[reason] += 1
            self.events(t, "error", f"controller: request dropped ({reason}): {why}")
        return reason

    def report(self) -> dict:
        return {"feedback_accepted": self.input.report.accepted, "feedback_lost": self.input.report.lost_frames,
                "feedback_rejected": dict(self.input.report.rejected), "request_drops": dict(self.drops),
                "request_resumes": self.resumes}


def _worded(text: str, node: str, what: str = "feedback") -> str:
    """The actuator's event texts, worded for a controller's feedback (or lane set) input."""
    return text.replace("actuator", node, 1).replace("not commands", f"not {what}")
