"""What a node of the lkfmu bus needs, from the DBC alone (python-can, cantools, numpy): a
reference for integrators, shared by third_party_ecu.py and third_party_plant.py.

- `load(path)`: the DBC, with each message's AUTOSAR E2E properties set from its attributes
  E2EProfile, E2EDataID and E2EDataIDList. cantools reads E2E properties from ARXML only; without
  this a DBC message's `autosar` is None and `cantools.autosar.compute_profile2_crc(payload,
  message)` returns None. With it, cantools' own functions compute and check our CRCs.
- `Sender`: frames with their rolling counter and E2E CRC.
- `Receiver`: the DBC's receive rules (length, CRC, range, counter), bad frames counted by reason.
- `NodeBus`: a python-can bus; udp_multicast delivers a node's own frames back to it (and
  python-can drops the sender's address), so frames this node sent are recognised and dropped.
- `arguments` and `finish`: the options and the JSON report both programs share.
"""

import argparse
import json
from collections import Counter
from pathlib import Path

import can
import cantools
from cantools.autosar import apply_profile2_crc, apply_profile5_crc, check_profile2_crc, check_profile5_crc
from cantools.database.can.formats.arxml.end_to_end_properties import AutosarEnd2EndProperties
from cantools.database.can.formats.arxml.message_specifics import AutosarMessageSpecifics

MODULUS = {"P02": 16, "P05": 256}
PROTECTION = ("Checksum", "Counter", "FreshnessValue", "Authenticator")


def arguments(description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--can", required=True, help="python-can INTERFACE:CHANNEL")
    parser.add_argument("--report", help="write the JSON report here too")
    return parser


def finish(report: dict, path) -> None:
    """Print the report as JSON (and write it to `path`)."""
    print(json.dumps(report), flush=True)
    if path:
        Path(path).write_text(json.dumps(report))


def attribute(db, owner, name):
    """An attribute's value, else its definition's default."""
    found = owner.dbc.attributes.get(name)
    return found.value if found is not None else db.dbc.attribute_definitions[name].default_value


def load(path):
    """The DBC with `message.autosar.e2e` set from its E2E attributes."""
    db = cantools.database.load_file(str(path), strict=True)
    for message in db.messages:
        profile = attribute(db, message, "E2EProfile")
        e2e = AutosarEnd2EndProperties()
        e2e.category, e2e.payload_length = profile, message.length
        e2e.data_ids = ([int(v) for v in attribute(db, message, "E2EDataIDList").split(",")] if profile == "P02"
                        else [attribute(db, message, "E2EDataID")])
        message.autosar = AutosarMessageSpecifics()
        message.autosar.e2e = e2e
    return db


class NodeBus:
    def __init__(self, spec: str):
        interface, _, channel = spec.partition(":")
        extra = {"fd": False} if interface == "udp_multicast" else {}
        self.bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False, **extra)
        self.echoes = Counter() if interface == "udp_multicast" else None

    def send(self, frame: can.Message) -> None:
        self.bus.send(frame)
        if self.echoes is not None:
            self.echoes[frame.arbitration_id, bytes(frame.data)] += 1

    def recv(self, timeout: float):
        frame = self.bus.recv(timeout)
        while frame is not None and self.echoes is not None and self.echoes[frame.arbitration_id, bytes(frame.data)]:
            self.echoes[frame.arbitration_id, bytes(frame.data)] -= 1
            frame = self.bus.recv(0.0)
        return frame

    def close(self) -> None:
        self.bus.shutdown()


class Sender:
    """Encodes a message's signals with its next counter and the E2E CRC (cantools' own)."""

    def __init__(self, db):
        self.db, self.counters = db, Counter()

    def frame(self, name: str, signals: dict) -> can.Message:
        message = self.db.get_message_by_name(name)
        profile = message.autosar.e2e.category
        values = {s.name: 0 for s in message.signals if s.name in PROTECTION}
        for signal in message.signals:
            if signal.name in signals:  # saturated to the range: beyond it the receiver rejects the frame
                values[signal.name] = min(max(float(signals[signal.name]), signal.minimum), signal.maximum)
        values["Counter"] = self.counters[name] % MODULUS[profile]
        self.counters[name] += 1
        payload = message.encode(values, strict=False)
        apply = apply_profile2_crc if profile == "P02" else apply_profile5_crc
        return can.Message(arbitration_id=message.frame_id, data=apply(payload, message), is_extended_id=False)


class Receiver:
    """Checks the frames of `names` as the DBC says: length, E2E CRC, range, counter (a step of
    1..E2EMaxDeltaCounter; a new sequence followed after E2ESyncFrames frames in a row). A rejected
    frame changes nothing but its count; frames of other messages are `ignored`."""

    def __init__(self, db, node: str, names):
        self.db = db
        self.max_delta = attribute(db, db.get_node_by_name(node), "E2EMaxDeltaCounter")
        self.sync_frames = attribute(db, db.get_node_by_name(node), "E2ESyncFrames")
        self.messages = {db.get_message_by_name(n).frame_id: db.get_message_by_name(n) for n in names}
        self.last, self.candidate = {}, {}  # name: counter; name: (counter, run)
        self.rejected, self.accepted, self.ignored = Counter(), 0, 0

    def take(self, frame: can.Message):
        """(message name, physical signals) of an accepted frame, else None."""
        message = self.messages.get(frame.arbitration_id)
        if message is None or frame.is_extended_id or frame.is_remote_frame or frame.is_fd:
            self.ignored += 1
            return None
        reason, signals = self._check(message, bytes(frame.data))
        if reason is not None:
            self.rejected[reason] += 1
            return None
        self.accepted += 1
        return message.name, signals

    def _check(self, message, data: bytes):
        if len(data) != message.length:
            return "bad_length", None
        check = check_profile2_crc if message.autosar.e2e.category == "P02" else check_profile5_crc
        if not check(data, message):
            return "bad_checksum", None
        signals = message.decode(data, decode_choices=False)
        for signal in message.signals:
            if not signal.minimum - signal.scale / 2 <= signals[signal.name] <= signal.maximum + signal.scale / 2:
                return "out_of_range", None
        counter, last = signals["Counter"], self.last.get(message.name)
        modulus = MODULUS[message.autosar.e2e.category]
        step = (counter - last) % modulus if last is not None else 1
        if step == 0:
            return "repeated_counter", None
        if step > self.max_delta:
            previous, run = self.candidate.get(message.name, (None, 0))
            run = run + 1 if previous is not None and (counter - previous) % modulus == 1 else 1
            self.candidate[message.name] = (counter, run)
            if run < self.sync_frames:
                return "wrong_sequence", None
        self.last[message.name] = counter
        self.candidate.pop(message.name, None)
        return None, signals

    def report(self) -> dict:
        return {"accepted": self.accepted, "ignored": self.ignored, "rejected": dict(self.rejected)}
