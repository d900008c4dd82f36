"""The DBC, E2E protection, the actuator's rules and the fault modes."""

import math

import can
import cantools
import pytest
from cantools.autosar.end_to_end import (check_profile2_crc, check_profile5_crc, compute_profile2_crc,
                                         compute_profile5_crc)
from hypothesis import given, settings
from hypothesis import strategies as st

from e2e_reference import crc8_h2f, crc16_ccitt
from harness.can.actuator import ACTIVE, FALLBACK, UNARMED, ActuatorLimits, ActuatorNode
from harness.can.codec import PROTECTION_SIGNALS, DbcLayoutError, FrameCodec, SignalNamesError, load_database
from harness.can.secoc import SecOcSender
from harness.can.faults import FaultInjector, FaultSpecError, parse_fault
from lkfmu.scenario import resolve_scenario

CODEC = FrameCodec()
CYCLE = 0.01


def test_reference_crcs_meet_the_autosar_check_values():
    assert crc8_h2f(b"123456789") == 0xDF
    assert crc16_ccitt(b"123456789") == 0x29B1


def test_dbc_loads_strict_with_cycle_times_comments_and_e2e():
    db = load_database()
    assert {m.name for m in db.messages} == {"SteeringCommand", "BrakeCommand", "ActuatorStatus", "ControllerStatus",
                                              "ControllerRisk", "VehicleMotion", "VehiclePose", "VehicleYaw",
                                              "LaneGeometry", "LanePreview", "ObstacleAhead", "DetourAhead",
                                              "ObstacleExtent", "CurvatureNear", "CurvatureFar"}
    for message in db.messages:
        assert message.cycle_time == (50 if message.senders == ["Camera"] else 10) and message.comment
        assert all(signal.comment for signal in message.signals)
        assert CODEC.e2e[message.name] is not None
        assert {"Counter", "Checksum"} <= {s.name for s in message.signals}
    data_ids = [CODEC.e2e[m.name].data_id for m in db.messages]
    assert len(set(data_ids)) == len(data_ids)


def test_the_command_ranges_are_the_actuators_limits_and_the_papers_bounds():
    """Table 2 (delta within +/-0.06 rad) and Sec. II-C (|beta| <= 1 - 0.01): the DBC's ranges,
    the actuator's default limits and the controller's default bounds are one."""
    config = resolve_scenario("table4").controller
    steering = CODEC.message("SteeringCommand").get_signal_by_name("SteeringAngle")
    braking = CODEC.message("BrakeCommand").get_signal_by_name("BrakingRatio")
    limits = ActuatorLimits()
    assert (steering.minimum, steering.maximum) == (-0.06, 0.06) == tuple(config.delta_bounds)
    assert (braking.minimum, braking.maximum) == (-0.99, 0.99) == tuple(config.beta_bounds)
    assert limits.max_steering == steering.maximum and limits.max_braking == braking.maximum
    assert steering.scale <= 1e-4 * (config.delta_bounds[1] - config.delta_bounds[0])
    assert braking.scale <= 1e-4 * (config.beta_bounds[1] - config.beta_bounds[0])


def _payload_signals(message):
    return [s for s in message.signals if s.name not in ("Counter", *PROTECTION_SIGNALS)]


@pytest.mark.parametrize("name", [m.name for m in load_database().messages])
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_encode_decode_round_trip_over_the_range(name, data):
    message = CODEC.message(name)
    values = {s.name: data.draw(st.floats(s.minimum, s.maximum, allow_nan=False)) for s in _payload_signals(message)}
    counter = data.draw(st.integers(0, 1000))
    frame = CODEC.encode(name, values, counter)
    decoded = CODEC.decode(frame)
    assert decoded.name == name and decoded.checksum_ok
    assert decoded.counter == counter % (16 if CODEC.e2e[name].profile == "P02" else 256)
    for signal in _payload_signals(message):
        assert abs(decoded.signals[signal.name] - values[signal.name]) <= signal.scale / 2 + 1e-12


@pytest.mark.parametrize("name", ["SteeringCommand", "ControllerStatus", "VehicleMotion"])
def test_checksums_match_the_reference_crcs(name):
    e2e = CODEC.e2e[name]
    values = {s.name: (s.minimum + s.maximum) / 3 for s in _payload_signals(CODEC.message(name))}
    for counter in (0, 1, 7, 15, 16, 255):
        data = bytes(CODEC.encode(name, values, counter).data)
        if e2e.profile == "P02":
            assert data[1] & 0x0F == counter % 16
            assert data[0] == crc8_h2f(data[1:] + bytes([e2e.data_id_for(counter % 16)]))
        else:
            assert data[2] == counter % 256
            crc = crc16_ccitt(data[2:] + bytes([e2e.data_id & 0xFF, e2e.data_id >> 8]))
            assert data[0] | data[1] << 8 == crc


REFERENCE = load_database()  # cantools' own, apart from the codec's


def _reference_e2e(message) -> tuple[str, int]:
    """(profile, data ID) from the DBC attributes (E2EProfile "P02" or "P05"; P02's data ID list
    E2EDataIDList is E2EDataID + counter, checked in test_the_dbc_alone_gives_cantools_our_crcs)."""
    return message.dbc.attributes["E2EProfile"].value, message.dbc.attributes["E2EDataID"].value


def _reference_frame(name: str, signals: dict, counter: int, sender=None) -> bytes:
    """The frame built with cantools alone: each value clamped to its DBC range, the message
    encoded strictly with the counter and the protection signals 0, SecOC, then cantools' CRC."""
    message = REFERENCE.get_message_by_name(name)
    profile, data_id = _reference_e2e(message)
    values = {}
    for key, value in signals.items():
        signal = message.get_signal_by_name(key)
        values[key] = min(max(float(value), signal.minimum), signal.maximum)
    values["Counter"] = counter % (16 if profile == "P02" else 256)
    values.update({s.name: 0 for s in message.signals if s.name in PROTECTION_SIGNALS})
    payload = message.encode(values, strict=True)
    if sender is not None:
        payload = sender.secure(name, payload)
    payload = bytearray(payload)
    if profile == "P02":
        payload[0] = compute_profile2_crc(bytes(payload), (data_id + (payload[1] & 0x0F)) & 0xFF)
    else:
        payload[0:2] = compute_profile5_crc(bytes(payload), data_id).to_bytes(2, "little")
    return bytes(payload)


def _reference_decoded(frame: can.Message):
    """What the codec makes of a frame, from cantools alone: None for a frame of none of the DBC's
    messages, else (name, signals with their types, counter, CRC verdict)."""
    if frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame or frame.is_fd:
        return None
    try:
        message = REFERENCE.get_message_by_frame_id(frame.arbitration_id)
    except KeyError:
        return None
    if len(frame.data) != message.length:
        return message.name, [], None, False
    signals = message.decode(bytes(frame.data), decode_choices=False)
    profile, data_id = _reference_e2e(message)
    if profile == "P02":
        ok = check_profile2_crc(bytes(frame.data), (data_id + signals["Counter"]) & 0xFF)
    else:
        ok = check_profile5_crc(bytes(frame.data), data_id)
    return message.name, [(k, type(v), v) for k, v in signals.items()], signals["Counter"], ok


def _as_reference(decoded):
    if decoded is None:
        return None
    typed = [(k, type(v), v) for k, v in decoded.signals.items()]
    return decoded.name, typed, decoded.counter, decoded.checksum_ok


def _any_value(signal):
    """Values in and far beyond the signal's range, its edges, infinities, ints and booleans."""
    span = signal.maximum - signal.minimum
    return st.one_of(st.floats(signal.minimum - span, signal.maximum + span),
                     st.sampled_from([signal.minimum, signal.maximum, math.inf, -math.inf, -1e300, 1e300,
                                      signal.minimum + signal.scale / 2, signal.maximum - signal.scale / 2]),
                     st.integers(-10**6, 10**6), st.booleans())


@pytest.mark.parametrize("name", [m.name for m in load_database().messages])
@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(data=st.data())
def test_frames_are_cantools_bytes_and_decode_to_cantools_values(name, data):
    """Byte for byte the frame cantools makes (saturated values, any counter, SecOC on the
    messages it secures), decoded to cantools' values and types."""
    message = CODEC.message(name)
    values = {s.name: data.draw(_any_value(s), label=s.name) for s in _payload_signals(message)}
    counter = data.draw(st.integers(-1000, 10**6), label="counter")
    secured = name in ("SteeringCommand", "BrakeCommand") and data.draw(st.booleans(), label="secoc")
    key = bytes(range(16))
    sender, reference_sender = (SecOcSender(key, CODEC), SecOcSender(key, CODEC)) if secured else (None, None)
    frame = CODEC.encode(name, values, counter, sender)
    assert bytes(frame.data) == _reference_frame(name, values, counter, reference_sender)
    assert frame.arbitration_id == message.frame_id and not frame.is_extended_id and frame.dlc == 8
    assert _as_reference(CODEC.decode(frame)) == _reference_decoded(frame)


def _hostile_frame(draw):
    identifier = draw(st.one_of(st.sampled_from([m.frame_id for m in REFERENCE.messages]),
                                st.integers(0, 0x7FF), st.integers(0x800, 0x1FFFFFFF)))
    data = bytearray(draw(st.binary(min_size=0, max_size=9)))
    message = next((m for m in REFERENCE.messages if m.frame_id == identifier), None)
    if message is not None and len(data) == 8 and draw(st.booleans()):  # a valid CRC
        profile, data_id = _reference_e2e(message)
        if profile == "P02":
            data[0] = compute_profile2_crc(bytes(data), (data_id + (data[1] & 0x0F)) & 0xFF)
        else:
            data[0:2] = compute_profile5_crc(bytes(data), data_id).to_bytes(2, "little")
    flag = draw(st.sampled_from([None, None, None, "is_extended_id", "is_remote_frame", "is_error_frame", "is_fd"]))
    flags = {"is_extended_id": False} | ({flag: True} if flag else {})
    return can.Message(arbitration_id=identifier, data=data, **flags)


@settings(max_examples=1500, deadline=None, derandomize=True, database=None)
@given(data=st.data())
def test_hostile_frames_get_the_verdicts_of_cantools(data):
    frame = _hostile_frame(data.draw)
    assert _as_reference(CODEC.decode(frame)) == _reference_decoded(frame)


def test_a_nan_is_refused_naming_the_signal():
    with pytest.raises(ValueError, match="SteeringAngle"):
        CODEC.encode("SteeringCommand", {"SteeringAngle": math.nan, "SteerRequest": 1}, 0)
    with pytest.raises(ValueError):  # as cantools refuses it
        _reference_frame("SteeringCommand", {"SteeringAngle": math.nan, "SteerRequest": 1}, 0)
    with pytest.raises(ValueError, match="BrakeRequest = 'yes'"):
        CODEC.encode("BrakeCommand", {"BrakingRatio": 0.1, "BrakeRequest": "yes"}, 0)


@pytest.mark.parametrize("signals, words", [
    ({"SteeringAngle": 0.1, "SteerRequest": 1, "SteeringRate": 2}, "SteeringCommand: no signal SteeringRate in the DBC"),
    ({"SteeringAngle": 0.1}, "SteeringCommand: signal SteerRequest missing"),
    ({"SteerAngle": 0.1, "SteerRequest": 1}, "no signal SteerAngle in the DBC; signal SteeringAngle missing"),
])
def test_wrong_signal_names_are_named(signals, words):
    with pytest.raises(SignalNamesError, match=words):
        CODEC.encode("SteeringCommand", signals, 0)


def test_counter_and_protection_signals_given_are_the_codecs_own():
    given = {"SteeringAngle": 0.1, "SteerRequest": 1, "Counter": 9, "Checksum": 3, "Authenticator": 5}
    assert bytes(CODEC.encode("SteeringCommand", given, 2).data) == _reference_frame(
        "SteeringCommand", {"SteeringAngle": 0.1, "SteerRequest": 1}, 2)
    with pytest.raises(TypeError, match="SteeringCommand: the E2E counter must be an integer, got 2.5"):
        CODEC.encode("SteeringCommand", {"SteeringAngle": 0.1, "SteerRequest": 1}, 2.5)


def test_a_payload_of_another_length_gets_no_crc():
    with pytest.raises(ValueError, match="ControllerStatus: a payload of 3 bytes; the DBC's frame has 8"):
        CODEC.with_crc("ControllerStatus", bytes(3))


DBC_HEADER = """VERSION ""
BS_:
BU_: A
BA_DEF_ BO_ "E2EProfile" ENUM "None","P02","P05";
BA_DEF_ BO_ "E2EDataID" INT 0 65535;
"""


@pytest.mark.parametrize("message, words", [
    (' SG_ Value : 23|16@0- (1,0) [-10|10] "" A', "signal Value: only Intel"),
    (' SG_ Value : 16|8@1+ (1,0) [0|300] "" A', r"signal Value: the range \[0, 300\] is raw 0..300, beyond the 8-bit"),
    (' SG_ Value : 16|8@1- (0.1,0) [-13|12.7] "" A', r"signal Value: the range \[-13, 12.7\] is raw -130..127, beyond the 8-bit raw range -128..127"),
])
def test_a_dbc_the_codec_cannot_pack_is_refused_naming_the_signal(message, words):
    text = (DBC_HEADER + 'BO_ 16 Frame: 8 A\n SG_ Checksum : 0|8@1+ (1,0) [0|255] "" A\n'
            ' SG_ Counter : 8|4@1+ (1,0) [0|15] "" A\n' + message + '\nBA_ "E2EProfile" BO_ 16 1;\nBA_ "E2EDataID" BO_ 16 7;\n')
    with pytest.raises(DbcLayoutError, match=f"DBC message Frame {words}"):
        FrameCodec(cantools.database.load_string(text, database_format="dbc"))


def test_a_dbc_message_without_e2e_is_refused():
    text = DBC_HEADER + 'BO_ 16 Plain: 8 A\n SG_ Value : 0|8@1+ (1,0) [0|255] "" A\nBA_ "E2EProfile" BO_ 16 0;\nBA_ "E2EDataID" BO_ 16 7;\n'
    with pytest.raises(DbcLayoutError, match="DBC message Plain: needs an E2EProfile .P02 or P05. and a Counter"):
        FrameCodec(cantools.database.load_string(text, database_format="dbc"))


def test_encoding_saturates_to_the_dbc_range():
    decoded = CODEC.decode(CODEC.encode("ControllerRisk", {"TimeToLaneCrossing": 1e9, "TimeToCollision": 3.0,
                                                           "ObstacleClearance": -50.0}, 0))
    assert decoded.signals["TimeToLaneCrossing"] == pytest.approx(655.35)
    assert decoded.signals["ObstacleClearance"] == pytest.approx(-6.4)


def _steer(value, counter):
    return CODEC.encode("SteeringCommand", {"SteeringAngle": value, "SteerRequest": 1}, counter)


def _brake(value, counter):
    return CODEC.encode("BrakeCommand", {"BrakingRatio": value, "BrakeRequest": 1}, counter)


FREE = ActuatorLimits(max_steering_rate=1e6, max_braking_rate=1e6)


def _primed(limits=FREE):
    actuator = ActuatorNode(CODEC, limits)
    actuator.receive(_steer(0.02, 0), 0.0)
    actuator.receive(_brake(-0.1, 0), 0.0)
    actuator.command(0.0, 0.001)
    return actuator


def _raw_steer(raw: int, counter: int, name: str = "SteeringCommand") -> can.Message:
    """A command frame with a raw value (e.g. beyond the DBC range), its request bit set and a valid
    E2E CRC (the encoder would saturate the value)."""
    payload = bytearray(8)
    payload[1] = counter % 16 | 0x10
    payload[2:4] = raw.to_bytes(2, "little", signed=True)
    payload[0] = crc8_h2f(bytes(payload[1:]) + bytes([CODEC.e2e[name].data_id_for(counter % 16)]))
    return can.Message(arbitration_id=CODEC.message(name).frame_id, data=payload, is_extended_id=False)


BLOCKED_STEER = 25000  # raw: 0.25 rad, beyond the DBC's 0.06 rad


@pytest.mark.parametrize("frame, reason", [
    (can.Message(arbitration_id=0x110, data=bytes(6), is_extended_id=False), "bad_length"),
    (can.Message(arbitration_id=0x110, data=bytes(_steer(0.05, 1).data[:7]) + b"\x01", is_extended_id=False),
     "bad_checksum"),
    (_steer(0.05, 0), "repeated_counter"),
    (_steer(0.05, 5), "wrong_sequence"),
    (_raw_steer(6001, 1), "out_of_range"),  # 0.06001 rad: beyond the DBC's (the actuator's) 0.06
    (_steer(0.055, 1), "magnitude"),  # beyond a rig's tighter 0.05 rad
])
def test_every_rejection_is_counted_and_never_applied(frame, reason):
    actuator = _primed(ActuatorLimits(max_steering=0.05, max_steering_rate=1e6, max_braking_rate=1e6))
    actuator.receive(frame, 0.001)
    assert actuator.report.rejected[reason] == 1
    assert sum(actuator.report.rejected.values()) == 1
    assert actuator.command(0.001, 0.001)[0] == pytest.approx(0.02)


def test_frames_not_for_the_actuator_are_ignored_and_counted():
    actuator = _primed()
    steer = _steer(0.05, 1)
    for frame in (CODEC.encode("VehicleYaw", {"YawAngle": 0.1}, 0),
                  can.Message(arbitration_id=0x7A1, data=bytes(8), is_extended_id=False),
                  can.Message(arbitration_id=0x110, data=steer.data, is_extended_id=True),
                  can.Message(arbitration_id=0x110, is_remote_frame=True, is_extended_id=False),
                  can.Message(arbitration_id=0x110, data=steer.data, is_fd=True, is_extended_id=False)):
        assert not actuator.receive(frame, 0.001)
    assert actuator.report.ignored == 5 and sum(actuator.report.rejected.values()) == 0
    assert actuator.command(0.001, 0.001)[0] == pytest.approx(0.02)


def test_one_lost_frame_is_accepted_and_a_new_sequence_is_followed_after_three():
    actuator = _primed()
    actuator.receive(_steer(0.03, 2), 0.01)  # counter 1 lost
    assert actuator.report.lost_frames == 1 and actuator.report.accepted == 3
    for k, counter in enumerate((9, 10, 11)):  # a jump: rejected until 3 in a row
        t = 0.02 + k * 0.01
        actuator.receive(_steer(0.04, counter), t)
        actuator.receive(_brake(-0.1, k + 1), t)
    assert actuator.report.rejected["wrong_sequence"] == 2
    assert actuator.command(0.045, 0.001)[0] == pytest.approx(0.04)


def test_a_command_whose_request_bit_is_clear_hands_back_control():
    actuator = _primed()
    released = CODEC.encode("SteeringCommand", {"SteeringAngle": 0.05, "SteerRequest": 0}, 1)
    assert actuator.receive(released, 0.01)  # valid: it keeps the channel alive, but applies nothing
    assert actuator.command(0.01, 0.001) == pytest.approx((0.0, -0.1))
    actuator.receive(_steer(0.05, 2), 0.02)
    assert actuator.command(0.02, 0.001) == pytest.approx((0.05, -0.1))
    assert actuator.state != FALLBACK and sum(actuator.report.rejected.values()) == 0


def test_rate_limits_slew_the_applied_command():
    limits = ActuatorLimits(max_steering_rate=1.0, max_braking_rate=2.0)
    actuator = ActuatorNode(CODEC, limits)
    actuator.receive(_steer(0.05, 0), 0.0)
    actuator.receive(_brake(-0.5, 0), 0.0)
    delta, beta = actuator.command(0.0, 0.01)
    assert delta == pytest.approx(0.01) and beta == pytest.approx(-0.02)


def test_the_actuator_holds_only_where_a_command_call_would_change_nothing():
    """`holds(t, h)` (a master may then skip `command`) agrees with what `command` does: not while
    the rate limit slews, not at the stale time's end, and before the first frame (unarmed, 0)."""
    limits = ActuatorLimits(max_steering_rate=10.0, max_braking_rate=100.0)
    actuator = ActuatorNode(CODEC, limits)
    assert actuator.holds(0.0, 0.001) and actuator.command(0.0, 0.001) == (0.0, 0.0)
    actuator.receive(_steer(0.035, 0), 0.0)
    actuator.receive(_brake(-0.1, 0), 0.0)
    assert not actuator.holds(0.0, 0.001)  # the first frame arms it
    t, calls = 0.0, 0
    while not actuator.holds(t, 0.001):  # 0.035 rad at 10 rad/s: 4 steps of 1 ms
        before = dict(actuator.applied)
        actuator.command(t, 0.001)
        assert actuator.applied != before
        t, calls = t + 0.001, calls + 1
    assert calls == 4 and actuator.applied == pytest.approx({"SteeringCommand": 0.035, "BrakeCommand": -0.1})
    stale = 3 * CYCLE  # no frame for 3 cycles from t = 0
    assert actuator.holds(stale, 0.001) and not actuator.holds(stale + 0.001, 0.001)
    applied = actuator.command(stale, 0.001)
    assert actuator.command(stale, 0.001) == applied and actuator.state == ACTIVE
    actuator.command(stale + 0.001, 0.001)
    assert actuator.state == FALLBACK and not actuator.holds(stale + 0.002, 0.001)  # slewing to the fallback


def test_stale_commands_fall_back_and_recover_after_five_valid_frames():
    limits = ActuatorLimits(max_steering_rate=1e6, max_braking_rate=1e6)
    actuator = ActuatorNode(CODEC, limits)
    t = 0.0
    for counter in range(5):  # normal operation at 10 ms
        actuator.receive(_steer(0.05, counter), t)
        actuator.receive(_brake(0.1, counter), t)
        assert actuator.command(t, CYCLE) == pytest.approx((0.05, 0.1))
        t += CYCLE
    last = t - CYCLE
    for k in range(1, 30):  # silence, but within 3 cycles of the last frame
        assert actuator.command(last + k * 0.001, 0.001) == pytest.approx((0.05, 0.1))
    t = last + 3 * CYCLE + 0.001
    assert actuator.command(t, 0.001) == pytest.approx((0.0, -0.2))  # stale: the fallback
    assert actuator.state == FALLBACK and actuator.report.fallbacks == 1
    for k, counter in enumerate(range(5, 10)):
        actuator.receive(_steer(0.03, counter), t)
        actuator.receive(_brake(0.05, counter), t)
        applied = actuator.command(t, CYCLE)
        if k < 4:
            assert applied == pytest.approx((0.0, -0.2)), k
        t += CYCLE
    assert applied == pytest.approx((0.03, 0.05)) and actuator.report.recoveries == 1


def _stream(faults, frames=12):
    """Steering frames every 10 ms through a fault injector into an actuator."""
    injector = FaultInjector([parse_fault(f, CODEC) for f in faults], CODEC)
    actuator = ActuatorNode(CODEC, FREE)
    delivered = []
    for k in range(frames):
        t = k * CYCLE
        sent = injector.apply("SteeringCommand", _steer(0.001 * k, k), t)
        for frame in sent + [frame for _, frame in injector.due(t)]:
            delivered.append((t, frame))
            actuator.receive(frame, t)
        actuator.receive(_brake(0.0, k), t)  # the brake channel stays fresh
    return injector, actuator, delivered


def test_drop_removes_frames():
    injector, actuator, delivered = _stream(["drop:start=0.035,end=0.045"])
    assert injector.injected["drop"] == 1 and len(delivered) == 11 and actuator.report.lost_frames == 1


def test_delay_delivers_later():
    injector, actuator, delivered = _stream(["delay:at=0.02,delay=0.025"])
    times = {CODEC.decode(frame).counter: t for t, frame in delivered}
    assert times[2] == pytest.approx(0.05) and len(delivered) == 12
    assert actuator.report.rejected["wrong_sequence"] == 1  # counter 2 arrives after 5


def test_corrupt_fails_the_checksum():
    injector, actuator, _ = _stream(["corrupt:at=0.05"])
    assert actuator.report.rejected["bad_checksum"] == 1 and injector.injected["corrupt"] == 1


def test_replay_is_a_stale_counter():
    _, actuator, delivered = _stream(["replay:at=0.05"])
    assert actuator.report.rejected["repeated_counter"] == 1
    assert [CODEC.decode(f).counter for _, f in delivered][5] == 4


def test_spoof_is_rejected_and_never_steers():
    injector, actuator, delivered = _stream(["spoof:at=0.05"])
    assert len(delivered) == 13 and actuator.report.rejected["wrong_sequence"] == 1
    assert actuator.command(0.11, 0.001)[0] == pytest.approx(0.011)


@pytest.mark.parametrize("text, words", [
    ("explode", "kind must be one of"), ("drop:rate=2", "rate must be"), ("drop:when=1", "unknown key"),
    ("drop:message=Nope", "no message 'Nope'"), ("spoof:message=VehicleYaw", "command frames only"),
    ("delay:delay=-1", "delay must be"), ("drop:rate", "key=value"),
])
def test_bad_fault_specifications_name_the_problem(text, words):
    with pytest.raises(FaultSpecError, match=words):
        parse_fault(text, CODEC)


def _genuine_with_intruder(actuator, frames, intruder, start=0.0, first_counter=0):
    """A valid sender's frames every 10 ms (both commands), each followed by the intruder's
    frames for that cycle; the command is read at every ms. Returns the steering applied."""
    applied = []
    for k in range(frames):
        t = start + k * CYCLE
        counter = first_counter + k
        actuator.receive(_steer(0.03, counter), t)
        actuator.receive(_brake(-0.1, counter), t)
        for frame in intruder(k, counter):
            actuator.receive(frame, t + 0.0005)
        for ms in range(10):
            applied.append(actuator.command(t + ms * 0.001, 0.001)[0])
    return applied


def test_blocked_frames_leave_the_counter_state_untouched():
    actuator = _primed()  # counter 0 accepted
    for raw in (BLOCKED_STEER, -BLOCKED_STEER):  # blocked, with the counters the valid sender needs next
        assert not actuator.receive(_raw_steer(raw, 1), 0.005)
        assert not actuator.receive(_raw_steer(raw, 2), 0.005)
    assert actuator.receive(_steer(0.03, 1), 0.01)  # a valid frame after blocked ones is accepted
    assert actuator.report.rejected["out_of_range"] == 4 and actuator.report.rejected["repeated_counter"] == 0
    assert actuator.command(0.01, 0.001)[0] == pytest.approx(0.03)


def test_35_blocked_frames_interleaved_do_not_lock_out_the_valid_sender():
    """The issue's case: 35 blocked 0.25 rad frames with counters continuing the valid sender's."""
    blocked = lambda k, counter: [_raw_steer(BLOCKED_STEER, counter + 1)] if k < 35 else []  # noqa: E731
    actuator = ActuatorNode(CODEC, FREE)
    applied = _genuine_with_intruder(actuator, 40, blocked)
    assert actuator.report.rejected["out_of_range"] == 35 and actuator.report.fallbacks == 0
    assert sum(actuator.report.rejected.values()) == 35 and actuator.report.accepted == 80
    assert applied == pytest.approx([0.03] * len(applied))


def test_after_a_fallback_the_valid_sender_recovers_through_blocked_frames():
    actuator = _primed()
    actuator.command(0.05, 0.001)  # 5 cycles of silence: fallback
    assert actuator.state == FALLBACK
    blocked = lambda k, counter: [_raw_steer(BLOCKED_STEER, counter + 1),  # noqa: E731
                                  _raw_steer(20000, counter + 1, "BrakeCommand")]  # beta 1.0
    applied = _genuine_with_intruder(actuator, 8, blocked, start=0.06, first_counter=1)
    assert actuator.report.recoveries == 1 and actuator.state != FALLBACK
    assert applied[:40] == pytest.approx([0.0] * 40)  # 4 valid frames of each: still in fallback
    assert applied[40:] == pytest.approx([0.03] * 40)  # the 5th ends it
    assert actuator.report.rejected["out_of_range"] == 16 and sum(actuator.report.rejected.values()) == 16


def test_the_actuator_is_unarmed_until_its_first_valid_command_then_falls_back_after_the_stale_time():
    actuator = ActuatorNode(CODEC, FREE)  # the plant starts at 0; no controller yet
    for t in (0.0, 0.03, 2.0):  # long past the stale time: no intervention, no fallback
        assert actuator.command(t, 0.001) == (0.0, 0.0) and actuator.state == UNARMED
    assert not actuator.receive(_raw_steer(BLOCKED_STEER, 0), 2.0)  # a rejected frame does not arm it
    assert actuator.command(2.001, 0.001) == (0.0, 0.0) and actuator.state == UNARMED
    actuator.receive(_steer(0.02, 1), 2.01)  # only steering arrives: armed, the brake's timer from here
    assert actuator.command(2.011, 0.001) == pytest.approx((0.02, 0.0)) and actuator.state == ACTIVE
    assert actuator.command(2.039, 0.001) == pytest.approx((0.02, 0.0))  # within 3 cycles: not stale
    assert actuator.command(2.041, 0.001) == pytest.approx((0.0, -0.2))  # no brake for 3 cycles
    assert actuator.state == FALLBACK and actuator.report.fallbacks == 1
