"""Frames of the DBC with AUTOSAR E2E protection (rolling counter and CRC).

Encoding from the DBC fills neither: `FrameCodec.encode` takes the counter, encodes the signals
with the checksum zero, lets a SecOC sender (harness/can/secoc.py) fill FreshnessValue and
Authenticator where the message has them (else they stay 0), and then applies the E2E CRC, over
the whole frame, with `cantools.autosar`:
- profile 2 (CRC-8 in byte 0, 4-bit counter in byte 1): data ID list E2EDataID + counter;
- profile 5 (CRC-16 in bytes 0-1, 8-bit counter in byte 2): data ID E2EDataID.
Physical values are saturated to the signal's DBC range before encoding. `decode` knows only the
DBC's frames: an extended, remote, error or CAN FD frame is none of them, whatever its ID.
"""

from dataclasses import dataclass

import can
import cantools
from cantools.autosar.end_to_end import (check_profile2_crc, check_profile5_crc, compute_profile2_crc,
                                         compute_profile5_crc)

from can_dbc import LKFMU_DBC

COUNTER_MODULUS = {"P02": 16, "P05": 256}
PROTECTION_SIGNALS = ("Checksum", "FreshnessValue", "Authenticator")  # filled by the codec, not the caller


@dataclass(frozen=True)
class E2E:
    profile: str  # "P02" or "P05"
    data_id: int

    def data_id_for(self, counter: int) -> int:
        """Profile 2 takes its data ID from a list indexed by the counter."""
        return (self.data_id + counter) & 0xFF if self.profile == "P02" else self.data_id


@dataclass(frozen=True)
class Decoded:
    name: str
    signals: dict
    counter: int | None
    checksum_ok: bool


def load_database(path=LKFMU_DBC) -> cantools.database.can.Database:
    return cantools.database.load_file(str(path), strict=True)


class FrameCodec:
    """Encodes and decodes the DBC's messages with their E2E protection."""

    def __init__(self, database=None):
        self.db = database or load_database()
        profiles = self.db.dbc.attribute_definitions["E2EProfile"].choices
        self.e2e: dict[str, E2E | None] = {}
        for message in self.db.messages:
            profile = profiles[message.dbc.attributes["E2EProfile"].value]
            self.e2e[message.name] = (E2E(profile, message.dbc.attributes["E2EDataID"].value)
                                      if profile != "None" else None)

    def message(self, name: str):
        return self.db.get_message_by_name(name)

    def cycle_time(self, name: str) -> float:
        """GenMsgCycleTime in seconds."""
        return self.message(name).cycle_time / 1000.0

    def saturate(self, name: str, signals: dict) -> dict:
        """Physical values clamped to their signals' DBC ranges."""
        message = self.message(name)
        out = {}
        for key, value in signals.items():
            signal = message.get_signal_by_name(key)
            out[key] = min(max(float(value), signal.minimum), signal.maximum)
        return out

    def encode(self, name: str, signals: dict, counter: int, secoc=None) -> can.Message:
        """The frame of `signals` with E2E `counter`; `secoc` (a SecOcSender) authenticates the
        messages it secures."""
        message = self.message(name)
        e2e = self.e2e[name]
        values = {**self.saturate(name, signals), "Counter": counter % COUNTER_MODULUS[e2e.profile]}
        unset = {s.name: 0 for s in message.signals if s.name in PROTECTION_SIGNALS}
        payload = message.encode({**values, **unset}, strict=True)
        if secoc is not None and secoc.secures(name):
            payload = secoc.secure(name, payload)
        return self.with_crc(name, payload)

    def with_crc(self, name: str, payload: bytes) -> can.Message:
        """The frame of `payload` with its E2E CRC computed (over the counter it carries)."""
        message = self.message(name)
        e2e = self.e2e[name]
        payload = bytearray(payload)
        if e2e.profile == "P02":
            payload[0] = compute_profile2_crc(bytes(payload), e2e.data_id_for(payload[1] & 0x0F))
        else:
            crc = compute_profile5_crc(bytes(payload), e2e.data_id)
            payload[0], payload[1] = crc & 0xFF, crc >> 8
        return can.Message(arbitration_id=message.frame_id, data=payload, is_extended_id=False)

    def decode(self, frame: can.Message) -> Decoded | None:
        """The frame's message, or None for a frame that is none of the DBC's."""
        if frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame or frame.is_fd:
            return None
        try:
            message = self.db.get_message_by_frame_id(frame.arbitration_id)
        except KeyError:
            return None
        if len(frame.data) != message.length:
            return Decoded(message.name, {}, None, False)
        signals = message.decode(bytes(frame.data), decode_choices=False)
        e2e = self.e2e[message.name]
        counter = int(signals["Counter"])
        payload = bytes(frame.data)
        if e2e.profile == "P02":
            ok = check_profile2_crc(payload, e2e.data_id_for(counter))
        else:
            ok = check_profile5_crc(payload, e2e.data_id)
        return Decoded(message.name, signals, counter, bool(ok))
