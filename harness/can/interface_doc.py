"""The bus's interface document (docs/bus.md), generated from the DBC: `interface_document()`.

Everything a third party needs is in the DBC (can_dbc/lkfmu.dbc): the messages, their senders,
cycles, timeouts and E2E parameters (message attributes), the signals with unit, scale, range,
value tables and meaning (comments), the nodes' rules (node comments and attributes). This module
only lays them out as Markdown, with the few paragraphs on how to use them that are not data
(computing the CRCs with cantools, udp_multicast's echo). `lkfmu dbc --doc` writes it; a test
regenerates it and compares it with the checked-in file.
"""

from can_dbc import LKFMU_DBC
from harness.can.codec import attribute, e2e_of, load_database

NODE_RULES = (("E2EMaxDeltaCounter", "counter steps accepted (1 = none lost)"),
              ("E2ESyncFrames", "frames in a row of a new counter sequence that it follows"),
              ("RecoveryFrames", "accepted frames of every message it needs that end a fallback or a dropped request"),
              ("MaxBadFrames", "rejected frames in a row that drop the request (0: no such rule)"),
              ("MaxSteeringRate", "steering slew limit [rad/s]"),
              ("MaxBrakingRate", "braking ratio slew limit [1/s]"),
              ("FallbackBrakingRatio", "braking ratio of the fallback"))
SEND_TYPES = {"Cyclic": "every cycle", "CyclicAndOnChange": "every cycle and on change"}
USAGE = """\
## Using the DBC

**E2E with cantools.** cantools reads AUTOSAR E2E properties from ARXML only: a DBC message's
`autosar` is None and `cantools.autosar.compute_profile2_crc(payload, message)` returns None.
Set them from the attributes once after loading, then cantools' own `compute_*`, `check_*` and
`apply_profile2_crc` / `apply_profile5_crc` take the message alone (examples/dbc_node.py):

```python title="as examples/dbc_node.py does (tests/test_bus_contract.py runs it)"
from cantools.database.can.formats.arxml.end_to_end_properties import AutosarEnd2EndProperties
from cantools.database.can.formats.arxml.message_specifics import AutosarMessageSpecifics

for message in db.messages:
    attrs = {k: a.value for k, a in message.dbc.attributes.items()}
    e2e = AutosarEnd2EndProperties()
    e2e.category, e2e.payload_length = attrs["E2EProfile"], message.length
    e2e.data_ids = ([int(v) for v in attrs["E2EDataIDList"].split(",")] if attrs["E2EProfile"] == "P02"
                    else [attrs["E2EDataID"]])
    message.autosar = AutosarMessageSpecifics()
    message.autosar.e2e = e2e
```

Encode a frame with its Counter and the protection signals 0, then apply the CRC. A value
beyond its signal's range is rejected by the receiver, not clipped: saturate before encoding.
The ends of a range decode a rounding beyond their DBC value (0.06 rad is raw 6000, which
decodes to 0.060000000000000005): compare with half a scale step of slack, or compare raw values.

**udp_multicast** (python-can's multicast bus, for two processes without CAN hardware; only in a
network namespace of your own: `unshare -n`, `ip link set lo up`, `ip route add 224.0.0.0/4 dev
lo`) delivers a node's own frames back to it, and python-can drops the sender's address, so a
node cannot tell them from another's by the frame: it must remember what it sent (ID and payload)
and drop those frames once each. SocketCAN does not echo (with `receive_own_messages=False`).
lkfmu's nodes (harness/nodes/bus.py) and examples/dbc_node.py do so.

**Reference nodes.** examples/third_party_ecu.py (a lane keeper steering from the lane set) and
examples/third_party_plant.py (a single-track vehicle behind an actuator of these rules) use
python-can, cantools, numpy and this DBC only; the tests run them against `lkfmu plant` and
`lkfmu ecu` (tests/test_bus_contract.py) on udp_multicast in a namespace, at time scale 10 on a
shared 2-core host. Measured there: third_party_ecu.py against `lkfmu plant table4` (2 s) ran
199 feedback sets (no fallback, or one recovered from where the host delayed commands), within 0.28 m of the ideal line after 1.5 s (1 m off at the
start), 0.56 m from the box, at 9.57 m/s (set speed 9.5); `lkfmu ecu table4` (Algorithm 1) and
`lkfmu ecu tanh_lane_change_10` (the MPC) against third_party_plant.py (a linear-tyre single
track, a_x = beta g) ended 2.5 cm from their lines; each counted its injected bad frame under its
reason (bad_checksum, out_of_range). An `lkfmu ecu` started 2 s after `lkfmu plant`: the
actuator reported unarmed in every ActuatorStatus until the ECU's first command (at plant time
2.2 s: the loaded host took 20 s to start the ECU), applied nothing and did not fall back before it; it fell back once the ECU had
stopped (on the loaded host also where commands came more than 30 ms late, recovering after 5). The fallback brakes at
0.2 x 46.84 = 9.37 m/s^2 with the paper's loads (1.96 m/s^2 with the static ones).
"""


def _number(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _bits(signal) -> str:
    return f"{signal.start}\\|{signal.length}{'s' if signal.is_signed else 'u'}"


def _values(signal) -> str:
    if not signal.choices:
        return ""
    return "; ".join(f"{int(k)} {v}" for k, v in sorted(signal.choices.items()))


def _message_row(db, message) -> str:
    e2e = e2e_of(db, message)
    data_id = (f"list 0x{e2e.data_ids[0]:02X}..0x{e2e.data_ids[-1]:02X} (E2EDataID + counter)"
               if e2e.profile == "P02" else f"0x{e2e.data_id:04X}")
    timeout = attribute(db, message, "GenMsgTimeoutTime")
    secoc = attribute(db, message, "SecOCDataID")
    return (f"| 0x{message.frame_id:03X} | {message.name} | {', '.join(message.senders)} | "
            f"{', '.join(sorted({r for s in message.signals for r in s.receivers}))} | {message.cycle_time} ms, "
            f"{SEND_TYPES[attribute(db, message, 'GenMsgSendType')]} | {f'{timeout} ms' if timeout else '-'} | "
            f"{'yes' if attribute(db, message, 'Required') else 'optional'} | {e2e.profile}, {data_id} | "
            f"{f'0x{secoc:03X}' if secoc else '-'} |")


def _signal_row(signal) -> str:
    offset = f", offset {_number(signal.offset)}" if signal.offset else ""
    meaning = " ".join(part for part in (signal.comment or "", _values(signal)) if part)
    return (f"| {signal.name} | {_bits(signal)} | {signal.unit or '-'} | {_number(signal.scale)}{offset} | "
            f"{_number(signal.minimum)} .. {_number(signal.maximum)} | {meaning} |")


def interface_document(path=LKFMU_DBC) -> str:
    """docs/bus.md's text, from the DBC at `path`."""
    db = load_database(path)
    lines = [f"# The bus: {db.version}", "",
             "<!-- generated from can_dbc/lkfmu.dbc by `lkfmu dbc --doc` (harness/can/interface_doc.py): "
             "edit the DBC, not this file -->", "", _network_comment(path), "", "## Nodes", ""]
    for node in db.nodes:
        rules = [f"{name} = {_number(attribute(db, node, name))} ({what})" for name, what in NODE_RULES
                 if name in node.dbc.attributes]
        lines += [f"**{node.name}.** {node.comment}", ""] + ([f"Rules: {'; '.join(rules)}.", ""] if rules else [])
    lines += ["## Messages", "",
              "| ID | message | sender | receivers | cycle | timeout | required | E2E, data ID | SecOC data ID |",
              "|---|---|---|---|---|---|---|---|---|"]
    lines += [_message_row(db, message) for message in sorted(db.messages, key=lambda m: m.frame_id)]
    lines += [""]
    for message in sorted(db.messages, key=lambda m: m.frame_id):
        lines += [f"### 0x{message.frame_id:03X} {message.name}", "", message.comment, "",
                  "| signal | bits (start\\|length) | unit | scale | range | meaning |", "|---|---|---|---|---|---|"]
        lines += [_signal_row(signal) for signal in sorted(message.signals, key=lambda s: s.start)] + [""]
    return "\n".join(lines) + "\n" + USAGE


def _network_comment(path) -> str:
    """The DBC's network comment (CM_ "..."), which cantools does not keep."""
    with open(path) as file:
        text = file.read()
    start = text.index('\nCM_ "') + len('\nCM_ "')
    return text[start:text.index('";', start)]
