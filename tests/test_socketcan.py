"""A scenario on a real SocketCAN bus (vcan0) while candump records it, and while canplayer
puts foreign frames on it.

Where the host has vcan0, the test runs natively; elsewhere (this project's machines: the
kernel has no CAN) in the virtme-ng guest of tests/conftest.py's vcan_guest (one boot for all
SocketCAN tests), two runs of table4:
- clean: candump's capture is decoded with the DBC and compared with the harness's own frame
  log, frame by frame: IDs, payloads, counters, checksums and order;
- attacked, with --secoc-key: while it runs, canplayer puts on the bus 30 bad-CRC steering
  frames, a replay of the run's first steering frame (a stale counter and freshness value), three
  forged steering frames with valid CRCs and consecutive counters (a takeover attempt) and a frame
  of an ID for no node, 1 ms apart, from one process (35 cansend processes took longer under the
  guest's emulation than the run did, now and then). All are rejected or ignored, and counted, and the vehicle gets every command at
  the same instant as in the clean run (SecOC leaves the command signals as they are).
"""

import json
import textwrap
from pathlib import Path

import pytest

from conftest import vcan_part, vcan_part_folder
from harness.can.codec import COUNTER_MODULUS, FrameCodec

# s of table4: dozens of samples, hundreds of frames; long enough that the attacked run outlasts the
# attack, one canplayer process in the guest (35 cansend processes outlasted a run of 0.3 s, and
# now and then one of 0.6 s)
STOP_TIME = 0.6
BAD_CRC_FRAMES = 30
CODEC = FrameCodec()


def _logged(frame: str) -> str:
    """A frame `ID#DATA` as a line of candump's log, which canplayer replays."""
    return f"(0.000000) vcan0 {frame}"


def _bad_crc(k: int) -> str:
    data = bytearray(CODEC.encode("SteeringCommand", {"SteeringAngle": 0.05, "SteerRequest": 1}, k).data)
    data[0] ^= 0x5A
    return _logged(f"110#{data.hex().upper()}")


def _forged(counter: int) -> str:
    """A steering frame with a valid E2E CRC, no key: its authenticator is a guess (0)."""
    frame = CODEC.encode("SteeringCommand", {"SteeringAngle": 0.059, "SteerRequest": 1}, counter)
    return _logged(f"{frame.arbitration_id:03X}#{bytes(frame.data).hex().upper()}")


@vcan_part("socketcan")
def _run_commands(out: Path, fmus: Path, python: str) -> str:
    """Shell commands on vcan0: the clean run under candump, then the attacked run with canplayer
    while it runs (`alive` marks it still going after the last frame: not yet writing its end)."""
    run = (f"{python} -m harness.cli run table4 --can socketcan:vcan0 --stop-time {STOP_TIME} "
           f"--fmu-dir {fmus} --quiet --no-recording --out {out}")
    bad_crc = "\n".join(_bad_crc(k) for k in range(BAD_CRC_FRAMES))
    forged = "\n".join(_forged(counter) for counter in (7, 8, 9))
    return textwrap.dedent(f"""\
        set -e
        candump -L vcan0 > {out}/capture.log &
        DUMP=$!
        sleep 0.3
        {run}/run
        sleep 0.3
        kill $DUMP
        wait $DUMP || true
        """) + f"""printf '%s' 000102030405060708090a0b0c0d0e0f > {out}/key.hex
{run}/attacked --secoc-key {out}/key.hex &
RUN=$!
timeout 600 candump -L -n 1 vcan0,110:7FF > {out}/first_steering.log
cat > {out}/attack.log <<'FRAMES'
{bad_crc}
FRAMES
cat {out}/first_steering.log >> {out}/attack.log
cat >> {out}/attack.log <<'FRAMES'
{forged}
{_logged("7A1#0102030405060708")}
FRAMES
canplayer -t -I {out}/attack.log
if kill -0 $RUN && [ ! -e {out}/attacked/evaluation.json ]; then touch {out}/attacked/alive; fi
wait $RUN
"""


@pytest.fixture(scope="module")
def capture(vcan_guest):
    return vcan_part_folder(vcan_guest, "socketcan")


def _frames(path: Path) -> list[tuple[int, bytes]]:
    frames = []
    for line in path.read_text().splitlines():
        _, channel, body = line.split()[:3]
        assert channel == "vcan0"
        identifier, _, data = body.partition("#")
        frames.append((int(identifier, 16), bytes.fromhex(data)))
    return frames


def test_candump_sees_exactly_the_frames_the_harness_logged(capture):
    on_bus = _frames(capture / "capture.log")
    logged = _frames(capture / "run" / "frames.log")
    assert len(on_bus) > 100
    assert on_bus == logged  # IDs, payloads and order


def test_the_captured_frames_decode_with_valid_counters_and_checksums(capture):
    import can

    codec = FrameCodec()
    counters = {}
    for identifier, data in _frames(capture / "capture.log"):
        decoded = codec.decode(can.Message(arbitration_id=identifier, data=data, is_extended_id=False))
        assert decoded is not None and decoded.checksum_ok, hex(identifier)
        modulus = COUNTER_MODULUS[codec.e2e[decoded.name].profile]
        if decoded.name in counters:
            assert decoded.counter == (counters[decoded.name] + 1) % modulus, decoded.name
        counters[decoded.name] = decoded.counter
    assert {"SteeringCommand", "BrakeCommand", "ControllerStatus", "ControllerRisk"} <= set(counters)


def test_the_run_on_vcan0_completed_and_reports_the_bus(capture):
    evaluation = json.loads((capture / "run" / "evaluation.json").read_text())
    assert evaluation["status"] == "completed"
    assert evaluation["can"]["bus"] == "socketcan:vcan0"
    assert evaluation["can"]["frames"] == len(_frames(capture / "capture.log"))
    assert sum(evaluation["can"]["rejected"].values()) == 0


def _evaluation(capture: Path, run: str) -> dict:
    return json.loads((capture / run / "evaluation.json").read_text())


def test_foreign_frames_are_rejected_counted_and_delay_no_command(capture):
    assert (capture / "attacked" / "alive").exists(), "the run ended before canplayer did"
    evaluation = _evaluation(capture, "attacked")
    can = evaluation["can"]
    assert evaluation["status"] == "completed" and can["secoc"].startswith("SecOC profile 1")
    rejected = {k: v for k, v in can["rejected"].items() if v}
    assert rejected == {"bad_checksum": BAD_CRC_FRAMES, "replayed": 1, "bad_mac": 3}
    assert can["foreign_frames"]["actuator"] == BAD_CRC_FRAMES + 5 and can["fallbacks"] == 0
    assert can["frames"] == _evaluation(capture, "run")["can"]["frames"]
    # every plant step: the same applied command at the same time as in the clean run
    assert (capture / "attacked" / "timeseries.csv").read_text() == (capture / "run" / "timeseries.csv").read_text()
    events = (capture / "attacked" / "events.log").read_text()
    assert events.count("rejected a SteeringCommand frame: bad_mac") == 3
