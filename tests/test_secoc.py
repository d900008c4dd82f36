"""SecOC authentication of the commands: the MAC against NIST's AES-CMAC, key files, and the
actuator against forged, replayed and takeover frames (with valid CRCs and counters)."""

import can
import pytest
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from e2e_reference import crc8_h2f
from harness.can.actuator import FALLBACK, ActuatorLimits, ActuatorNode
from harness.can.codec import FrameCodec
from harness.can.faults import FaultInjector, parse_fault
from harness.can.secoc import SecOcKeyError, SecOcReceiver, SecOcSender, load_key

CODEC = FrameCodec()
KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")  # RFC 4493's example key
FREE = ActuatorLimits(max_steering_rate=1e6, max_braking_rate=1e6)
CYCLE = 0.01


def _cmac(data: bytes) -> bytes:
    cmac = CMAC(algorithms.AES(KEY))
    cmac.update(data)
    return cmac.finalize()


def test_the_cmac_meets_rfc_4493():
    assert _cmac(b"").hex() == "bb1d6929e95937287fa37d129b756746"
    assert _cmac(bytes.fromhex("6bc1bee22e409f96e93d7e117393172a")).hex() == "070a16b46b4d4144f79bdd9dd04a287c"


def test_a_secured_frame_carries_the_truncated_freshness_and_cmac_and_a_crc_over_them():
    sender = SecOcSender(KEY, CODEC)
    for freshness in range(1, 300):
        frame = CODEC.encode("SteeringCommand", {"SteeringAngle": -0.0123, "SteerRequest": 1}, freshness, sender)
        data = bytes(frame.data)
        authentic = data[:4] + bytes(4)  # Checksum, FreshnessValue, Authenticator zeroed
        authentic = bytes([0]) + authentic[1:]
        expected = _cmac((272).to_bytes(2, "big") + authentic + freshness.to_bytes(8, "big"))[:3]
        assert data[4] == freshness % 256
        assert int.from_bytes(data[5:8], "little") == int.from_bytes(expected, "big")
        counter = data[1] & 0x0F
        assert data[0] == crc8_h2f(data[1:] + bytes([(CODEC.e2e["SteeringCommand"].data_id + counter) & 0xFF]))


def test_without_secoc_the_frames_leave_the_secoc_fields_zero():
    data = bytes(CODEC.encode("BrakeCommand", {"BrakingRatio": 0.5, "BrakeRequest": 1}, 3).data)
    assert data[4:] == bytes(4) and CODEC.decode(can.Message(arbitration_id=0x111, data=data,
                                                             is_extended_id=False)).checksum_ok


@pytest.mark.parametrize("content", [KEY.hex().encode(), KEY.hex().upper().encode() + b"\n",
                                     b" ".join(KEY.hex()[i:i + 8].encode() for i in range(0, 32, 8)), KEY])
def test_key_files_in_hex_or_raw(tmp_path, content):
    path = tmp_path / "key"
    path.write_bytes(content)
    assert load_key(path) == KEY


@pytest.mark.parametrize("content, words", [
    (None, "cannot be read"), (b"", "the file has 0 bytes"), (b"2b7e1516", "the file has 8 bytes"),
    (b"2b7e151628aed2a6abf7158809cf4f3", "16 raw bytes or 32 hex digits"),
    (b"2b7e151628aed2a6abf7158809cf4f3z\n", "character 32 is not a hex digit"),
    (KEY + b"\x00", "the file has 17 bytes"),
])
def test_bad_key_files_name_the_file_and_the_problem(tmp_path, content, words):
    path = tmp_path / "secoc.key"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(SecOcKeyError, match=words) as error:
        load_key(path)
    assert str(path) in str(error.value) and "2b7e1516" not in str(error.value)


def _secured_run(actuator, sender, frames, attack, start_counter=0):
    """The valid sender's frames every 10 ms, each followed by the attacker's frames: (the
    steering and braking applied at every ms, the number of attack frames)."""
    applied, attacks = [], 0
    for k in range(frames):
        t = k * CYCLE
        steer = CODEC.encode("SteeringCommand", {"SteeringAngle": 0.03, "SteerRequest": 1}, start_counter + k, sender)
        brake = CODEC.encode("BrakeCommand", {"BrakingRatio": -0.1, "BrakeRequest": 1}, start_counter + k, sender)
        for frame in (steer, brake):
            assert actuator.receive(frame, t), k
        for frame in attack(k, steer):
            assert not actuator.receive(frame, t + 0.0005), k
            attacks += 1
        applied += [value for ms in range(10) for value in actuator.command(t + ms * 0.001, 0.001)]
    return applied, attacks


def _forged(steer: can.Message, counter_step: int, freshness_step: int, mac: int) -> can.Message:
    """The attacker's best frame without the key: its command, a valid CRC, the counter and the
    freshness value it wants, a guessed MAC."""
    data = bytearray(CODEC.encode("SteeringCommand", {"SteeringAngle": 0.059, "SteerRequest": 1},
                                  (steer.data[1] & 0x0F) + counter_step).data)
    data[4] = (steer.data[4] + freshness_step) % 256
    data[5:8] = mac.to_bytes(3, "little")
    return CODEC.with_crc("SteeringCommand", bytes(data))


@pytest.mark.parametrize("attack, reason", [
    (lambda k, steer: [_forged(steer, 1, 1, 0)], "bad_mac"),  # next counter and freshness
    (lambda k, steer: [_forged(steer, 1, 1, int.from_bytes(steer.data[5:8], "little"))], "bad_mac"),
    (lambda k, steer: [_forged(steer, 8 + k % 3, 9 + k % 3, 0x5A5A5A) for _ in range(3)], "bad_mac"),  # resync
    (lambda k, steer: [steer], "replayed"),  # the frame again at once
])
def test_forged_and_replayed_frames_never_steer_and_the_sender_keeps_control(attack, reason):
    actuator = ActuatorNode(CODEC, FREE, secoc=SecOcReceiver(KEY, CODEC))
    applied, attacks = _secured_run(actuator, SecOcSender(KEY, CODEC), 40, attack)
    assert attacks >= 40 and actuator.report.rejected[reason] == attacks
    assert sum(actuator.report.rejected.values()) == attacks and actuator.report.accepted == 80
    assert actuator.report.fallbacks == 0 and applied == pytest.approx([0.03, -0.1] * 400)


def test_without_secoc_the_same_forgery_takes_the_channel_over():
    """E2E protects against faults only: the frames that SecOC stops are accepted without it."""
    actuator = ActuatorNode(CODEC, FREE)
    steer = CODEC.encode("SteeringCommand", {"SteeringAngle": 0.03, "SteerRequest": 1}, 0)
    assert actuator.receive(steer, 0.0)
    for k in range(3):  # three forged frames in a new sequence: followed (the resync rule)
        actuator.receive(_forged(steer, 8 + k, 0, 0), 0.001 * (k + 1))
    assert actuator.channels["SteeringCommand"].value == pytest.approx(0.059)


def test_replays_of_older_frames_are_rejected():
    sender, receiver = SecOcSender(KEY, CODEC), SecOcReceiver(KEY, CODEC)
    actuator = ActuatorNode(CODEC, FREE, secoc=receiver)
    recorded = [CODEC.encode("BrakeCommand", {"BrakingRatio": -0.1 * (k % 5), "BrakeRequest": 1}, k, sender)
                for k in range(400)]
    for k, frame in enumerate(recorded):
        assert actuator.receive(frame, k * CYCLE)
    for age in (1, 2, 16, 255, 256, 300, 399):  # same counter nibble at 16: only the MAC tells
        assert not actuator.receive(recorded[-1 - age], 4.0)
    assert actuator.report.rejected["replayed"] == 4 and actuator.report.rejected["bad_mac"] == 3


def test_lost_frames_do_not_break_the_freshness_and_a_bit_flip_is_a_checksum_fault():
    sender = SecOcSender(KEY, CODEC)
    actuator = ActuatorNode(CODEC, FREE, secoc=SecOcReceiver(KEY, CODEC))
    frames = [CODEC.encode("SteeringCommand", {"SteeringAngle": 0.01, "SteerRequest": 1}, k, sender)
              for k in range(260)]
    assert actuator.receive(frames[0], 0.0)
    flipped = bytearray(frames[1].data)
    flipped[6] ^= 0x10  # in the MAC
    assert not actuator.receive(can.Message(arbitration_id=0x110, data=flipped, is_extended_id=False), 0.01)
    assert actuator.receive(frames[2], 0.02)  # one lost: counter step 2, freshness + 2
    assert actuator.report.rejected["bad_checksum"] == 1 and actuator.report.lost_frames == 1
    # 250 frames lost (freshness + 251; the E2E counter step is out of range until it resyncs)
    for k, frame in enumerate(frames[253:256]):
        actuator.receive(frame, 0.03 + k * CYCLE)
    assert actuator.report.rejected["wrong_sequence"] == 2 and actuator.report.accepted == 3
    assert actuator.report.rejected["bad_mac"] == 0


def test_the_forge_fault_takes_over_without_secoc_and_is_rejected_with_it():
    for secoc, expected in ((None, 0.06), (SecOcReceiver(KEY, CODEC), 0.03)):
        sender = SecOcSender(KEY, CODEC) if secoc else None
        injector = FaultInjector([parse_fault("forge:start=0.1,message=SteeringCommand", CODEC)], CODEC)
        actuator = ActuatorNode(CODEC, FREE, secoc=secoc)
        for k in range(30):
            t = k * CYCLE
            steer = CODEC.encode("SteeringCommand", {"SteeringAngle": 0.03, "SteerRequest": 1}, k, sender)
            for frame in injector.apply("SteeringCommand", steer, t):
                actuator.receive(frame, t)
            actuator.receive(CODEC.encode("BrakeCommand", {"BrakingRatio": 0.0, "BrakeRequest": 1}, k, sender), t)
        assert injector.injected["forge"] == 20
        assert actuator.command(0.3, 0.001)[0] == pytest.approx(expected)
        if secoc:
            assert actuator.report.rejected["bad_mac"] == 20 and actuator.state != FALLBACK
        else:  # the forger's frames carry the counters: the real sender's are now repeats
            assert actuator.report.rejected["repeated_counter"] == 19
