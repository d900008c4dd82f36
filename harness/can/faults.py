"""Fault injection on the transmit path: drop, delay, corrupt, replay and spoof frames.

A fault is given as `KIND[:key=value,...]`, e.g. `drop:rate=0.2,start=0.5,end=1.0` or
`spoof:at=0.8`. Keys: `rate` (probability per matching frame, default 1), `start`/`end`
(simulation time window [s], end after start, default the whole run), `at` (only the first
matching frame at or after this time, no later than end), `message` (a DBC message name or
`commands`, the default: both commands), `delay` [s] (for delay, default 0.02), `seed`
(default 0). Effects:
- drop: the frame never reaches the bus;
- delay: it reaches the bus `delay` seconds later, from the node that sent it;
- corrupt: one payload bit is flipped after the CRC was computed (bad checksum);
- replay: the previous frame of that ID is sent again in its place (stale counter);
- spoof: a forged frame is sent in addition: the same ID, a full-left command, a valid CRC but a
  counter out of sequence (what an attacker who knows the E2E scheme but not the state could do);
- forge: a forged frame right after the real one: a full-left command with the next counter and
  the next SecOC freshness value, a valid CRC and a random authenticator (an attacker who reads
  the bus and knows E2E and the SecOC layout, but not the key). Without SecOC it takes the
  channel over; with SecOC every one is a `bad_mac`.
"""

import math
import random
from dataclasses import dataclass, field

import can

from harness.can.codec import FrameCodec
from harness.can.secoc import secured_layouts
from lkfmu.errors import LkfmuError

KINDS = ("drop", "delay", "corrupt", "replay", "spoof", "forge")
KEYS = ("rate", "start", "end", "at", "message", "delay", "seed")
COMMANDS = ("SteeringCommand", "BrakeCommand")
SPOOF_VALUES = {"SteeringCommand": {"SteeringAngle": 0.06, "SteerRequest": 1},
                "BrakeCommand": {"BrakingRatio": 0.99, "BrakeRequest": 1}}


class FaultSpecError(LkfmuError, ValueError):
    """A fault specification cannot be read; the message says which part and why."""


@dataclass
class Fault:
    kind: str
    rate: float = 1.0
    start: float = 0.0
    end: float = float("inf")
    at: float | None = None
    messages: tuple = COMMANDS
    delay: float = 0.02
    seed: int = 0
    fired: int = 0
    rng: random.Random = field(default=None, repr=False)

    def __post_init__(self):
        self.rng = random.Random(self.seed)

    def matches(self, name: str, t: float) -> bool:
        if name not in self.messages or not (self.start <= t <= self.end):
            return False
        if self.at is not None:
            return t >= self.at and self.fired == 0
        return self.rng.random() < self.rate


def parse_fault(text: str, codec: FrameCodec) -> Fault:
    """A Fault from `KIND[:key=value,...]`, or FaultSpecError naming the bad part."""
    kind, _, rest = text.partition(":")
    if kind not in KINDS:
        raise FaultSpecError(f"fault {text!r}: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    fault = Fault(kind)
    for item in filter(None, rest.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise FaultSpecError(f"fault {text!r}: expected key=value, got {item!r}")
        if key not in KEYS:
            raise FaultSpecError(f"fault {text!r}: unknown key {key!r} ({', '.join(KEYS)})")
        if key == "message":
            names = COMMANDS if value == "commands" else (value,)
            for name in names:
                try:
                    codec.message(name)
                except KeyError:
                    raise FaultSpecError(f"fault {text!r}: no message {value!r} in the DBC") from None
            fault.messages = names
        elif key == "seed":
            fault.seed = _value(text, key, value, int, "an integer")
            fault.rng = random.Random(fault.seed)
        else:
            number = _value(text, key, value, float, "a number")
            if math.isnan(number) or (math.isinf(number) and key != "end"):
                raise FaultSpecError(f"fault {text!r}: {key} must be a finite number, got {value!r}")
            if key == "rate" and not 0 <= number <= 1:
                raise FaultSpecError(f"fault {text!r}: rate must be a probability in [0, 1], got {value!r}")
            if key != "rate" and number < 0:
                raise FaultSpecError(f"fault {text!r}: {key} must be a time >= 0, got {value!r}")
            setattr(fault, key, number)
    if fault.end <= fault.start:
        raise FaultSpecError(f"fault {text!r}: end must be after start (the window [start, end]), got start "
                             f"{fault.start:g}, end {fault.end:g}: it would never fire")
    if fault.at is not None and fault.at > fault.end:
        raise FaultSpecError(f"fault {text!r}: at must be at or before end, got at {fault.at:g}, end {fault.end:g}: "
                             "it would never fire")
    if fault.kind in ("spoof", "forge") and not set(fault.messages) <= set(COMMANDS):
        raise FaultSpecError(f"fault {text!r}: {fault.kind} forges command frames only")
    return fault


def _value(text: str, key: str, value: str, kind, what: str):
    """`value` as `kind`, or FaultSpecError saying that `key` must be `what`."""
    try:
        return kind(value)
    except ValueError:
        raise FaultSpecError(f"fault {text!r}: {key} must be {what}, got {value!r}") from None


class FaultInjector:
    """Applies the faults to frames on their way to the bus; holds delayed frames with their sender."""

    def __init__(self, faults, codec: FrameCodec):
        self.faults = list(faults)
        self.codec = codec
        self.pending: list[tuple[float, str, can.Message]] = []  # (release time, sender, frame)
        self.previous: dict[int, can.Message] = {}
        self.injected: dict[str, int] = {kind: 0 for kind in KINDS}
        self.layouts = secured_layouts(codec)

    def apply(self, name: str, frame: can.Message, t: float, sender: str = "controller") -> list[can.Message]:
        """The frames to put on the bus now in place of `sender`'s `frame` (delayed ones come later)."""
        out = [frame]
        for fault in self.faults:
            if not out or not fault.matches(name, t):
                continue
            fault.fired += 1
            self.injected[fault.kind] += 1
            if fault.kind == "drop":
                out = []
            elif fault.kind == "delay":
                self.pending.append((t + fault.delay, sender, out.pop()))
            elif fault.kind == "corrupt":
                bad = bytearray(out[-1].data)
                bad[-1] ^= 0x01
                out[-1] = _copy(out[-1], bad)
            elif fault.kind == "replay" and frame.arbitration_id in self.previous:
                out[-1] = self.previous[frame.arbitration_id]
            elif fault.kind == "spoof":
                counter = (self.codec.decode(frame).counter + 8) % 16
                out.append(self.codec.encode(name, SPOOF_VALUES[name], counter))
            elif fault.kind == "forge":
                out.append(self._forged(name, frame, fault.rng))
        self.previous[frame.arbitration_id] = frame
        return out

    def _forged(self, name: str, frame: can.Message, rng: random.Random) -> can.Message:
        """The next frame of `frame`'s sequence with the forger's command and a guessed MAC."""
        payload = self.codec.encode(name, SPOOF_VALUES[name], self.codec.decode(frame).counter + 1).data
        layout = self.layouts.get(name)
        if layout is not None:
            freshness, _ = layout.fields(bytes(frame.data))
            payload = layout.with_fields(bytes(payload), freshness + 1, rng.getrandbits(layout.mac_bits))
        return self.codec.with_crc(name, payload)

    def waiting(self, t: float) -> bool:
        """Whether a delayed frame is due by t."""
        return any(release <= t for release, _, _ in self.pending)

    def due(self, t: float) -> list[tuple[str, can.Message]]:
        """Delayed frames whose time has come, as (sender, frame)."""
        ready = [(sender, frame) for release, sender, frame in self.pending if release <= t]
        self.pending = [held for held in self.pending if held[0] > t]
        return ready


def _copy(frame: can.Message, data) -> can.Message:
    return can.Message(arbitration_id=frame.arbitration_id, data=data, is_extended_id=frame.is_extended_id)
