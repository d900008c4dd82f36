"""The bus as a contract (docs/bus.md): what a third party implements from the DBC alone.

cantools' own AUTOSAR functions reproduce our CRCs from the DBC's attributes; the rules the nodes
enforce are the DBC's attributes; lkfmu 0.1 frames decode as before; the camera's lane set is
the road's geometry; and, on udp_multicast in a network namespace of the test's own (as
tests/test_nodes.py), the reference nodes of examples/ (python-can, cantools and numpy only)
complete runs against `lkfmu plant` and `lkfmu ecu`, counting the bad frames injected by reason,
and an ECU started 2 s after the plant gets no fallback before its first frame.
"""

import json
import math
import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from cantools.autosar import check_profile2_crc, check_profile5_crc, compute_profile2_crc, compute_profile5_crc
from scipy.integrate import quad
from scipy.optimize import brentq

from conftest import require_tool
from harness.can.actuator import ActuatorLimits, acceleration_per_ratio
from harness.can.camera import NO_OBSTACLE, PREVIEW_DISTANCE, lane_signals
from harness.can.codec import PROTECTION_SIGNALS, FrameCodec, load_database
from harness.can.interface_doc import interface_document
from harness.can.feedback import FEEDBACK_TIMEOUT_CYCLES, MAX_BAD_FRAMES
from lkfmu.params import paper_parameters, static_parameters
from lkfmu.road import Box, Obstacle, Road, parabolic_line, straight_line
from lkfmu.scenario import resolve_scenario
from test_nodes import WAIT_FOR, frames

REPO = Path(__file__).parents[1]
sys.path.insert(0, str(REPO / "examples"))
from dbc_node import load  # noqa: E402  (the examples' DBC reader: cantools only)

UDP = "udp_multicast:239.74.163.2"
CODEC = FrameCodec()
DB = load(REPO / "can_dbc" / "lkfmu.dbc")
OLD_DBC = REPO / "tests" / "data" / "lkfmu_0.1.dbc"  # the DBC before the contract, for old logs
DBC_0_2 = REPO / "tests" / "data" / "lkfmu_0.2.dbc"  # the DBC before the lane set's detour and profile


def _payload_signals(message):
    return [s for s in message.signals if s.name not in ("Counter", *PROTECTION_SIGNALS)]


@pytest.mark.parametrize("name", [m.name for m in DB.messages])
def test_cantools_reproduces_our_crcs_from_the_dbc_alone(name):
    message = DB.get_message_by_name(name)
    rng = np.random.default_rng(7)
    for counter in range(40):
        values = {s.name: rng.uniform(s.minimum, s.maximum) for s in _payload_signals(message)}
        data = bytes(CODEC.encode(name, values, counter).data)
        if message.autosar.e2e.category == "P02":
            assert compute_profile2_crc(data, message) == data[0] and check_profile2_crc(data, message)
        else:
            assert compute_profile5_crc(data, message) == data[0] | data[1] << 8 and check_profile5_crc(data, message)
        spoilt = bytes([data[0], data[1], data[2] ^ 0x01]) + data[3:]
        assert not (check_profile2_crc if message.autosar.e2e.category == "P02" else check_profile5_crc)(spoilt, message)


def _attribute(owner, name):
    found = owner.dbc.attributes.get(name)
    return found.value if found is not None else DB.dbc.attribute_definitions[name].default_value


def test_the_dbc_states_the_rules_the_nodes_enforce():
    limits = ActuatorLimits()
    actuator, ecu = DB.get_node_by_name("Actuator"), DB.get_node_by_name("LKA_Controller")
    for name in ("SteeringCommand", "BrakeCommand"):
        message = DB.get_message_by_name(name)
        assert _attribute(message, "GenMsgTimeoutTime") == pytest.approx(limits.stale_cycles * message.cycle_time)
    for name in ("VehicleMotion", "VehiclePose", "VehicleYaw"):
        message = DB.get_message_by_name(name)
        assert _attribute(message, "GenMsgTimeoutTime") == FEEDBACK_TIMEOUT_CYCLES * message.cycle_time
    assert (_attribute(actuator, "E2EMaxDeltaCounter"), _attribute(actuator, "E2ESyncFrames"),
            _attribute(actuator, "RecoveryFrames")) == (limits.max_counter_delta, limits.resync_frames,
                                                        limits.recovery_frames)
    assert (_attribute(actuator, "MaxSteeringRate"), _attribute(actuator, "MaxBrakingRate"),
            _attribute(actuator, "FallbackBrakingRatio")) == (limits.max_steering_rate, limits.max_braking_rate,
                                                              limits.fallback_beta)
    assert (_attribute(ecu, "E2EMaxDeltaCounter"), _attribute(ecu, "RecoveryFrames"),
            _attribute(ecu, "MaxBadFrames")) == (limits.max_counter_delta, limits.recovery_frames, MAX_BAD_FRAMES)
    for message in DB.messages:  # every physical signal has its unit; flags and states their value table
        for signal in _payload_signals(message):
            assert signal.unit or signal.length <= 3 or signal.name in ("Cost",), (message.name, signal.name)
            assert signal.comment


def test_acceleration_per_ratio_is_eq_6_on_a_straight_road():
    """a_x = sum of beta mu F_z / m: the issue's 46.8 m/s^2 per unit with the paper's loads, g with the
    static ones (the loads sum to m g)."""
    assert acceleration_per_ratio(paper_parameters()) == pytest.approx(46.84, abs=0.01)
    assert acceleration_per_ratio(static_parameters()) == pytest.approx(9.81)
    assert -ActuatorLimits().fallback_beta * acceleration_per_ratio(paper_parameters()) == pytest.approx(9.37, abs=0.01)


def test_frames_of_lkfmu_0_1_decode_as_before():
    """IDs and layouts of 0.1 are kept: random frames of its messages decode to the same values with
    both DBCs, and its CRCs (data ID list E2EDataID + counter) pass 0.2's check."""
    old = cantools.database.load_file(str(OLD_DBC))
    rng = np.random.default_rng(3)
    for message in old.messages:
        new = DB.get_message_by_frame_id(message.frame_id)
        assert new.name == message.name
        for _ in range(50):
            data = bytearray(rng.integers(0, 256, 8, dtype=np.uint8).tobytes())
            data[7] &= 0x1F if message.name == "ControllerStatus" else 0xFF  # EcuState: bits 0.1 sent as 0
            before, after = message.decode(bytes(data), decode_choices=False), new.decode(bytes(data), decode_choices=False)
            assert {k: after[k] for k in before} == before
        values = {s.name: (s.minimum + s.maximum) / 4 for s in _payload_signals(message)}
        values.update({s.name: 0 for s in message.signals if s.name in PROTECTION_SIGNALS}, Counter=5)
        payload = bytearray(message.encode(values))
        data_id = message.dbc.attributes["E2EDataID"].value
        if old.dbc.attribute_definitions["E2EProfile"].choices[message.dbc.attributes["E2EProfile"].value] == "P02":
            payload[0] = compute_profile2_crc(bytes(payload), (data_id + 5) & 0xFF)
        else:
            payload[0:2] = compute_profile5_crc(bytes(payload), data_id).to_bytes(2, "little")
        assert CODEC.decode(can.Message(arbitration_id=message.frame_id, data=payload, is_extended_id=False)).checksum_ok


def test_frames_of_lkfmu_0_2_decode_as_before():
    """0.3 adds messages only: every 0.2 message keeps its ID, layout, E2E data IDs and ranges, so
    random frames of it decode to the same values and pass the same CRC checks with both DBCs."""
    old_codec = FrameCodec(load_database(DBC_0_2))
    rng = np.random.default_rng(5)
    for message in old_codec.db.messages:
        new = DB.get_message_by_frame_id(message.frame_id)
        assert new.name == message.name and CODEC.e2e[new.name] == old_codec.e2e[message.name]
        assert [(s.name, s.start, s.length, s.scale, s.minimum, s.maximum) for s in new.signals] == [
            (s.name, s.start, s.length, s.scale, s.minimum, s.maximum) for s in message.signals]
        for counter in range(16):
            values = {s.name: rng.uniform(s.minimum, s.maximum) for s in _payload_signals(message)}
            frame = old_codec.encode(message.name, values, counter)
            before, after = old_codec.decode(frame), CODEC.decode(frame)
            assert after.checksum_ok and after.signals == before.signals


def test_the_interface_document_is_the_dbcs(tmp_path):
    """docs/bus.md is what `lkfmu dbc --doc` makes of the DBC (regenerate it after editing the DBC)."""
    assert (REPO / "docs" / "bus.md").read_text() == interface_document()
    done = subprocess.run([sys.executable, "-m", "harness.cli", "dbc", "--doc", str(tmp_path / "bus.md")],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0 and (tmp_path / "bus.md").read_text() == interface_document(), done.stderr


def test_the_lane_set_on_a_straight_road_with_a_box():
    road = Road(straight_line(m=0.5, length=200.0), 3.6, (Obstacle(40.0, 50.0, 0.0, Box(45.0, -0.8, 4.0, 1.2)),))
    state = np.array([10.0, 0.9, 0.05, 10.0, 0.0, 0.0])
    signals, _ = lane_signals(road, state)
    assert signals["LaneGeometry"] == pytest.approx({"LateralOffset": 0.4, "HeadingError": 0.05, "Curvature": 0.0})
    assert signals["LanePreview"] == pytest.approx({"CurvaturePreview": 0.0, "PreviewDistance": PREVIEW_DISTANCE,
                                                    "LaneWidth": 3.6})
    assert signals["ObstacleAhead"] == pytest.approx({"ObstacleDistance": 45.0 - 2.0 - 10.0,
                                                      "ObstacleLeft": -0.8 + 0.6 - 0.5, "ObstacleRight": -0.8 - 0.6 - 0.5})
    passed, _ = lane_signals(road, np.array([60.0, 0.5, 0.0, 10.0, 0.0, 0.0]))
    assert passed["ObstacleAhead"]["ObstacleDistance"] == NO_OBSTACLE


def test_the_lane_set_on_a_parabola_is_its_geometry():
    """y = k x^2: curvature 2k / (1 + (2kx)^2)^1.5, the preview point 20 m further along the arc."""
    k = 0.005
    road = Road(parabolic_line(k, length=150.0))
    kappa = lambda x: 2 * k / (1 + (2 * k * x) ** 2) ** 1.5  # noqa: E731
    x0 = 10.0
    on_line = np.array([x0, k * x0 ** 2, math.atan(2 * k * x0), 10.0, 0.0, 0.0])
    signals, _ = lane_signals(road, on_line)
    x_preview = brentq(lambda x: quad(lambda v: math.hypot(1, 2 * k * v), x0, x)[0] - PREVIEW_DISTANCE, x0, x0 + 30)
    assert signals["LaneGeometry"]["LateralOffset"] == pytest.approx(0.0, abs=1e-9)
    assert signals["LaneGeometry"]["HeadingError"] == pytest.approx(0.0, abs=1e-9)
    assert signals["LaneGeometry"]["Curvature"] == pytest.approx(kappa(x0), rel=1e-9)
    assert signals["LanePreview"]["CurvaturePreview"] == pytest.approx(kappa(x_preview), rel=1e-6)


# --- the nodes on udp_multicast in a network namespace -------------------------------------------------

SCALE = 10.0  # wall seconds per simulated second: the machine is shared
LATE = 2.0  # wall s between the plant listening and the ECU's start
MPC_PROTOCOL = "tanh_lane_change_10"  # Falcone's double lane change (lkfmu/protocols.py), the MPC
LATE_SCENARIO = "straight_6"  # a straight road: the vehicle coasts in its lane while the actuator waits


def _frame_text(frame: can.Message) -> str:
    return f"{frame.arbitration_id:03X}#{bytes(frame.data).hex()}"


def _bad_crc(name: str, signals: dict, counter: int) -> str:
    data = bytearray(CODEC.encode(name, signals, counter).data)
    data[0] ^= 0x5A
    return f"{CODEC.message(name).frame_id:03X}#{data.hex()}"


def _out_of_range_steering(counter: int) -> str:
    data = bytearray(CODEC.encode("SteeringCommand", {"SteeringAngle": 0.0, "SteerRequest": 1}, counter).data)
    data[2:4] = (20000).to_bytes(2, "little", signed=True)  # 0.2 rad: beyond the DBC's 0.06
    return _frame_text(CODEC.with_crc("SteeringCommand", bytes(data)))


MOTION = {"LongitudinalVelocity": 10.0, "LateralVelocity": 0.0, "YawRate": 0.0}
STEER = {"SteeringAngle": 0.01, "SteerRequest": 1}
INJECT = {  # run: frames sent into it once both nodes run
    "tp_ecu": [_bad_crc("VehicleMotion", MOTION, 3), _bad_crc("SteeringCommand", STEER, 3)],
    "tp_plant": [_bad_crc("VehicleMotion", MOTION, 3), _out_of_range_steering(3)],
}


def _script(out: Path, fmus: Path) -> str:
    state = ",".join(repr(float(v)) for v in resolve_scenario("table4").initial_state)
    mpc_state = ",".join(repr(float(v)) for v in resolve_scenario(MPC_PROTOCOL).initial_state)
    inject = out / "inject.py"
    inject.write_text("import sys, can\nbus = can.Bus(interface='udp_multicast', channel=sys.argv[1], fd=False)\n"
                      "for text in sys.argv[2:]:\n    i, d = text.split('#')\n"
                      "    bus.send(can.Message(arbitration_id=int(i, 16), data=bytes.fromhex(d), is_extended_id=False))\n"
                      "bus.shutdown()\n")
    channel = UDP.split(":", 1)[1]
    common = f"--can {UDP} --time-scale {SCALE} --quiet"

    def pair(run: str, first: str, second: str, delay: float = 3.0) -> str:
        """`first` started, `second` once it listens; bad frames injected `delay` s later."""
        frames_in = " ".join(INJECT.get(run, []))
        return f"""mkdir -p {out}/{run}
{first} > {out}/{run}/first.out 2>&1 &
A=$!
wait_for listening {out}/{run}/first.out $A || exit 3
{second} > {out}/{run}/second.out 2>&1 &
B=$!
wait_for listening {out}/{run}/second.out $B || exit 4
sleep {delay}
{"python " + str(inject) + " " + channel + " " + frames_in if frames_in else ""}
wait $A; echo $? > {out}/{run}/first.status
wait $B; echo $? > {out}/{run}/second.status
"""
    lkfmu = f"{sys.executable} -m harness.cli"
    tp = f"{sys.executable} {REPO / 'examples'}"
    return f"""set -u
{WAIT_FOR}ip link set lo up
ip route add 224.0.0.0/4 dev lo
cd {REPO}
export PYTHONPATH={REPO}${{PYTHONPATH:+:$PYTHONPATH}}
mkdir -p {out}/late
{lkfmu} plant {LATE_SCENARIO} {common} --stop-time 15 --out {out}/late/plant --fmu-dir {fmus} > {out}/late/plant.out 2>&1 &
A=$!
wait_for listening {out}/late/plant.out $A || exit 3
sleep {LATE}
{lkfmu} ecu {LATE_SCENARIO} {common} --stop-time 1 --out {out}/late/ecu > {out}/late/ecu.out 2>&1
echo $? > {out}/late/ecu.status
sleep 1  # the plant runs on: its actuator falls back
kill -TERM $A
wait $A; echo $? > {out}/late/plant.status
{pair("tp_ecu", f"{tp}/third_party_ecu.py --can {UDP} --speed 9.5 --report {out}/tp_ecu/report.json",
      f"{lkfmu} plant table4 {common} --stop-time 2 --out {out}/tp_ecu/plant --fmu-dir {fmus}")}
{pair("tp_plant", f"{lkfmu} ecu table4 {common} --stop-time 2 --out {out}/tp_plant/ecu",
      f"{tp}/third_party_plant.py --can {UDP} --state {state} --stop-time 2.2 --time-scale {SCALE} "
      f"--report {out}/tp_plant/report.json")}
{pair("tp_plant_mpc", f"{lkfmu} ecu {MPC_PROTOCOL} {common} --stop-time 3 --out {out}/tp_plant_mpc/ecu",
      f"{tp}/third_party_plant.py --can {UDP} --state {mpc_state} --stop-time 3.2 --time-scale {SCALE} "
      f"--report {out}/tp_plant_mpc/report.json")}
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory, fmi2_fmus):
    require_tool("unshare", "a network namespace of the test's own for udp_multicast (util-linux)")
    require_tool("ip", "the namespace's loopback and multicast route (iproute2)")
    out = tmp_path_factory.mktemp("contract")
    script = out / "run.sh"
    script.write_text(_script(out, Path(fmi2_fmus["VehicleDynamics"]).parent))
    done = subprocess.run(["unshare", "-n", "sh", str(script)], capture_output=True, text=True, timeout=1500)
    assert done.returncode == 0, (done.stdout[-3000:], done.stderr[-3000:])
    return out


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def _decoded(path: Path, rx: bool, name: str) -> list:
    """(timestamp, signals) of a node's logged frames of one message."""
    out = []
    for frame in frames(path, rx=rx):
        decoded = CODEC.decode(frame)
        if decoded is not None and decoded.name == name:
            out.append((frame.timestamp, decoded.signals))
    return out


def test_an_ecu_started_after_the_plant_gets_no_fallback_before_its_first_frame(runs):
    late = runs / "late"
    assert (late / "ecu.status").read_text().strip() == "0" and (late / "plant.status").read_text().strip() == "130"
    log = late / "plant" / "frames.log"
    first_command = _decoded(log, True, "SteeringCommand")[0][0]
    states = _decoded(log, False, "ActuatorStatus")
    before = [s["ActuatorState"] for t, s in states if t < first_command]
    after = [s["ActuatorState"] for t, s in states if t > first_command + 0.1]
    assert len(before) > LATE / SCALE / 0.01 and set(before) == {0}  # unarmed all along (2 s wall = 40 cycles)
    assert after[0] == 1  # armed by the first command: active
    last_command = _decoded(log, True, "SteeringCommand")[-1][0]
    assert [s["ActuatorState"] for t, s in states if t > last_command + 0.1][-1] == 2  # the ECU stopped: fallback
    plant = _json(late / "plant" / "evaluation.json")
    assert plant["can"]["fallbacks"] >= 1 and plant["status"] == "interrupted"  # stopped by the test
    steps = np.genfromtxt(late / "plant" / "timeseries.csv", delimiter=",", names=True)
    origin = frames(log, rx=False)[0].timestamp
    unarmed = steps["time"] < (first_command - origin) / SCALE - 0.02
    assert unarmed.sum() > 100 and np.all(steps["delta"][unarmed] == 0) and np.all(steps["beta"][unarmed] == 0)
    # started into running feedback, the ECU reads the queued frames first: its first set may be
    # complete before its first status, but whatever it said before its first command was "waiting"
    ecu_log = late / "ecu" / "frames.log"
    first_sent = _decoded(ecu_log, False, "SteeringCommand")[0][0]
    assert {s["EcuState"] for t, s in _decoded(ecu_log, False, "ControllerStatus") if t < first_sent} <= {1}
    assert 2 in {s["EcuState"] for _, s in _decoded(ecu_log, False, "ControllerStatus")}


def test_an_ecu_started_before_the_plant_says_it_waits_and_sends_no_command_until_its_first_set(runs):
    ecu_log = runs / "tp_plant" / "ecu" / "frames.log"  # our ECU listened before the plant started
    first_sent = _decoded(ecu_log, False, "SteeringCommand")[0][0]
    first_feedback = _decoded(ecu_log, True, "VehicleMotion")[0][0]
    waiting = [s["EcuState"] for t, s in _decoded(ecu_log, False, "ControllerStatus") if t < first_sent]
    assert len(waiting) >= 2 and set(waiting) == {1}  # every cycle, until its first set
    assert first_sent > first_feedback
    assert {s["EcuState"] for _, s in _decoded(ecu_log, False, "ControllerStatus")} >= {1, 2}


def test_the_third_party_ecu_completes_table4_with_our_plant_counting_the_bad_frames(runs):
    run = runs / "tp_ecu"
    assert (run / "first.status").read_text().strip() == "0" and (run / "second.status").read_text().strip() == "0"
    report, plant = _json(run / "report.json"), _json(run / "plant" / "evaluation.json")
    assert report["rejected"] == {"bad_checksum": 1} and report["feedback_sets"] > 150
    # a loaded host may delay the commands past the actuator's 30 ms now and then: it recovers
    assert plant["status"] == "completed" and plant["can"]["fallbacks"] == plant["can"]["recoveries"]
    assert plant["can"]["rejected"]["bad_checksum"] == 1 and sum(plant["can"]["rejected"].values()) == 1
    assert plant["metrics"]["min_obstacle_clearance"] > 0 and plant["metrics"]["max_lateral_deviation"] < 1.75
    steps = np.genfromtxt(run / "plant" / "timeseries.csv", delimiter=",", names=True)
    assert np.all(np.abs(steps["lateral_deviation"][steps["time"] > 1.5]) < 0.4)  # from 1 m off at the start
    assert plant["metrics"]["final_speed"] == pytest.approx(9.5, abs=0.3)


@pytest.mark.parametrize("run, scenario, stop", [("tp_plant", "table4", 2.0), ("tp_plant_mpc", MPC_PROTOCOL, 3.0)])
def test_our_ecu_completes_with_the_third_party_plant_counting_the_bad_frames(runs, run, scenario, stop):
    run = runs / run
    assert (run / "first.status").read_text().strip() == "0" and (run / "second.status").read_text().strip() == "0"
    report, ecu = _json(run / "report.json"), _json(run / "ecu" / "evaluation.json")["ecu"]
    # (its actuator may fall back where a loaded host delays the commands; it does once our ECU ended)
    assert report["rejected"] == ({"out_of_range": 1} if run.name == "tp_plant" else {})
    assert ecu["feedback_rejected"]["bad_checksum"] == (1 if run.name == "tp_plant" else 0)
    assert ecu["samples"] > 20
    road = resolve_scenario(scenario).road
    x, y = report["final_state"][:2]
    _, offset, _ = road.ideal_line.project(x, y)
    assert abs(offset) < 0.5  # followed its line
    assert x > resolve_scenario(scenario).initial_state[0] + 0.8 * stop * resolve_scenario(scenario).initial_state[3]
