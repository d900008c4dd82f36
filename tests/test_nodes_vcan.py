"""The ECU and the plant as two processes on SocketCAN (vcan0) in a virtme-ng guest, while
candump records the bus and cansend injects frames. As in tests/test_socketcan.py, the guest boots
Debian's kernel under qemu (no KVM here), where Python runs 20-100 times slower than on the host
(the kernels are numba's, compiled on the host: tests/kernel_cache.py), so the scenarios are short
and the clock slowed (TIME_SCALE wall seconds per simulated second). The guest boot of
tests/conftest.py's vcan_guest (shared with tests/test_socketcan.py) runs everything below, one
node script after the other (tests/test_nodes.py's node_script, as on the host route).

Checked: table4 completes close to the in-process run; candump's capture of that run equals what
the two nodes logged (each sent its frames, and received every other frame on the bus, in bus
order); a command with a bad CRC and a forged one beyond the actuator's limit are rejected by the
plant, a replayed (stale-counter) feedback frame by the ECU, each counted; the plant's frame log
replays with canplayer (its timestamps compressed 20 times: the guest ran at TIME_SCALE); the MPC
(mpc_table4) completes close to its in-process run at its fixed period; killing the ECU makes the
actuator fall back within its stale time with the vehicle in the domain, killing the plant makes
the ECU drop its request within its timeout. The two killed pairs run at once, each on a bus of
its own (vcan1, vcan2): their paced minute is the guest's, not its CPU's.
"""

import math
from collections import Counter
from pathlib import Path

import pytest

from conftest import vcan_part, vcan_part_folder
from harness.can.codec import FrameCodec
from test_nodes import (CYCLE, ECU_LATENESS, MPC, PLANT_LATENESS, check_close_to_in_process, check_ecu_killed,
                        check_mpc_close_to_in_process, check_plant_killed, evaluation, frames, keys, lateness,
                        node_script, since_joined)

STOP_TIME = 0.3  # s of table4
TIME_SCALE = 150.0
CODEC = FrameCodec()


def _cansend_text(message) -> str:
    return f"{message.arbitration_id:03X}#{bytes(message.data).hex().upper()}"


def injected_frames():
    """A steering command with its CRC spoilt and a forged one (valid E2E, raw 0.2 rad: beyond the
    DBC's range, the actuator's 0.06 rad limit; the encoder would saturate it)."""
    good = CODEC.encode("SteeringCommand", {"SteeringAngle": 0.01, "SteerRequest": 1}, 3)
    bad = bytearray(good.data)
    bad[0] ^= 0xFF
    raw = bytearray(CODEC.encode("SteeringCommand", {"SteeringAngle": 0.0, "SteerRequest": 1}, 7).data)
    raw[2:4] = (20000).to_bytes(2, "little", signed=True)
    forged = CODEC.with_crc("SteeringCommand", bytes(raw))
    return [f"{good.arbitration_id:03X}#{bytes(bad).hex().upper()}", _cansend_text(forged)]


def _injection(out: Path) -> str:
    bad_crc, forged = injected_frames()
    return f"""wait_for "plant: listening" {out}/run.out $RUN
sleep 2
cansend vcan0 {bad_crc}
cansend vcan0 {forged}
STALE=$(candump -n 1 -L vcan0,300:7FF | cut -d' ' -f3)
cansend vcan0 $STALE
echo $STALE > {out}/stale.txt
"""


@vcan_part("nodes")
def _node_commands(out: Path, fmus: Path, python: str) -> str:
    """The node scripts on vcan0 under candump, the injection while table4 runs, the replay."""
    setup = f"candump -L vcan0 > {out}/capture.log &\nDUMP=$!\nsleep 0.3\n"
    replay = f"""sleep 0.3
kill $DUMP
candump -L vcan0 > {out}/replayed.log &
DUMP=$!
sleep 0.3
awk '{{ t = substr($1, 2, length($1) - 2); printf "(%.6f) %s %s\\n", t / 20, $2, $3 }}' {out}/run/plant/frames.log \\
    > {out}/plant_fast.log   # the log 20 times faster (it ran at TIME_SCALE): frames and order kept
canplayer -I {out}/plant_fast.log
sleep 0.3
kill $DUMP
"""
    return node_script(out, fmus, "socketcan:vcan0", STOP_TIME, TIME_SCALE, python=python, setup=setup,
                       run_extra=_injection(out), after_run=replay, also=str(MPC),
                       options="--no-recording",  # rerun's import is slow there
                       kill_buses=("socketcan:vcan1", "socketcan:vcan2"))  # the two killed pairs at once


@pytest.fixture(scope="module")
def guest_run(vcan_guest):
    out = vcan_part_folder(vcan_guest, "nodes")
    assert (out / "run.status").read_text().strip() == "0", (out / "run.out").read_text()[-2000:]
    return out


def _without(sequence: list, removed: list) -> list:
    """`sequence` with one occurrence of each of `removed` taken out, order kept."""
    left = Counter(removed)
    out = []
    for item in sequence:
        if left[item]:
            left[item] -= 1
        else:
            out.append(item)
    return out


def test_two_processes_on_vcan0_complete_table4_close_to_the_in_process_run(guest_run):
    # the ECU under emulation decides late by about a sample (table4 at 0.3 s: dt up
    # to 6 ms), so the speed, which Algorithm 1 trims with the braking ratio sample by sample,
    # drifts further than on the host
    check_close_to_in_process(guest_run / "run", STOP_TIME, speed_tolerance=0.3)


def test_candump_capture_equals_the_union_of_both_nodes_logs(guest_run):
    capture = keys(frames(guest_run / "capture.log"))
    ecu, plant = guest_run / "run" / "ecu" / "frames.log", guest_run / "run" / "plant" / "frames.log"
    ecu_sent, plant_sent = keys(frames(ecu, rx=False)), keys(frames(plant, rx=False))
    stale = guest_run.joinpath("stale.txt").read_text().strip()
    injected = [(int(text.split("#")[0], 16), bytes.fromhex(text.split("#")[1]))
                for text in injected_frames() + [stale]]
    assert Counter(capture) == Counter(ecu_sent + plant_sent + injected)
    # a node stops at its scenario's end; the other may send a cycle's frames more (the plant's: 3
    # feedback, ActuatorStatus, a lane set), and a cycle more for every cycle either was late by
    lag = max(lateness(evaluation(guest_run / "run" / "ecu" / "evaluation.json")["ecu"], *ECU_LATENESS),
              lateness(evaluation(guest_run / "run" / "plant" / "evaluation.json")["plant"], *PLANT_LATENESS))
    after = 7 * (1 + math.ceil(lag / CYCLE - 1e-9))
    for log, sent in ((ecu, ecu_sent), (plant, plant_sent)):  # everything else, in bus order,
        received, others = keys(frames(log, rx=True)), _without(capture, sent)  # until the node stopped
        others = since_joined(received, others)  # from when it joined the bus
        assert received == others[:len(received)] and len(others) - len(received) <= after, lag
    assert len(ecu_sent) > 50 and len(plant_sent) > 50


def test_injected_frames_are_rejected_by_the_node_they_target_and_counted(guest_run):
    import json

    plant = json.loads((guest_run / "run" / "plant" / "evaluation.json").read_text())["can"]
    assert plant["rejected"]["bad_checksum"] == 1 and plant["rejected"]["out_of_range"] == 1
    ecu = json.loads((guest_run / "run" / "ecu" / "evaluation.json").read_text())["ecu"]
    assert ecu["feedback_rejected"]["repeated_counter"] + ecu["feedback_rejected"]["wrong_sequence"] == 1
    assert sum(ecu["feedback_rejected"].values()) == 1 and ecu["request_drops"]["bad_frames"] == 0
    assert "rejected a VehicleMotion frame" in (guest_run / "run" / "ecu" / "events.log").read_text()


def test_the_plant_log_replays_with_canplayer(guest_run):
    assert keys(frames(guest_run / "replayed.log")) == keys(frames(guest_run / "run" / "plant" / "frames.log"))


def test_the_mpc_as_the_ecu_completes_on_vcan0_close_to_the_in_process_run(guest_run):
    check_mpc_close_to_in_process(guest_run / "also", STOP_TIME)


def test_killing_the_ecu_makes_the_actuator_fall_back_within_its_stale_time(guest_run):
    check_ecu_killed(guest_run / "kill_ecu", TIME_SCALE)


def test_killing_the_plant_makes_the_ecu_drop_its_request_within_its_timeout(guest_run):
    check_plant_killed(guest_run / "kill_plant", TIME_SCALE)
