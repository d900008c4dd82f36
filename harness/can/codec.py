"""Frames of the DBC with AUTOSAR E2E protection (rolling counter and CRC).

Encoding from the DBC fills neither: `FrameCodec.encode` takes the counter, encodes the signals
with the checksum zero, lets a SecOC sender (harness/can/secoc.py) fill FreshnessValue and
Authenticator where the message has them (else they stay 0), and then applies the E2E CRC, over
the whole frame (harness/can/e2e_crc.py), as the message attributes say (`e2e_of`):
- E2EProfile "P02" (CRC-8 in byte 0, 4-bit counter in byte 1): data ID E2EDataIDList[counter]
  (16 IDs; a DBC without the list, as lkfmu 0.1's: E2EDataID + counter);
- E2EProfile "P05" (CRC-16 in bytes 0-1, 8-bit counter in byte 2): data ID E2EDataID.
Physical values are saturated to the signal's DBC range before encoding. `decode` knows only the
DBC's frames: an extended, remote, error or CAN FD frame is none of them, whatever its ID.

The codec is on the ECU's latency path, so each message's layout is read from the DBC once
(`_Layout`) and a frame is packed and unpacked as one little-endian integer with cantools'
conversions of the signals (raw = round((value - offset) / scale) and back): the bytes and values
are cantools' own. That needs standard-ID messages of Intel integer signals, with an E2E profile
and a Counter, whose DBC ranges fit their bits; `FrameCodec` refuses a DBC with any other.
"""

import copy
import operator
from dataclasses import dataclass
from pathlib import Path

import can
import cantools

from can_dbc import LKFMU_DBC
from harness.can.e2e_crc import profile2_crc, profile5_crc
from lkfmu.cache import cached
from lkfmu.errors import LkfmuError

COUNTER_MODULUS = {"P02": 16, "P05": 256}
PROTECTION_SIGNALS = ("Checksum", "FreshnessValue", "Authenticator")  # filled by the codec, not the caller


class DbcLayoutError(LkfmuError, ValueError):
    """A DBC message the codec cannot encode; the message names it, the signal and why."""


class SignalNamesError(LkfmuError, ValueError):
    """The signals given to encode a message are not its signals; the message names them."""


@dataclass(frozen=True)
class E2E:
    profile: str  # "P02" or "P05"
    data_id: int  # E2EDataID: profile 5's data ID, the first of profile 2's list
    data_ids: tuple[int, ...] = ()  # profile 2: the data ID of each counter value

    def data_id_for(self, counter: int) -> int:
        """Profile 2 takes its data ID from a list indexed by the counter."""
        return self.data_ids[counter] if self.profile == "P02" else self.data_id

    def with_crc(self, payload: bytes) -> bytearray:
        """The payload with its CRC (profile 2: over the counter in byte 1's low nibble)."""
        payload = bytearray(payload)
        if self.profile == "P02":
            payload[0] = profile2_crc(payload, self.data_id_for(payload[1] & 0x0F))
        else:
            payload[0:2] = profile5_crc(payload, self.data_id).to_bytes(2, "little")
        return payload

    def crc_ok(self, payload: bytes, counter: int) -> bool:
        if self.profile == "P02":
            return payload[0] == profile2_crc(payload, self.data_id_for(counter))
        return payload[0] | payload[1] << 8 == profile5_crc(payload, self.data_id)


class Frame(can.Message):
    """A frame the codec made. python-can's virtual bus copies a frame for each receiver with
    `copy.deepcopy`, which copies a can.Message's payload through copy's generic reduction;
    this copy is the same message with a payload of its own, made directly."""

    __slots__ = ()

    def __deepcopy__(self, memo):
        copied = Frame.__new__(Frame)  # the fields as can.Message's constructor sets them, without it
        copied.timestamp = self.timestamp
        copied.arbitration_id = self.arbitration_id
        copied.is_extended_id = self.is_extended_id
        copied.is_remote_frame = self.is_remote_frame
        copied.is_error_frame = self.is_error_frame
        copied.channel = copy.deepcopy(self.channel, memo)
        copied.is_fd = self.is_fd
        copied.is_rx = self.is_rx
        copied.bitrate_switch = self.bitrate_switch
        copied.error_state_indicator = self.error_state_indicator
        copied.dlc = self.dlc
        copied.data = bytearray(self.data)
        return copied


@dataclass(frozen=True)
class Decoded:
    name: str
    signals: dict
    counter: int | None
    checksum_ok: bool


def load_database(path=LKFMU_DBC) -> cantools.database.can.Database:
    """The DBC's database, parsed once for each content and cantools version (lkfmu/cache.py):
    the parse was about 15 ms of a run's start, its pickle loads in 2."""
    source = cantools.__version__.encode() + b"\0" + Path(path).read_bytes()
    return cached("dbc", source, lambda: cantools.database.load_file(str(path), strict=True))


def attribute(database, owner, name: str):
    """A DBC attribute of a message or node: its value, else the definition's default (cantools
    leaves defaults out of `.dbc.attributes`), else None. An ENUM reads as its choice's name."""
    definition = database.dbc.attribute_definitions.get(name)
    found = owner.dbc.attributes.get(name) if owner.dbc is not None else None
    value = found.value if found is not None else (definition.default_value if definition else None)
    if definition is not None and definition.type_name == "ENUM" and isinstance(value, int):
        value = definition.choices[value]
    return value


def e2e_of(database, message) -> E2E:
    """The E2E parameters the message's attributes give (E2EProfile, E2EDataID, E2EDataIDList)."""
    profile, data_id = attribute(database, message, "E2EProfile"), attribute(database, message, "E2EDataID") or 0
    if profile != "P02":
        return E2E(profile, data_id)
    listed = attribute(database, message, "E2EDataIDList")
    try:
        data_ids = (tuple(int(v) for v in listed.split(",")) if listed
                    else tuple((data_id + c) & 0xFF for c in range(16)))
    except ValueError:
        data_ids = ()
    if len(data_ids) != 16 or not all(0 <= v <= 255 for v in data_ids):
        raise DbcLayoutError(f"DBC message {message.name}: E2EDataIDList must be 16 comma-separated data IDs "
                             f"0..255, got {listed!r}")
    return E2E(profile, data_id, data_ids)


class _Layout:
    """One message as the codec uses it: its cantools Message, E2E parameters and, per signal,
    the bits it takes in the frame read as a little-endian integer, its range and conversion."""

    def __init__(self, message, e2e: E2E):
        self.message, self.name, self.length, self.e2e = message, message.name, message.length, e2e
        self.modulus = COUNTER_MODULUS[e2e.profile]
        signals = {s.name: s for s in message.signals}
        inputs = [s for s in message.signals if s.name not in ("Counter", *PROTECTION_SIGNALS)]
        self.inputs = frozenset(s.name for s in inputs)  # what the caller gives
        self.known = frozenset(signals)  # what the caller may give (Counter and protection: ignored)
        counter = signals["Counter"]
        self.counter = (counter.start, counter.conversion.numeric_scaled_to_raw)
        self.encoding = tuple((s.name, s.start, (1 << s.length) - 1, s.minimum, s.maximum,
                               s.conversion.numeric_scaled_to_raw) for s in inputs)
        self.decoding = tuple((s.name, s.start, (1 << s.length) - 1, 1 << (s.length - 1) if s.is_signed else 0,
                               s.conversion.raw_to_scaled) for s in message.signals)

    def pack(self, signals: dict, counter: int) -> bytes:
        """The frame of `signals`, saturated to their ranges, with `counter` (modulo the profile's)
        and the checksum and SecOC fields 0."""
        if signals.keys() != self.inputs:
            self._check_names(signals)
        try:
            counter = operator.index(counter) % self.modulus
        except TypeError:
            raise TypeError(f"{self.name}: the E2E counter must be an integer, got {counter!r}") from None
        counter_start, counter_to_raw = self.counter
        raw = counter_to_raw(counter) << counter_start
        try:
            for name, start, mask, minimum, maximum, to_raw in self.encoding:
                raw |= (to_raw(min(max(float(signals[name]), minimum), maximum)) & mask) << start
        except ValueError as error:  # NaN (round) or not a number (float)
            raise ValueError(f"{self.name}: signal {name} = {signals[name]!r} cannot be encoded ({error})") from None
        return raw.to_bytes(self.length, "little")

    def unpack(self, data: bytes) -> dict:
        """The physical values of a frame of the message's length, in the DBC's signal order."""
        raw = int.from_bytes(data, "little")
        signals = {}
        for name, start, mask, sign, to_physical in self.decoding:
            value = raw >> start & mask
            if value & sign:
                value -= mask + 1
            signals[name] = to_physical(value, False)
        return signals

    def _check_names(self, signals: dict) -> None:
        problems = []
        if unknown := sorted(signals.keys() - self.known):
            problems.append(f"no signal {', '.join(unknown)} in the DBC")
        if missing := sorted(self.inputs - signals.keys()):
            problems.append(f"signal {', '.join(missing)} missing")
        if problems:
            raise SignalNamesError(f"{self.name}: {'; '.join(problems)} (the caller gives "
                                   f"{', '.join(sorted(self.inputs))})")


def _check_layout(message, profile: str) -> None:
    """Raise DbcLayoutError for a message the codec cannot pack (see the module docstring)."""
    if message.is_extended_frame or message.is_multiplexed():
        raise DbcLayoutError(f"DBC message {message.name}: extended and multiplexed messages are not supported")
    if profile not in COUNTER_MODULUS or "Counter" not in {s.name for s in message.signals}:
        raise DbcLayoutError(f"DBC message {message.name}: needs an E2EProfile ({' or '.join(COUNTER_MODULUS)}) "
                             f"and a Counter signal; it has E2EProfile {profile}, signals "
                             f"{', '.join(s.name for s in message.signals)}")
    for signal in message.signals:
        where = f"DBC message {message.name} signal {signal.name}"
        if signal.byte_order != "little_endian" or signal.is_float:
            raise DbcLayoutError(f"{where}: only Intel (little-endian) integer signals are supported")
        if signal.minimum is None or signal.maximum is None:
            raise DbcLayoutError(f"{where}: needs a range [minimum|maximum] to saturate to")
        bits = signal.length
        low, high = (-(1 << bits - 1), (1 << bits - 1) - 1) if signal.is_signed else (0, (1 << bits) - 1)
        raws = sorted(signal.conversion.numeric_scaled_to_raw(v) for v in (signal.minimum, signal.maximum))
        if raws[0] < low or raws[1] > high:
            raise DbcLayoutError(f"{where}: the range [{signal.minimum}, {signal.maximum}] is raw "
                                 f"{raws[0]}..{raws[1]}, beyond the {bits}-bit raw range {low}..{high}")


class FrameCodec:
    """Encodes and decodes the DBC's messages with their E2E protection."""

    def __init__(self, database=None):
        self.db = database or load_database()
        self.e2e: dict[str, E2E] = {}
        self._layouts: dict[str, _Layout] = {}
        for message in self.db.messages:
            _check_layout(message, attribute(self.db, message, "E2EProfile"))
            self.e2e[message.name] = e2e_of(self.db, message)
            self._layouts[message.name] = _Layout(message, self.e2e[message.name])
        self._by_frame_id = {layout.message.frame_id: layout for layout in self._layouts.values()}

    def message(self, name: str):
        return self.db.get_message_by_name(name)

    def message_of(self, frame_id: int) -> str | None:
        """The name of the DBC message with this frame ID (None: none has it)."""
        layout = self._by_frame_id.get(frame_id)
        return layout.name if layout is not None else None

    def cycle_time(self, name: str) -> float:
        """GenMsgCycleTime in seconds."""
        return self.message(name).cycle_time / 1000.0

    def timeout(self, name: str) -> float:
        """GenMsgTimeoutTime in seconds: how long its receiver waits for an accepted frame."""
        return attribute(self.db, self.message(name), "GenMsgTimeoutTime") / 1000.0

    def node_rule(self, node: str, name: str):
        """A receiving node's rule (a node attribute: E2EMaxDeltaCounter, RecoveryFrames, ...)."""
        return attribute(self.db, self.db.get_node_by_name(node), name)

    def encode(self, name: str, signals: dict, counter: int, secoc=None) -> can.Message:
        """The frame of `signals` with E2E `counter`; `secoc` (a SecOcSender) authenticates the
        messages it secures."""
        layout = self._layouts[name]
        payload = layout.pack(signals, counter)
        if secoc is not None and secoc.secures(name):
            payload = secoc.secure(name, payload)
        return self.with_crc(name, payload)

    def with_crc(self, name: str, payload: bytes) -> can.Message:
        """The frame of `payload` with its E2E CRC computed (over the counter it carries)."""
        layout = self._layouts[name]
        if len(payload) != layout.length:
            raise ValueError(f"{name}: a payload of {len(payload)} bytes; the DBC's frame has {layout.length}")
        return Frame(arbitration_id=layout.message.frame_id, data=layout.e2e.with_crc(payload), is_extended_id=False)

    def decode(self, frame: can.Message) -> Decoded | None:
        """The frame's message, or None for a frame that is none of the DBC's."""
        if frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame or frame.is_fd:
            return None
        layout = self._by_frame_id.get(frame.arbitration_id)
        if layout is None:
            return None
        if len(frame.data) != layout.length:
            return Decoded(layout.name, {}, None, False)
        payload = bytes(frame.data)
        signals = layout.unpack(payload)
        counter = int(signals["Counter"])
        return Decoded(layout.name, signals, counter, layout.e2e.crc_ok(payload, counter))
