"""The bus input: nodes drain what has arrived, foreign frames are counted and delay nothing;
a frame is logged whenever it is counted, even when a signal comes in between."""

import signal

import can
import pytest

from harness.can.actuator import ActuatorLimits
from harness.can.codec import FrameCodec
from harness.can.loop import CanLoop, CanOptions
from harness.can.network import CanNetwork, FrameLog

CODEC = FrameCodec()
OUTPUTS = {"delta": 0.0, "beta": -0.1, "dt": 0.013, "cost": 1.0, "solver_status": 0, "lane_departure_warning": 0,
           "collision_warning": 0, "tlc": 3.0, "ttc": 655.35, "obstacle_clearance": 1.0}


def _bad_crc(k: int) -> can.Message:
    data = bytearray(CODEC.encode("SteeringCommand", {"SteeringAngle": 0.05, "SteerRequest": 1}, k).data)
    data[0] ^= 0xFF
    return can.Message(arbitration_id=0x110, data=data, is_extended_id=False)


def _foreign(k: int) -> list[can.Message]:
    """What another node or cansend puts on the bus: bad-CRC commands, other IDs."""
    return [_bad_crc(k), can.Message(arbitration_id=0x3A0 + k % 5, data=bytes([k] * 8), is_extended_id=False)]


def _drive(channel: str, tmp_path, intrude: bool, state_over_can: bool = False):
    """Ten controller samples of 13 ms through CanLoop, read every ms; with `intrude`, a foreign
    node sends 30 bad-CRC commands and 30 other frames in the first 15 ms. Returns the applied
    commands and the report."""
    limits = ActuatorLimits(max_steering_rate=1e6, max_braking_rate=1e6)
    loop = CanLoop(CanOptions(bus=f"virtual:{channel}", limits=limits, state_over_can=state_over_can),
                   tmp_path, lambda t, level, text: None)
    intruder = can.Bus(interface="virtual", channel=channel)
    applied, step = [], 0
    try:
        for sample in range(10):
            t = sample * 0.013
            if state_over_can:
                loop.controller_state(t, [1.0, 2.0, 0.1, 5.0, 0.0, 0.0])
            loop.new_sample(t, {**OUTPUTS, "delta": 0.004 * sample - 0.02})
            for ms in range(13):
                if intrude and step < 15:
                    for k in range(2 * step, 2 * step + 2):
                        for frame in _foreign(k):
                            intruder.send(frame)
                applied.append(loop.command(t + ms * 0.001, 0.001))
                step += 1
        return applied, loop.report()
    finally:
        intruder.shutdown()
        loop.close()


@pytest.mark.parametrize("state_over_can", [False, True])
def test_foreign_frames_are_counted_and_delay_no_command(tmp_path, state_over_can):
    clean, clean_report = _drive("clean", tmp_path, False, state_over_can)
    busy, report = _drive("busy", tmp_path, True, state_over_can)
    assert busy == clean  # the same command at every ms
    assert clean_report["foreign_frames"] == {"controller": 0, "actuator": 0, "vehicle": 0}
    assert report["foreign_frames"] == {"controller": 60, "actuator": 60, "vehicle": 60}
    assert report["rejected"]["bad_checksum"] == 30 and report["accepted"] == clean_report["accepted"]
    assert report["ignored"]["actuator"] == clean_report["ignored"]["actuator"] + 30
    assert report["ignored"]["controller"] == clean_report["ignored"]["controller"] + 60
    assert report["fallbacks"] == 0 and report["frames"] == clean_report["frames"]


def test_a_frame_is_logged_whenever_it_is_counted_even_if_a_signal_comes_between(tmp_path, monkeypatch):
    # Ctrl-C as Python's default handler turns it into KeyboardInterrupt: a process started with
    # SIGINT ignored (a background job of a non-interactive shell, as some CI runners start
    # pytest) has no such handler, so the test installs it
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    network = CanNetwork("virtual:signals", CODEC, log=FrameLog(tmp_path, "signals"))
    frame = CODEC.encode("SteeringCommand", {"SteeringAngle": 0.01, "SteerRequest": 1}, 0)
    send = network.buses["controller"].send
    asc = network.log.writers[1]
    write_asc = asc.on_message_received

    def send_then_signal(message):
        send(message)
        signal.raise_signal(signal.SIGINT)  # Ctrl-C right after the frame reached the bus

    def signal_between_the_logs(message):
        signal.raise_signal(signal.SIGINT)  # after frames.log was written, before frames.asc
        write_asc(message)

    try:
        monkeypatch.setattr(network.buses["controller"], "send", send_then_signal)
        with pytest.raises(KeyboardInterrupt):
            network.transmit("controller", "SteeringCommand", frame, 0.0)
        monkeypatch.setattr(network.buses["controller"], "send", send)
        monkeypatch.setattr(asc, "on_message_received", signal_between_the_logs)
        with pytest.raises(KeyboardInterrupt):
            network.transmit("controller", "SteeringCommand", frame, 0.001)
        assert network.sent["controller"] == network.log.count == 2
        assert len(network.receive("actuator")) == 2
    finally:
        network.close()
        restored = signal.signal(signal.SIGINT, previous)
    assert restored is signal.default_int_handler  # transmit put back the handler it found
    assert len(list(can.LogReader(str(tmp_path / "frames.log")))) == 2
    assert len(list(can.LogReader(str(tmp_path / "frames.asc")))) == 2
