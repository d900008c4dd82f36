"""Frame fuzzing: random IDs, lengths, payloads and counters on each message, fed to the
actuator and to the controller's feedback reader. Checked against an independent
re-implementation of the acceptance rules (E2E CRC, DBC ranges, magnitude, counter), and with
SecOC by requiring that every applied command is one the real sender sent, never twice.
A fixed budget: derandomized, a set number of examples."""

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from e2e_reference import crc8_h2f
from harness.can.actuator import REASONS, ActuatorLimits, ActuatorNode
from harness.can.codec import FrameCodec
from harness.can.nodes import ControllerNode
from harness.can.secoc import SecOcReceiver, SecOcSender

CODEC = FrameCodec()
KEY = bytes(range(16))
LIMITS = ActuatorLimits()
BUDGET = settings(derandomize=True, max_examples=150, deadline=None, database=None)
# from docs/bus.md: ID, E2E data ID, signal scale, DBC range, the actuator's limit
COMMANDS = {0x110: ("SteeringCommand", 0x10, 1e-5, 0.06, LIMITS.max_steering),
            0x111: ("BrakeCommand", 0x30, 5e-5, 0.99, LIMITS.max_braking)}
FEEDBACK = {0x300: 0x50, 0x301: 0x70, 0x302: 0x90}
KNOWN_IDS = [0x110, 0x111, 0x200, 0x201, 0x300, 0x301, 0x302]
TRIED = {"actuator": 0, "actuator_secoc": 0, "feedback": 0}  # frames fed, for the closing figures


def _valid_crc(data: bytearray, e2e_id: int) -> bytes:
    data[0] = crc8_h2f(bytes(data[1:]) + bytes([(e2e_id + (data[1] & 0x0F)) & 0xFF]))
    return bytes(data)


class ReferenceActuator:
    """The acceptance rules of the README, written again from the frame's bytes."""

    def __init__(self):
        self.state = {identifier: {"last": None, "candidate": None, "run": 0} for identifier in COMMANDS}

    def verdict(self, frame: can.Message) -> str:
        """"accepted", "ignored" or the rejection reason; updates the sequence state."""
        if (frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame or frame.is_fd
                or frame.arbitration_id not in COMMANDS):
            return "ignored"
        _, e2e_id, scale, dbc_range, limit = COMMANDS[frame.arbitration_id]
        data = bytes(frame.data)
        if len(data) != 8:
            return "bad_length"
        counter = data[1] & 0x0F
        if data[0] != crc8_h2f(data[1:] + bytes([(e2e_id + counter) & 0xFF])):
            return "bad_checksum"
        value = int.from_bytes(data[2:4], "little", signed=True) * scale
        if abs(value) > dbc_range + scale / 2:  # the range's ends decode a rounding beyond it
            return "out_of_range"
        if abs(value) > limit + 1e-9:
            return "magnitude"
        state = self.state[frame.arbitration_id]
        if state["last"] is not None:
            step = (counter - state["last"]) % 16
            if step == 0:
                return "repeated_counter"
            if step > LIMITS.max_counter_delta:
                in_row = state["candidate"] is not None and (counter - state["candidate"]) % 16 == 1
                state["run"] = state["run"] + 1 if in_row else 1
                state["candidate"] = counter
                if state["run"] < LIMITS.resync_frames:
                    return "wrong_sequence"
        state.update(last=counter, candidate=None, run=0)
        return "accepted"


def _frame(identifier, data, extended=False, remote=False, fd=False) -> can.Message:
    return can.Message(arbitration_id=identifier, data=b"" if remote else data, is_extended_id=extended,
                       is_remote_frame=remote, is_fd=fd, dlc=len(data) if not remote else 8)


random_frames = st.builds(
    _frame, st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x7FF)), st.binary(min_size=0, max_size=12),
    st.booleans() | st.just(False), st.just(False) | st.booleans(), st.just(False) | st.booleans())
# an attacker who knows E2E: any payload and counter, a valid CRC
with_valid_crc = st.builds(
    lambda identifier, body: _frame(identifier, _valid_crc(bytearray(b"\0" + body), COMMANDS[identifier][1])),
    st.sampled_from(list(COMMANDS)), st.binary(min_size=7, max_size=7))
# values the real sender might send, some beyond the magnitude limit
sender_values = st.tuples(st.sampled_from(["SteeringCommand", "BrakeCommand"]), st.floats(-0.2, 0.2),
                          st.floats(-1.0, 1.0))
actions = st.lists(st.one_of(
    st.tuples(st.just("send"), sender_values),
    st.tuples(st.just("random"), random_frames),
    st.tuples(st.just("forge"), with_valid_crc),
    st.tuples(st.just("replay"), st.integers(0, 40)),
    st.tuples(st.just("flip"), st.integers(0, 63)),
    st.tuples(st.just("truncate"), st.integers(0, 7)),
    st.tuples(st.just("tick"), st.integers(1, 40)),
), min_size=20, max_size=80)


def _play(actions, actuator, secoc=None):
    """Feed the actions' frames to the actuator; yields (frame, accepted, reason, t, genuine)."""
    counters = {"SteeringCommand": 0, "BrakeCommand": 0}
    sent: list[can.Message] = []
    t = 0.0
    for kind, arg in actions:
        if kind == "tick":
            t += arg * 1e-3
            actuator.command(t, 1e-3)
            continue
        genuine = False
        if kind == "send":
            name, steer, brake = arg
            signals = ({"SteeringAngle": steer, "SteerRequest": 1} if name == "SteeringCommand"
                       else {"BrakingRatio": brake, "BrakeRequest": 1})
            frame = CODEC.encode(name, signals, counters[name], secoc)
            counters[name] += 1
            sent.append(frame)
            genuine = True
        elif kind in ("random", "forge"):
            frame = arg
        elif not sent:
            continue
        elif kind == "replay":
            frame = sent[-1 - arg % len(sent)]
        elif kind == "flip":
            data = bytearray(sent[-1].data)
            data[arg // 8] ^= 1 << arg % 8
            frame = _frame(sent[-1].arbitration_id, bytes(data))
        else:
            frame = _frame(sent[-1].arbitration_id, bytes(sent[-1].data[:arg]))
        before = dict(actuator.report.rejected)
        accepted = actuator.receive(frame, t)
        reasons = [r for r in REASONS if actuator.report.rejected[r] != before[r]]
        yield frame, accepted, reasons, genuine


@BUDGET
@given(actions)
def test_the_actuator_applies_exactly_the_frames_the_rules_accept(actions):
    actuator, reference = ActuatorNode(CODEC), ReferenceActuator()
    fed = 0
    for frame, accepted, reasons, _ in _play(actions, actuator):
        fed += 1
        expected = reference.verdict(frame)
        got = "accepted" if accepted else (reasons[0] if reasons else "ignored")
        assert got == expected, (frame, got, expected)
        assert len(reasons) <= 1 and not (accepted and reasons)
        if accepted:
            name, _, scale, _, _ = COMMANDS[frame.arbitration_id]
            raw = int.from_bytes(bytes(frame.data[2:4]), "little", signed=True)
            requested = frame.data[1] & 0x10  # bit 12: SteerRequest / BrakeRequest
            assert actuator.channels[name].value == pytest.approx(raw * scale if requested else 0.0, abs=1e-12)
    report = actuator.report
    assert report.accepted + report.ignored + sum(report.rejected.values()) == fed
    TRIED["actuator"] += fed


@BUDGET
@given(actions)
def test_with_secoc_every_applied_command_is_one_the_sender_sent_once(actions):
    actuator = ActuatorNode(CODEC, secoc=SecOcReceiver(KEY, CODEC))
    sender = SecOcSender(KEY, CODEC)
    applied, fed = set(), 0
    for frame, accepted, reasons, genuine in _play(actions, actuator, sender):
        fed += 1
        if accepted:
            key = (frame.arbitration_id, bytes(frame.data))
            assert genuine and key not in applied, frame
            applied.add(key)
        if genuine and not accepted:  # the sender's own frame lost only to its rules, never to an attacker
            assert reasons and reasons[0] in ("magnitude", "wrong_sequence"), (frame, reasons)
    report = actuator.report
    assert report.accepted == len(applied)
    assert report.accepted + report.ignored + sum(report.rejected.values()) == fed
    TRIED["actuator_secoc"] += fed


feedback_frames = st.lists(st.one_of(
    random_frames,
    st.builds(lambda identifier, body: _frame(identifier, _valid_crc(bytearray(b"\0" + body), FEEDBACK[identifier])),
              st.sampled_from(list(FEEDBACK)), st.binary(min_size=7, max_size=7)),
), min_size=20, max_size=80)


def _reference_state(frame: can.Message) -> dict:
    """The state a valid feedback frame carries, from its bytes (the DBC's layout)."""
    data = bytes(frame.data)
    field = lambda lo, hi, signed: int.from_bytes(data[lo:hi], "little", signed=signed)  # noqa: E731
    if frame.arbitration_id == 0x300:
        return {"vx": field(2, 4, False) * 0.001, "vy": field(4, 6, True) * 0.0005, "r": field(6, 8, True) * 5e-5}
    if frame.arbitration_id == 0x301:
        return {"X": field(2, 5, True) * 0.001, "Y": field(5, 8, True) * 0.001}
    return {"psi": field(2, 4, True) * 1e-4}


def _valid_feedback(frame: can.Message) -> bool:
    data = bytes(frame.data)
    return (not (frame.is_extended_id or frame.is_remote_frame or frame.is_error_frame or frame.is_fd)
            and frame.arbitration_id in FEEDBACK and len(data) == 8
            and data[0] == crc8_h2f(data[1:] + bytes([(FEEDBACK[frame.arbitration_id] + (data[1] & 0x0F)) & 0xFF])))


@BUDGET
@given(feedback_frames)
def test_the_feedback_reader_takes_exactly_the_valid_feedback_frames(frames):
    node = ControllerNode(None, CODEC)
    taken = 0
    for frame in frames:
        before = dict(node.state)
        valid = _valid_feedback(frame)
        assert node.receive(frame) == valid
        assert node.state == pytest.approx({**before, **_reference_state(frame)} if valid else before, abs=1e-9)
        taken += valid
    assert taken + node.ignored + sum(node.feedback_rejected.values()) == len(frames)
    TRIED["feedback"] += len(frames)
