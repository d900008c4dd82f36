"""The actuator node: the paper's mechanical intervention module on the bus.

For each command message (SteeringCommand, BrakeCommand) it checks every frame, in order:
1. the ID: frames of IDs the DBC does not know are rejected (`unexpected_id`); known messages
   addressed to other nodes are ignored;
2. the length (`bad_length`) and the E2E CRC (`bad_checksum`);
3. the counter (AUTOSAR E2E state machine): the same counter again is `repeated_counter`; a step
   of 1..max_counter_delta is accepted (steps above 1 count `lost_frames`); a larger step is
   `wrong_sequence`, unless `resync_frames` frames in a row continue that new sequence, after
   which the receiver follows it;
4. the range of the DBC signal (`out_of_range`) and the actuator's magnitude limit
   (`magnitude`), both rejecting the frame as openpilot's panda safety blocks violations.
An accepted command is applied through a slew (rate) limit. When a command message has had no
accepted frame for `stale_cycles` cycle times, the actuator falls back: steering to 0 and the
braking ratio to `fallback_beta` (a gentle brake), both through the rate limits. It resumes only
after `recovery_frames` accepted frames in a row of each command message.
"""

from dataclasses import dataclass, field

from harness.can.codec import FrameCodec

STEERING, BRAKE = "SteeringCommand", "BrakeCommand"
SIGNALS = {STEERING: "SteeringAngle", BRAKE: "BrakingRatio"}
REASONS = ("unexpected_id", "bad_length", "bad_checksum", "repeated_counter", "wrong_sequence",
           "out_of_range", "magnitude")
ACTIVE, FALLBACK = "active", "fallback"


@dataclass(frozen=True)
class ActuatorLimits:
    max_steering: float = 0.07  # |delta| [rad] above which a frame is blocked
    max_steering_rate: float = 10.0  # slew limit [rad/s]
    max_braking: float = 0.99  # |beta| above which a frame is blocked
    max_braking_rate: float = 100.0  # slew limit [1/s]
    stale_cycles: float = 3.0  # no accepted frame for this many cycle times: fallback
    recovery_frames: int = 5  # accepted frames in a row that end a fallback
    max_counter_delta: int = 2  # counter steps accepted (2: one frame may be lost)
    resync_frames: int = 3  # frames in a row of a new sequence that the receiver follows
    fallback_beta: float = -0.2

    def __post_init__(self):
        for name in ("max_steering", "max_steering_rate", "max_braking", "max_braking_rate", "stale_cycles"):
            if not getattr(self, name) > 0:
                raise ValueError(f"actuator limit {name} must be > 0, got {getattr(self, name)}")
        if not (1 <= self.max_counter_delta <= 14 and self.recovery_frames >= 1 and self.resync_frames >= 1):
            raise ValueError("actuator: max_counter_delta in 1..14, recovery_frames and resync_frames >= 1")
        if not -1 < self.fallback_beta < 1:
            raise ValueError(f"actuator fallback_beta must be in (-1, 1), got {self.fallback_beta}")


@dataclass
class _Channel:
    """Receive state of one command message."""

    last_counter: int | None = None
    candidate: int | None = None  # last counter of a sequence not (yet) followed
    candidate_run: int = 0
    valid_run: int = 0
    last_accepted: float = float("-inf")
    value: float = 0.0


@dataclass
class ActuatorReport:
    accepted: int = 0
    lost_frames: int = 0
    rejected: dict = field(default_factory=lambda: {reason: 0 for reason in REASONS})
    fallbacks: int = 0
    recoveries: int = 0


class ActuatorNode:
    """Checks command frames and produces the (delta, beta) the vehicle gets."""

    def __init__(self, codec: FrameCodec, limits: ActuatorLimits = ActuatorLimits(), events=None):
        self.codec = codec
        self.limits = limits
        self.events = events or (lambda t, level, text: None)
        self.channels = {STEERING: _Channel(), BRAKE: _Channel()}
        self.cycle = {name: codec.cycle_time(name) for name in self.channels}
        self.report = ActuatorReport()
        self.state = ACTIVE
        self.applied = {STEERING: 0.0, BRAKE: 0.0}

    def _reject(self, t: float, reason: str, name: str, channel: _Channel | None) -> None:
        self.report.rejected[reason] += 1
        if channel is not None:
            channel.valid_run = 0
        self.events(t, "warn", f"actuator rejected a {name} frame: {reason}")

    def receive(self, frame, t: float) -> None:
        decoded = self.codec.decode(frame)
        if decoded is None:
            return self._reject(t, "unexpected_id", f"0x{frame.arbitration_id:X}", None)
        channel = self.channels.get(decoded.name)
        if channel is None:
            return  # a known message for another node
        if decoded.counter is None:
            return self._reject(t, "bad_length", decoded.name, channel)
        if not decoded.checksum_ok:
            return self._reject(t, "bad_checksum", decoded.name, channel)
        lost_before = self.report.lost_frames
        if not self._sequence_ok(decoded.counter, channel):
            reason = "repeated_counter" if decoded.counter == channel.last_counter else "wrong_sequence"
            return self._reject(t, reason, decoded.name, channel)
        signal = self.codec.message(decoded.name).get_signal_by_name(SIGNALS[decoded.name])
        value = float(decoded.signals[signal.name])
        if not signal.minimum <= value <= signal.maximum:
            return self._reject(t, "out_of_range", decoded.name, channel)
        limit = self.limits.max_steering if decoded.name == STEERING else self.limits.max_braking
        if abs(value) > limit + 1e-9:
            return self._reject(t, "magnitude", decoded.name, channel)
        if self.report.lost_frames > lost_before:
            self.events(t, "warn", f"actuator: {self.report.lost_frames - lost_before} {decoded.name} "
                                   f"frame(s) missing before counter {decoded.counter}")
        channel.value = value
        channel.last_accepted = t
        channel.valid_run += 1
        self.report.accepted += 1

    def _sequence_ok(self, counter: int, channel: _Channel) -> bool:
        if channel.last_counter is None:
            channel.last_counter = counter
            return True
        step = (counter - channel.last_counter) % 16
        if 1 <= step <= self.limits.max_counter_delta:
            self.report.lost_frames += step - 1
            channel.last_counter, channel.candidate, channel.candidate_run = counter, None, 0
            return True
        if step != 0:
            follows = channel.candidate is not None and (counter - channel.candidate) % 16 == 1
            channel.candidate_run = channel.candidate_run + 1 if follows else 1
            channel.candidate = counter
            if channel.candidate_run >= self.limits.resync_frames:
                channel.last_counter, channel.candidate, channel.candidate_run = counter, None, 0
                return True
        return False

    def command(self, t: float, h: float) -> tuple[float, float]:
        """The (delta, beta) applied over [t, t + h]: fallback logic, then the rate limits."""
        stale = [name for name, ch in self.channels.items()
                 if t - ch.last_accepted > self.limits.stale_cycles * self.cycle[name]]
        if self.state == ACTIVE and stale:
            self.state = FALLBACK
            self.report.fallbacks += 1
            for channel in self.channels.values():  # recovery counts frames after the fallback
                channel.valid_run = 0
            self.events(t, "error", f"actuator fallback: no valid {' or '.join(stale)} for "
                                    f"{self.limits.stale_cycles:g} cycles; steering to 0, braking ratio "
                                    f"{self.limits.fallback_beta}")
        elif self.state == FALLBACK and not stale and all(
                ch.valid_run >= self.limits.recovery_frames for ch in self.channels.values()):
            self.state = ACTIVE
            self.report.recoveries += 1
            self.events(t, "info", f"actuator recovered after {self.limits.recovery_frames} valid frames")
        if self.state == ACTIVE:
            target = {name: ch.value for name, ch in self.channels.items()}
        else:
            target = {STEERING: 0.0, BRAKE: self.limits.fallback_beta}
        rates = {STEERING: self.limits.max_steering_rate, BRAKE: self.limits.max_braking_rate}
        for name, goal in target.items():
            step = rates[name] * h
            self.applied[name] += min(max(goal - self.applied[name], -step), step)
        return self.applied[STEERING], self.applied[BRAKE]
