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

## Steering from the lane set (`lkfmu ecu --lane-from bus`)

`lkfmu ecu SCENARIO --can INTERFACE:CHANNEL --lane-from bus` steers on the road the camera's lane
set describes, not on the scenario file's: the file gives the controller's settings only (its
kind, weights, vmax, bounds, the vehicle parameters its predictions use, the run's length). So a
rig whose camera model and path planner send the lane set drives our controller. `lkfmu plant`'s
camera sends it from the scenario's road (harness/can/camera.py).

**What the ECU needs.** All seven lane messages of one instant, one E2E counter: LaneGeometry,
LanePreview, ObstacleAhead, DetourAhead, ObstacleExtent, CurvatureNear, CurvatureFar, sent right
after a feedback set with the state of that set's instant (a complete lane set belongs to the
feedback set whose bus time is nearest its arrival). The pose feedback is then odometry only.

**The road it rebuilds** (lkfmu/lane_road.py), at each lane set, in the frame of the car at that
instant: the centre line from the closest point, 20 m behind to 120 m ahead, its direction the yaw
minus HeadingError, its curvature linear between the knots (0, 5, 10, 15, PreviewDistance, 30, 40,
60 m ahead, and the earlier lane sets' knots still on the stretch, at their stations: the knots
move on with the car, so together they sample the bend every 0.5 m at 10 m/s), constant beyond
and behind, integrated to cubic Hermite pieces 1 m long; the lane LaneWidth wide; the box of ObstacleAhead and ObstacleExtent, aligned with the line;
the detour of DetourAhead on it (eq. 15, along the line's normal). It is placed with the pose of
the lane set's feedback set (the foot point LateralOffset to the CoG's right), so a sample's pose
places the car in it by the motion since that instant alone. Its stations go on from lane set to
lane set (the new closest point's station on the previous road), so a controller's warm start
carries over; boxes and detours are kept while they lie on the rebuilt stretch (a box stands
still; ObstacleAhead reports only the nearest not yet passed, and a detour may go on past its
box). A detour with no box beside it is not followed (the scenario format has none).

**What it refuses.** A lane set whose signals are all within their ranges may still describe no
road; the ECU then rejects it whole, counts it under its reason in evaluation.json's
`lane_rejected` (beside the frame reasons), logs an event `lane set rejected (reason: why)`, and
goes on with the road it has (before its first road it waits, as without a lane set), for as
long as the lane frames' timeout (500 ms, 10 cycles): with no lane set that gave a road for that
long, it drops its request (stale_feedback, as when the frames stop) until one does. The reasons:
`no_lane_width` (LaneWidth 0); `detour_end_before_start` (DetourShape smooth or rough and
DetourEnd < DetourStart); `detour_zero_length` (DetourEnd = DetourStart); `detour_too_steep`
(|DetourAmplitude| over half of DetourEnd - DetourStart: eq. 15's bound); `box_beyond_bend_centre`
(the box's middle, (ObstacleLeft + ObstacleRight) / 2 beside the line, at or beyond the centre of
the line's bend there: kappa times that offset >= 1, with kappa the rebuilt line's curvature at
the box's middle). A box with ObstacleLength 0 or ObstacleLeft <= ObstacleRight is no box, and
DetourShape 3 no detour; neither is a rejection. Nor is a box whose near end is 120 m ahead or
more (beyond the rebuilt line: it is taken once a lane set reports it on the line), and of a
longer box the ECU keeps the part up to 120 m ahead.

**Its schedule and rules.** The first sample waits for the first lane set (EcuState
waiting_for_feedback, no commands, the actuator stays unarmed; no lane set within
`--feedback-wait` seconds ends the ECU with that error, none by the scenario's end with an
event). A sample due when a new lane set is waits for it as for its feedback set (up to one
feedback cycle), then decides from the previous one. At each new road the controller is made anew
on it with its warm start. The lane messages are feedback too: without a valid frame of one for
its GenMsgTimeoutTime (500 ms, 10 cycles) the ECU drops its request (stale_feedback, the event
names the message), as after 3 rejected lane frames in a row (bad_frames), and requests again
after 5 valid frames in a row of every message. The risk frames (ControllerStatus' warnings,
ControllerRisk) and the ECU's timeseries.csv are measured on the rebuilt road; the run
directory's geometry.json and run.rrd still draw the scenario file's road (records, not input).

**Within the bus's resolution.** The lane set rounds the offset to 0.5 mm, the heading error to
0.1 mrad, curvatures to 1e-6 1/m, the detour's stations to 1 cm, and comes every 50 ms;
tests/test_lane_from_bus.py checks the rebuilt road against the true one within what these steps
allow, and the lane-from-bus ECU against the scenario-file ECU in one closed loop (both ECUs'
cores, the same plant, no latency) with the tolerances of tests/test_nodes.py (0.02 m and rad,
0.05 m of clearance, each plus one plant step times the reference's largest rate; 0.1 m/s of
final speed). Measured over every shipped scenario's whole run (`PYTHONPATH=$PWD taskset -c 1
python benchmarks/lane_from_bus.py`, the largest difference of rms and maximum lateral deviation,
maximum heading error, least box clearance, final speed): within them on 24 of the 25; Algorithm
1's scenarios within 0.4 mm, 0.3 mrad, 0.7 mm of clearance and 2 mm/s; the MPC's within 1 mm on
ISO 3888, the tanh lane changes and Euro NCAP, 2.5 mm and 5 mm/s on table3_rough_mpc's rough
detour, 12 mm on curve_r80_30 (over each run's whole length, e.g. 10 s of iso3888_15).
curve_r80_26 is outside by 2 mm: its maximum deviation is 0.175 m against the scenario-file
ECU's 0.197 m, 22 mm apart (the bus ECU stays closer to the line). The cause, measured: the
track's natural spline rings at the bend's entry (curvature -0.0017 and 0.0142 1/m 0.5 m before
and after it, 0.0125 on the arc), which the scenario-file MPC follows at 26 m/s and the lane set's
knots, 1.3 m apart at that speed, do not resolve; given the curvature every metre of the 80 ahead
(a test's camera), the lane-from-bus ECU is within the tolerances there too.

**Changes in lkfmu 0.3.** Four new messages in the lane set, new IDs only (0x313-0x316; 0.2's
layouts unchanged, tests/data/lkfmu_0.2.dbc is checked decodable): DetourAhead, the path
planner's detour (the ideal line of eq. 15 is its choice, not something a camera sees, and both
controllers follow it); ObstacleExtent, the box's length, which ObstacleAhead lacked; CurvatureNear
and CurvatureFar, the curvature profile (with one preview point at 20 m a bend's entry was a ramp
20 m long, and the MPC at 26 m/s entered curve_r80_26 too fast and left the lane). The camera
measures a box's extents over its outline: on a bend a straight box's sides bow away from the line
between its corners (4.5 cm on table4's).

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
