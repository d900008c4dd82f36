"""The actuator node: the paper's mechanical intervention module on the bus.

Frames that are not for it (IDs other than SteeringCommand and BrakeCommand, extended, remote,
error or CAN FD frames) are ignored and counted (`ignored`): on a real bus other nodes talk too.
Each command frame is checked in this order, and the first failed check rejects it:
1. the length (`bad_length`) and the E2E CRC (`bad_checksum`): faults;
2. with SecOC on (harness/can/secoc.py), the MAC over the data ID, the frame and the freshness
   value: `bad_mac` (forged, or a replay older than 256 frames) or `replayed`;
3. the range of the DBC signal (`out_of_range`: the DBC's ranges are the actuator's limits, the
   paper's bounds of Table 2, +/-0.06 rad and +/-0.99) and the magnitude limit set here
   (`magnitude`, the same by default; a rig may set it tighter), blocked as openpilot's panda
   safety blocks violations;
4. the counter (AUTOSAR E2E state machine): the same counter again is `repeated_counter`; a step
   of 1..max_counter_delta is accepted (steps above 1 count `lost_frames`); a larger step is
   `wrong_sequence`, unless `resync_frames` frames in a row continue that new sequence, after
   which the receiver follows it.
The rule: a rejected frame changes nothing but its count. The counter, the freshness value, the
command and the run of accepted frames change only when a frame is accepted; the one exception
is the candidate of a new sequence (the resync rule), which only frames that passed checks 1-3
move. So blocked frames, whatever their counters, neither shift the counter state nor interrupt
a valid sender's run, and with SecOC a forger without the key, or a replay, cannot resync.
An accepted command is applied through a slew (rate) limit, while its request bit
(SteerRequest, BrakeRequest) is set; an accepted frame with the bit clear is the controller
handing back: that command goes to 0 (no intervention) through the same limit, and the frames
still count as valid for the stale timer and recovery. The actuator is unarmed until its first
accepted command frame: it applies nothing and never falls back, so a plant may start long before
its controller. Armed, when a command message has had no accepted frame for `stale_cycles` cycle
times (counted from the arming for a message not received yet), the actuator falls back:
steering to 0 and the braking ratio to `fallback_beta` (-0.2: with the "paper" loads a hard
brake, 9.4 m/s^2 = 0.2 x 46.8 m/s^2 per unit, eq. 6; 2 m/s^2 with the static loads), both through
the rate limits. It resumes after `recovery_frames` accepted frames of each command message
since the fallback began (a new sequence followed starts that count again). `status()` gives the
ActuatorStatus frame's signals (the state: unarmed, active or fallback).
"""

from dataclasses import dataclass, field

from harness.can.codec import FrameCodec

STEERING, BRAKE = "SteeringCommand", "BrakeCommand"
SIGNALS = {STEERING: "SteeringAngle", BRAKE: "BrakingRatio"}
REQUESTS = {STEERING: "SteerRequest", BRAKE: "BrakeRequest"}
REASONS = ("bad_length", "bad_checksum", "bad_mac", "replayed", "out_of_range", "magnitude",
           "repeated_counter", "wrong_sequence")
UNARMED, ACTIVE, FALLBACK = "unarmed", "active", "fallback"
STATES = (UNARMED, ACTIVE, FALLBACK)  # ActuatorStatus.ActuatorState's values, in order


def acceleration_per_ratio(vehicle) -> float:
    """The longitudinal acceleration per unit braking ratio, 2 mu (F_z,front + F_z,rear) / m: eq. 6's
    f_x = beta mu F_z on the four wheels, straight ahead at zero slip [m/s^2]."""
    return 2.0 * vehicle.mu * (vehicle.fz_front + vehicle.fz_rear) / vehicle.m


@dataclass(frozen=True)
class ActuatorLimits:
    max_steering: float = 0.06  # |delta| [rad] above which a frame is blocked (Table 2, the DBC's range)
    max_steering_rate: float = 10.0  # slew limit [rad/s]
    max_braking: float = 0.99  # |beta| above which a frame is blocked
    max_braking_rate: float = 100.0  # slew limit [1/s]
    stale_cycles: float = 3.0  # no accepted frame for this many cycle times: fallback
    recovery_frames: int = 5  # accepted frames in a row that end a fallback
    max_counter_delta: int = 2  # counter steps accepted (2: one frame may be lost)
    resync_frames: int = 3  # frames in a row of a new sequence that the receiver follows
    fallback_beta: float = -0.2  # braking ratio of the fallback (9.4 m/s^2 with the paper's loads)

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

    last_accepted: float  # time of the last accepted frame (the run's start before the first)
    last_counter: int | None = None
    candidate: int | None = None  # last counter of a sequence not (yet) followed
    candidate_run: int = 0
    valid_run: int = 0  # accepted frames since the fallback began or a new sequence was followed
    value: float = 0.0  # the last accepted command, 0 where its request bit was clear


@dataclass
class ActuatorReport:
    accepted: int = 0
    ignored: int = 0  # frames not for the actuator
    lost_frames: int = 0
    rejected: dict = field(default_factory=lambda: {reason: 0 for reason in REASONS})
    fallbacks: int = 0
    recoveries: int = 0


class ActuatorNode:
    """Checks command frames and produces the (delta, beta) the vehicle gets.

    `receive(frame, t)` takes every frame from the bus; `command(t, h)` gives the command over
    [t, t + h]. `secoc` (a SecOcReceiver) turns authentication on; `start` is when the run begins
    (the origin of a subclass's timers; the actuator's start when it is armed); `events(t, level,
    text)` receives rejections, fallback, recovery."""

    def __init__(self, codec: FrameCodec, limits: ActuatorLimits = ActuatorLimits(), events=None,
                 secoc=None, start: float = 0.0):
        self.codec = codec
        self.limits = limits
        self.events = events or (lambda t, level, text: None)
        self.secoc = secoc
        self.channels = {STEERING: _Channel(start), BRAKE: _Channel(start)}
        if secoc is not None and not all(secoc.secures(name) for name in self.channels):
            raise ValueError(f"SecOC on, but the DBC does not secure {STEERING} and {BRAKE} "
                             "(attribute SecOCDataID, signals FreshnessValue and Authenticator)")
        self.cycle = {name: codec.cycle_time(name) for name in self.channels}
        self.command_signals = {name: codec.message(name).get_signal_by_name(SIGNALS[name]) for name in self.channels}
        self.report = ActuatorReport()
        self.state = UNARMED
        self.applied = {STEERING: 0.0, BRAKE: 0.0}

    def receive(self, frame, t: float) -> bool:
        """Check one frame; True when it was accepted."""
        channel = None
        if self.codec.message_of(frame.arbitration_id) in self.channels:  # others are not decoded: none is one
            decoded = self.codec.decode(frame)
            channel = self.channels.get(decoded.name) if decoded is not None else None
        if channel is None:
            if self.report.ignored == 0:
                self.events(t, "info", f"actuator: ignoring frames that are not commands (first: "
                                       f"0x{frame.arbitration_id:X}); counted in the report")
            self.report.ignored += 1
            return False
        reason, freshness, value = self._check(frame, decoded)
        if reason is None and not self._sequence_ok(decoded.counter, channel):
            reason = "repeated_counter" if decoded.counter == channel.last_counter else "wrong_sequence"
        if reason is not None:
            self.report.rejected[reason] += 1
            self.events(t, "warn", f"actuator rejected a {decoded.name} frame: {reason}")
            return False
        self._accept(decoded, channel, freshness, value, t)
        return True

    def _check(self, frame, decoded) -> tuple[str | None, int, float]:
        """Checks 1-3 of the module docstring, which change no state: (reason or None, SecOC
        freshness value, the command's physical value)."""
        if decoded.counter is None:
            return "bad_length", 0, 0.0
        if not decoded.checksum_ok:
            return "bad_checksum", 0, 0.0
        freshness = 0
        if self.secoc is not None:
            reason, freshness = self.secoc.verify(decoded.name, bytes(frame.data))
            if reason is not None:
                return reason, 0, 0.0
        signal = self.command_signals[decoded.name]
        value = float(decoded.signals[signal.name])
        slack = signal.scale / 2  # the range's ends decode a rounding away from their DBC values
        if not signal.minimum - slack <= value <= signal.maximum + slack:
            return "out_of_range", 0, 0.0
        limit = self.limits.max_steering if decoded.name == STEERING else self.limits.max_braking
        if abs(value) > limit + 1e-9:
            return "magnitude", 0, 0.0
        return None, freshness, value

    def _accept(self, decoded, channel: _Channel, freshness: int, value: float, t: float) -> None:
        if channel.last_counter is None:
            lost = 0
        else:
            lost = (decoded.counter - channel.last_counter) % 16 - 1
        if channel.candidate_run >= self.limits.resync_frames:  # a new sequence followed
            lost = 0
            channel.valid_run = 0
            self.events(t, "warn", f"actuator follows a new {decoded.name} sequence at counter {decoded.counter}")
        elif lost > 0:
            self.report.lost_frames += lost
            self.events(t, "warn", f"actuator: {lost} {decoded.name} frame(s) missing before counter "
                                   f"{decoded.counter}")
        channel.last_counter, channel.candidate, channel.candidate_run = decoded.counter, None, 0
        if self.secoc is not None:
            self.secoc.accept(decoded.name, freshness)
        request = REQUESTS.get(decoded.name)  # None: a message without one (the ECU's feedback input)
        channel.value = value if request is None or decoded.signals[request] else 0.0
        channel.last_accepted = t
        channel.valid_run += 1
        self.report.accepted += 1

    def _sequence_ok(self, counter: int, channel: _Channel) -> bool:
        """Check 4: whether the counter continues the followed sequence, or completes a new one
        (which moves the candidate, the only state a rejected frame can change)."""
        if channel.last_counter is None:
            return True
        step = (counter - channel.last_counter) % 16
        if 1 <= step <= self.limits.max_counter_delta:
            return True
        if step != 0:
            follows = channel.candidate is not None and (counter - channel.candidate) % 16 == 1
            channel.candidate_run = channel.candidate_run + 1 if follows else 1
            channel.candidate = counter
            return channel.candidate_run >= self.limits.resync_frames
        return False

    def command(self, t: float, h: float) -> tuple[float, float]:
        """The (delta, beta) applied over [t, t + h]: arming, fallback logic, then the rate limits."""
        if self.state == UNARMED:
            self._arm(t)
        stale = self._stale(t)
        if self.state == ACTIVE and stale:
            self.state = FALLBACK
            self.report.fallbacks += 1
            for channel in self.channels.values():  # recovery counts frames after the fallback
                channel.valid_run = 0
            self.events(t, "error", f"actuator fallback: no valid {' or '.join(stale)} for "
                                    f"{self.limits.stale_cycles:g} cycles; steering to 0, braking ratio "
                                    f"{self.limits.fallback_beta}")
        elif self._recovers(stale):
            self.state = ACTIVE
            self.report.recoveries += 1
            self.events(t, "info", f"actuator recovered after {self.limits.recovery_frames} valid frames")
        for name, change in self._slew(h).items():
            self.applied[name] += change
        return self.applied[STEERING], self.applied[BRAKE]

    def holds(self, t: float, h: float) -> bool:
        """Whether `command(t, h)` would change nothing, no frame arriving before: no arming,
        fallback or recovery due at t, both commands at their targets (a master may then skip it)."""
        if self.state == UNARMED:
            return all(ch.last_counter is None for ch in self.channels.values())
        stale = self._stale(t)
        if (self.state == ACTIVE and stale) or self._recovers(stale):
            return False
        return all(self.applied[name] + change == self.applied[name] for name, change in self._slew(h).items())

    def _stale(self, t: float) -> list[str]:
        """The command messages without an accepted frame for `stale_cycles` cycles at t (armed)."""
        if self.state == UNARMED:
            return []
        return [name for name, ch in self.channels.items()
                if t - ch.last_accepted > self.limits.stale_cycles * self.cycle[name]]

    def _recovers(self, stale: list) -> bool:
        return self.state == FALLBACK and not stale and all(
            ch.valid_run >= self.limits.recovery_frames for ch in self.channels.values())

    def _slew(self, h: float) -> dict:
        """How far each applied command moves towards its target over h, within its rate limit."""
        if self.state != FALLBACK:
            target = {name: ch.value for name, ch in self.channels.items()}
        else:
            target = {STEERING: 0.0, BRAKE: self.limits.fallback_beta}
        rates = {STEERING: self.limits.max_steering_rate, BRAKE: self.limits.max_braking_rate}
        return {name: min(max(goal - self.applied[name], -rates[name] * h), rates[name] * h)
                for name, goal in target.items()}

    def _arm(self, t: float) -> None:
        """Armed once a command frame was accepted: the stale timer of a command message not
        received yet starts at the first accepted frame."""
        received = [ch.last_accepted for ch in self.channels.values() if ch.last_counter is not None]
        if received:
            self.state = ACTIVE
            for channel in self.channels.values():
                if channel.last_counter is None:
                    channel.last_accepted = min(received)
            self.events(t, "info", "actuator armed by its first valid command frame")

    def status(self, acceleration_per_ratio: float) -> dict:
        """The ActuatorStatus frame's signals; `acceleration_per_ratio`: the vehicle's a_x per unit
        beta (`acceleration_per_ratio` of lkfmu.params' parameters, eq. 6)."""
        return {"ActuatorState": STATES.index(self.state), "SteeringAngleApplied": self.applied[STEERING],
                "BrakingRatioApplied": self.applied[BRAKE], "AccelerationPerRatio": acceleration_per_ratio}
