"""AUTOSAR SecOC-style authentication of the command messages (opt-in: `lkfmu run --secoc-key FILE`).

E2E (harness/can/codec.py) detects faults, not attackers: anyone on the bus can compute the CRC
and follow the counter. SecOC adds a message authentication code that only the key holder can
compute, over a freshness value that never repeats. The layout is AUTOSAR SecOC profile 1
(24Bit-CMAC-8Bit-FV): a secured message (one with the DBC attribute SecOCDataID and the signals
FreshnessValue and Authenticator) carries the 8 least significant bits of a 64-bit freshness
value and the 24 most significant bits of an AES-128 CMAC (NIST SP 800-38B) over

    SecOCDataID (2 bytes, big endian) | the frame with Checksum, FreshnessValue and Authenticator
    zeroed (8 bytes) | the full freshness value (8 bytes, big endian).

The sender's freshness value counts the frames of each message from 1. The receiver keeps the
latest value it accepted, L (0 at the start), takes the value in (L, L + 256] whose low 8 bits
the frame carries and verifies the MAC with it. So a forged frame passes with probability 2^-24
per try, and a replayed frame never does (its freshness value is at most L, the one it is checked
with above L). A replay of one of the last 256 frames is recognised as such (`replayed`: it
verifies with the value 256 lower); older replays count as `bad_mac`. The E2E CRC is computed
after the MAC, over the whole frame, so a transmission fault remains a `bad_checksum`.

The receiver's state changes only through `accept`, which the actuator calls for a frame that
passed all its checks: a rejected frame leaves it untouched. Both ends start at 0 with each run:
a run's frames verify in another run with the same key, so give each session its own key (a
vehicle would keep the freshness value across power cycles).
"""

import string
from dataclasses import dataclass
from pathlib import Path

from harness.can.codec import FrameCodec
from lkfmu.errors import LkfmuError

KEY_BYTES = 16  # AES-128
FRESHNESS, AUTHENTICATOR = "FreshnessValue", "Authenticator"
PROFILE = "SecOC profile 1 (24-bit AES-128 CMAC, 8-bit truncated freshness value)"


class SecOcKeyError(LkfmuError, ValueError):
    """A key file cannot be used; the message names the file and what is wrong."""


def load_key(path) -> bytes:
    """The 16-byte AES key in a file: 16 raw bytes, or 32 hex digits (whitespace ignored)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise SecOcKeyError(f"SecOC key file {path}: cannot be read ({error.strerror or error})") from None
    if len(data) == KEY_BYTES:
        return data
    text = b"".join(data.split())
    if len(text) != 2 * KEY_BYTES:
        raise SecOcKeyError(f"SecOC key file {path}: an AES-128 key is {KEY_BYTES} raw bytes or "
                            f"{2 * KEY_BYTES} hex digits; the file has {len(data)} bytes"
                            f"{f' ({len(text)} without whitespace)' if len(text) != len(data) else ''}")
    bad = next((k for k, c in enumerate(text) if chr(c) not in string.hexdigits), None)
    if bad is not None:  # the key material is not echoed
        raise SecOcKeyError(f"SecOC key file {path}: {2 * KEY_BYTES} characters but character {bad + 1} "
                            "is not a hex digit")
    return bytes.fromhex(text.decode("ascii"))


@dataclass(frozen=True)
class SecuredLayout:
    """Where a secured message carries its SecOC fields (bit positions in the frame read as a
    little-endian integer; the DBC's signals are Intel)."""

    data_id: int
    freshness_start: int
    freshness_bits: int
    mac_start: int
    mac_bits: int
    authentic_mask: int  # the bits the MAC covers: all but Checksum, FreshnessValue, Authenticator
    length: int

    def fields(self, data: bytes) -> tuple[int, int]:
        """(truncated freshness value, truncated MAC) of a frame."""
        raw = int.from_bytes(data, "little")
        return ((raw >> self.freshness_start) & ((1 << self.freshness_bits) - 1),
                (raw >> self.mac_start) & ((1 << self.mac_bits) - 1))

    def with_fields(self, data: bytes, freshness: int, mac: int) -> bytes:
        """The frame with its truncated freshness value and MAC set."""
        raw = int.from_bytes(data, "little") & self.authentic_mask
        raw |= (freshness & ((1 << self.freshness_bits) - 1)) << self.freshness_start
        raw |= (mac & ((1 << self.mac_bits) - 1)) << self.mac_start
        return raw.to_bytes(self.length, "little")

    def authentic(self, data: bytes) -> bytes:
        return (int.from_bytes(data, "little") & self.authentic_mask).to_bytes(self.length, "little")


def secured_layouts(codec: FrameCodec) -> dict[str, SecuredLayout]:
    """The DBC's secured messages (attribute SecOCDataID, signals FreshnessValue and Authenticator)."""
    layouts = {}
    for message in codec.db.messages:
        data_id = message.dbc.attributes.get("SecOCDataID")
        names = {s.name: s for s in message.signals}
        if data_id is None or not {FRESHNESS, AUTHENTICATOR} <= set(names):
            continue
        fields = [names[n] for n in ("Checksum", FRESHNESS, AUTHENTICATOR)]
        if any(s.byte_order != "little_endian" for s in fields):
            raise LkfmuError(f"DBC message {message.name}: SecOC fields must be Intel (little endian)")
        covered = (1 << 8 * message.length) - 1
        for signal in fields:
            covered &= ~(((1 << signal.length) - 1) << signal.start)
        layouts[message.name] = SecuredLayout(data_id.value, names[FRESHNESS].start, names[FRESHNESS].length,
                                              names[AUTHENTICATOR].start, names[AUTHENTICATOR].length,
                                              covered, message.length)
    return layouts


class _Mac:
    """The key and the truncated MAC of a frame."""

    def __init__(self, key: bytes, codec: FrameCodec):
        if len(key) != KEY_BYTES:
            raise SecOcKeyError(f"a SecOC key is {KEY_BYTES} bytes, got {len(key)}")
        from cryptography.hazmat.primitives.ciphers import algorithms  # a run without SecOC does not load it
        from cryptography.hazmat.primitives.cmac import CMAC

        self._cmac = CMAC(algorithms.AES(key))  # copied per frame: the key schedule is done once
        self.layouts = secured_layouts(codec)

    def secures(self, name: str) -> bool:
        return name in self.layouts

    def mac(self, name: str, data: bytes, freshness: int) -> int:
        """The truncated MAC of a frame (its SecOC fields are ignored) with a full freshness value."""
        layout = self.layouts[name]
        cmac = self._cmac.copy()
        cmac.update(layout.data_id.to_bytes(2, "big") + layout.authentic(data) + freshness.to_bytes(8, "big"))
        return int.from_bytes(cmac.finalize(), "big") >> (128 - layout.mac_bits)


class SecOcSender(_Mac):
    """Fills the freshness value and the MAC of each secured frame it sends."""

    def __init__(self, key: bytes, codec: FrameCodec):
        super().__init__(key, codec)
        self.freshness = {name: 0 for name in self.layouts}

    def secure(self, name: str, payload: bytes) -> bytes:
        """The payload with the next freshness value of its message and its MAC (CRC not yet set)."""
        self.freshness[name] += 1
        value = self.freshness[name]
        return self.layouts[name].with_fields(payload, value, self.mac(name, payload, value))


class SecOcReceiver(_Mac):
    """Verifies secured frames; keeps the latest accepted freshness value of each message."""

    def __init__(self, key: bytes, codec: FrameCodec):
        super().__init__(key, codec)
        self.latest = {name: 0 for name in self.layouts}

    def verify(self, name: str, data: bytes) -> tuple[str | None, int]:
        """(None, full freshness value) for an authentic fresh frame, else (`bad_mac` or
        `replayed`, 0). Changes nothing: call `accept` once the frame is taken."""
        layout = self.layouts[name]
        truncated, mac = layout.fields(data)
        modulus = 1 << layout.freshness_bits
        latest = self.latest[name]
        freshness = latest - latest % modulus + truncated
        if freshness <= latest:
            freshness += modulus
        if self.mac(name, data, freshness) == mac:
            return None, freshness
        if freshness > modulus and self.mac(name, data, freshness - modulus) == mac:
            return "replayed", 0
        return "bad_mac", 0

    def accept(self, name: str, freshness: int) -> None:
        self.latest[name] = freshness
