"""The ECU and the plant as two processes on one bus (`lkfmu run --nodes`, `lkfmu ecu`, `lkfmu
plant`), here on python-can's udp_multicast inside a network namespace of the test's own
(`unshare -n`, a multicast route on lo: no traffic leaves it), with numba, on a slowed clock
(TIME_SCALE wall seconds per simulated second: the machine is shared). The SocketCAN route in a
virtme-ng guest, tests/test_nodes_vcan.py, runs the same node script (node_script) and checks
(the check_* helpers) on vcan0, with candump, cansend and canplayer besides.

What is checked: table4 (Algorithm 1) and mpc_table4 (the MPC) complete with the in-process
run's evaluation within tolerances the bus explains; each node received exactly what the other
sent; an ECU fed the recorded plant frames (open loop) decides the same commands in the same
states; killing the ECU makes the actuator fall back within its stale time, killing the plant
makes the ECU drop its request within its timeout.
"""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import numpy as np
import pytest

from conftest import require_tool
from harness.can.actuator import ActuatorLimits
from harness.can.codec import FrameCodec
from harness.cosim import with_overrides
from harness.nodes.clock import NODE_NICENESS
from harness.nodes.ecu import FEEDBACK_TIMEOUT_CYCLES, replay
from harness.nodes.launcher import FEEDBACK_WAIT
from lkfmu.evaluation import evaluate
from lkfmu.fmu.build import build_fmus
from lkfmu.scenario import resolve_scenario
from lkfmu.simulation import run_closed_loop

REPO = Path(__file__).parents[1]
UDP = "udp_multicast:239.74.163.2"
MPC = REPO / "tests" / "data" / "mpc_table4.toml"  # table4's road and start, controller.kind "mpc"
STOP_TIME = 1.0  # s of table4
TIME_SCALE = 10.0
CODEC = FrameCodec()
CYCLE = CODEC.cycle_time("SteeringCommand")


WAIT_FOR = """wait_for() {  # until file $2 holds $1; fails at once if process $3 ends, after 300 s at most
    i=0
    until grep -q "$1" "$2" 2>/dev/null; do
        kill -0 "$3" 2>/dev/null || return 1
        i=$((i + 1)); [ $i -le 3000 ] || return 1
        sleep 0.1
    done
}
"""


def node_script(out: Path, fmus: Path, bus: str, stop: float, scale: float, python: str = sys.executable,
                setup: str = "", run_extra: str = "", after_run: str = "", kills: bool = True, also: str = "",
                options: str = "", also_scale: float | None = None, kill_buses: tuple[str, str] = ()) -> str:
    """Shell commands: `run --nodes` (with `run_extra` while it runs, `after_run` once it
    ended), then, with `kills`, an ECU killed (SIGTERM) and a plant killed (SIGKILL) half way
    through their runs, one pair after the other on `bus`, or at once on the two `kill_buses`
    (each pair on a bus of its own); `also`: a second scenario's `run --nodes` (into out/also),
    at time scale `also_scale` (default `scale`). `options` go to every run; a PYTHONPATH that
    `setup` exports is kept (after the repository)."""
    common = f"table4 --can {bus} --stop-time {stop} --time-scale {scale} --quiet {options}"
    half = stop * scale / 2
    paced = f"table4 --stop-time {stop} --time-scale {scale} --quiet {options}"
    ecu_bus, plant_bus = kill_buses or (bus, bus)
    ecu_killed, plant_killed = f"kill_ecu {out}/kill_ecu {ecu_bus}", f"kill_plant {out}/kill_plant {plant_bus}"
    pairs = f"{ecu_killed} &\nKILLED_ECU=$!\n{plant_killed}\nwait $KILLED_ECU\n" if kill_buses \
        else f"{ecu_killed}\n{plant_killed}\n"
    kill_runs = textwrap.dedent(f"""\
        pair() {{  # folder, bus
            mkdir -p $1
            $L ecu {paced} --can $2 --out $1/ecu --feedback-wait {FEEDBACK_WAIT} > $1/ecu.out 2>&1 &  # as run --nodes
            ECU=$!
            wait_for listening $1/ecu.out $ECU || return
            $L plant {paced} --can $2 --out $1/plant --fmu-dir {fmus} > $1/plant.out 2>&1 &
            PLANT=$!
            wait_for listening $1/plant.out $PLANT || return
            sleep {half}
        }}
        kill_ecu() {{
            pair $1 $2
            kill -TERM $ECU
            wait $ECU; echo $? > $1/ecu.status
            wait $PLANT; echo $? > $1/plant.status
        }}
        kill_plant() {{
            pair $1 $2
            kill -KILL $PLANT
            wait $PLANT; echo $? > $1/plant.status
            wait $ECU; echo $? > $1/ecu.status
        }}
        """) + pairs if kills else ""
    return f"""set -u
{WAIT_FOR}{setup}cd {REPO}
export PYTHONPATH={REPO}${{PYTHONPATH:+:$PYTHONPATH}}
L="{python} -m harness.cli"
$L run {common} --nodes --out {out}/run --fmu-dir {fmus} > {out}/run.out 2>&1 &
RUN=$!
{run_extra}wait $RUN; echo $? > {out}/run.status
{after_run}{kill_runs}""" + (f"""$L run {also} --can {bus} --stop-time {stop} --time-scale {also_scale or scale} --quiet {options} \
    --nodes --out {out}/also --fmu-dir {fmus} > {out}/also.out 2>&1; echo $? > {out}/also.status
""" if also else "")


# Put first on the nodes' PYTHONPATH (as sitecustomize): what a node's live loop imports and
# which compiled kernels it loads (numba's dispatchers compiling or loading from the cache) from
# its clock's start to its bus's close, and its niceness then, written at exit to
# $LKFMU_LIVE_PROBE/<node>-<run>.json.
LIVE_PROBE = """
import atexit, json, os, sys
from pathlib import Path
from harness.nodes import bus, clock
from kernel_cache import on_first_calls

start, close, before, found = clock.NodeClock.start, bus.NodeBus.close, set(), {}


def noted(kernel):
    if "imports" not in found:
        found["loads"].append(kernel.py_func.__qualname__)


def started(self, offset=0.0):
    before.update(sys.modules)
    found["niceness"], found["loads"] = os.nice(0), []
    # without numba imported a load imports it: an import; where numba moved its first-call path, no count
    if "numba.core.dispatcher" in sys.modules and not on_first_calls(noted):
        found["loads"] = "not counted: numba has no Dispatcher._compile_for_args"
    start(self, offset)


def closed(self):
    if before and "imports" not in found:
        found["imports"] = sorted(set(sys.modules) - before)
    close(self)


@atexit.register
def dump():
    if "imports" in found:
        run = Path(sys.argv[sys.argv.index("--out") + 1]).parent.name
        Path(os.environ["LKFMU_LIVE_PROBE"], f"{sys.argv[1]}-{run}.json").write_text(json.dumps(found))


clock.NodeClock.start, bus.NodeBus.close = started, closed
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    require_tool("unshare", "a network namespace of the test's own for udp_multicast (util-linux)")
    require_tool("ip", "the namespace's loopback and multicast route (iproute2)")
    out = tmp_path_factory.mktemp("nodes")
    build_fmus(out / "fmu")
    script = out / "run.sh"
    probe = out / "probe"
    probe.mkdir()
    (probe / "sitecustomize.py").write_text(LIVE_PROBE)
    setup = f"ip link set lo up\nip route add 224.0.0.0/4 dev lo\nexport LKFMU_LIVE_PROBE={probe} " \
            f"PYTHONPATH={probe}:{REPO / 'tests'}${{PYTHONPATH:+:$PYTHONPATH}}\n"  # the probe imports kernel_cache
    script.write_text(node_script(out, out / "fmu", UDP, STOP_TIME, TIME_SCALE, setup=setup, also=str(MPC)))
    done = subprocess.run(["unshare", "-n", "sh", str(script)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, (done.stdout[-3000:], done.stderr[-3000:])
    return out


def frames(path: Path, rx: bool | None = None) -> list:
    """The frames of a node's log (rx: only received, only sent, or both)."""
    return [f for f in can.LogReader(str(path)) if rx is None or f.is_rx == rx]


def keys(messages) -> list:
    return [(f.arbitration_id, bytes(f.data)) for f in messages]


def evaluation(path: Path) -> dict:
    return json.loads(path.read_text())


def check_close_to_in_process(run: Path, stop: float, scenario: str = "table4", speed_tolerance: float = 0.1) -> None:
    """The plant's evaluation against the in-process run. They differ because the ECU decides
    from feedback up to a cycle (10 ms) old and DBC-quantised, advanced to the sample instant by
    its model, and its command reaches the vehicle at the plant's next 1 ms step after it arrives
    (bus latency and computation), through the actuator's slew limits; the in-process loop
    applies the exact command at the exact instant.

    A busy host makes the ECU's commands late in bus time (a wall-clock stall over the time
    scale): a response that starts up to `lag` later differs from the reference by at most `lag`
    times the largest rate of the figure's column, which the tolerances add to their own (the
    final speed's too: a braking command late by `lag` changes it by at most that). `lag` is the
    ECU's largest command lateness, as it measured it, and one plant step."""
    result = run_closed_loop(with_overrides(resolve_scenario(scenario), stop_time=stop))
    plant = evaluation(run / "plant" / "evaluation.json")
    assert plant["status"] == "completed" and evaluation(run / "evaluation.json")["exit_status"] == {"ecu": 0,
                                                                                                     "plant": 0}
    ecu = evaluation(run / "ecu" / "evaluation.json")["ecu"]
    lateness = (ecu.get("command_lateness_ms") or {"max": 0.0})["max"] / 1e3
    check_close(plant, result, lateness + result.scenario.step, speed_tolerance)
    assert ecu["samples"] > 0.5 * evaluate(result)["metrics"]["samples"]


def check_close(plant: dict, result, lag: float, speed_tolerance: float = 0.1) -> None:
    """A plant's evaluation against the reference run `result` (check_close_to_in_process's
    tolerances: 0.02 m and rad, 0.05 m of clearance, `speed_tolerance` m/s, each widened by `lag`
    times the largest rate of its column in the reference); the paper's table alike, no fallback."""
    reference = evaluate(result)
    assert [r["success"] for r in plant["paper_table"]] == [r["success"] for r in reference["paper_table"]]

    def allowance(column: str) -> float:
        time, values = result.trace.column("time", "steps"), result.trace.column(column, "steps")
        with np.errstate(invalid="ignore"):  # an obstacle out of sight: its clearance is inf
            rates = np.abs(np.diff(values) / np.diff(time))
        return lag * float(rates[np.isfinite(rates)].max(initial=0.0))

    for key, tolerance in (("rms_lateral_deviation", 0.02 + allowance("lateral_deviation")),
                           ("max_lateral_deviation", 0.02 + allowance("lateral_deviation")),
                           ("max_heading_error", 0.02 + allowance("heading_error")),
                           ("min_obstacle_clearance", 0.05 + allowance("obstacle_clearance")),
                           ("final_speed", speed_tolerance + allowance("speed"))):
        assert plant["metrics"][key] == pytest.approx(reference["metrics"][key], abs=tolerance), (key, lag)
    assert plant["can"]["fallbacks"] == 0


def test_two_processes_complete_table4_close_to_the_in_process_run(runs):
    check_close_to_in_process(runs / "run", STOP_TIME)


def check_mpc_close_to_in_process(run: Path, stop: float, **tolerances) -> None:
    """The MPC as the ECU (mpc_table4): close to the in-process run, every sample at its fixed
    period on the feedback grid."""
    check_close_to_in_process(run, stop, str(MPC), **tolerances)
    samples = np.genfromtxt(run / "ecu" / "samples.csv", delimiter=",", names=True)
    assert np.allclose(np.diff(samples["time"]), 0.02)


def test_the_mpc_as_the_ecu_completes_close_to_the_in_process_run_at_its_fixed_period(runs):
    check_mpc_close_to_in_process(runs / "also", STOP_TIME)


def test_the_live_loops_import_nothing_and_load_no_kernel_after_their_warm_ups(runs):
    """What a node's loop needs is loaded before it listens (the warm-ups: the controller's two
    samples, the FMU's step, the camera's lane set, the trace's rows and their text): a module
    imported or a kernel loaded live stalls the loop for milliseconds (a kernel from numba's
    cache 10-150 ms), past the actuator's 30 ms stale time at 100 Hz. The loops run at the
    niceness a node asks for where it may (root with CAP_SYS_NICE: a process of ours may lower its own)."""
    may_lower = subprocess.run([sys.executable, "-c", "import os; os.nice(-1)"], capture_output=True).returncode == 0
    for run in ("run", "also"):  # table4 (Algorithm 1), mpc_table4 (the MPC)
        for node in ("ecu", "plant"):
            found = json.loads((runs / "probe" / f"{node}-{run}.json").read_text())
            assert found == {"niceness": NODE_NICENESS if may_lower else found["niceness"], "loads": [],
                             "imports": []}, (run, node)


def since_joined(received: list, others: list) -> list:
    """The frames of `others` from the first one a node received on: the ECU reports that it is
    waiting for feedback (ControllerStatus) before the plant is on the bus."""
    return others[others.index(received[0]):] if received and received[0] in others else others


def test_each_node_received_exactly_what_the_other_sent(runs):
    ecu, plant = runs / "run" / "ecu" / "frames.log", runs / "run" / "plant" / "frames.log"
    assert keys(frames(ecu, rx=True)) == keys(frames(plant, rx=False))
    received, sent = keys(frames(plant, rx=True)), keys(frames(ecu, rx=False))
    assert received == since_joined(received, sent)
    before = [can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in sent[:len(sent) - len(received)]]
    assert all(CODEC.decode(f).name == "ControllerStatus" and CODEC.decode(f).signals["EcuState"] == 1 for f in before)
    assert len(frames(ecu, rx=False)) > 100
    for message in frames(ecu, rx=False) + frames(plant, rx=False):
        assert CODEC.decode(message).checksum_ok


def test_an_ecu_fed_the_recorded_plant_frames_answers_with_the_recorded_commands(runs):
    run = runs / "run"
    scenario = with_overrides(resolve_scenario("table4"), stop_time=STOP_TIME)
    core, sent = replay(scenario, frames(run / "plant" / "frames.log", rx=False), time_scale=TIME_SCALE)
    recorded = {name: np.genfromtxt(run / "ecu" / name, delimiter=",", names=True)
                for name in ("samples.csv", "timeseries.csv")}
    samples = core.trace.samples
    assert len(samples) == len(recorded["samples.csv"])
    steering = CODEC.message("SteeringCommand").get_signal_by_name("SteeringAngle").scale
    braking = CODEC.message("BrakeCommand").get_signal_by_name("BrakingRatio").scale
    replayed = {k: np.array([row[k] for row in samples]) for k in ("time", "delta", "beta")}
    assert replayed["time"] == pytest.approx(recorded["samples.csv"]["time"], abs=1e-9)
    assert np.all(np.abs(replayed["delta"] - recorded["samples.csv"]["delta"]) <= steering / 2)
    assert np.all(np.abs(replayed["beta"] - recorded["samples.csv"]["beta"]) <= braking / 2)
    states = np.array([[row[k] for k in ("X", "Y", "psi", "vx", "vy", "r")] for row in core.trace.steps])
    recorded_states = np.array([list(row)[2:8] for row in recorded["timeseries.csv"]])
    assert states == pytest.approx(recorded_states, abs=1e-9)
    # its frames carry the commands of the closed-loop ECU's log (how often a held command was
    # repeated differs: the real-time ECU skips the repetitions a stall made it miss)
    assert _command_stream(f for _, f in sent) == _command_stream(frames(run / "ecu" / "frames.log", rx=False))
    # the commands it keeps for its predictions: from the one in force at the oldest kept set on
    # (a long run's list stays this short)
    oldest = core.sets[0].index * core.cycle
    starts = [start for start, _, _ in core.commands]
    assert starts[0] <= oldest and all(start > oldest for start in starts[1:]) and len(starts) < core.sample


def _command_stream(messages) -> list:
    """The (SteeringAngle, SteerRequest, BrakingRatio) values sent, repetitions collapsed."""
    stream, current = [], {}
    for message in messages:
        decoded = CODEC.decode(message)
        if decoded.name in ("SteeringCommand", "BrakeCommand"):
            current.update({k: v for k, v in decoded.signals.items() if k in ("SteeringAngle", "SteerRequest",
                                                                             "BrakingRatio")})
            if decoded.name == "BrakeCommand" and (not stream or stream[-1] != current):
                stream.append(dict(current))
    return stream


def _bus_times(path: Path, origin: float, scale: float, rx: bool, name: str, **signals) -> list[float]:
    """Simulated times (from `origin`, an epoch timestamp) of a node's frames of one message,
    optionally only those whose signals have the given values."""
    out = []
    for message in frames(path, rx=rx):
        decoded = CODEC.decode(message)
        if decoded.name == name and all(decoded.signals[k] == v for k, v in signals.items()):
            out.append((message.timestamp - origin) / scale)
    return out


def lateness(report: dict, *figures: str) -> float:
    """The largest of a node's own lateness figures (its evaluation's, in ms) in simulated s: how
    late a busy host made it act (0 where it kept time)."""
    return max(((report.get(name) or {}).get("max", 0.0) for name in figures), default=0.0) / 1e3


ECU_LATENESS = ("command_lateness_ms", "cyclic_frame_lateness_ms")  # the ECU's timing figures
PLANT_LATENESS = ("step_lateness_ms",)


def check_ecu_killed(run: Path, scale: float) -> None:
    """The plant's actuator falls back within its stale time once the ECU's frames stop, and the
    vehicle stays in the model's domain (the plant completes). The fallback's time is the plant's
    step time, the commands' their arrival on the bus: a plant late by its measured step lateness
    reads the one that much behind the other."""
    assert (run / "ecu.status").read_text().strip() == "130"  # SIGTERM: files finished
    ecu = evaluation(run / "ecu" / "evaluation.json")
    assert ecu["status"] == "interrupted" and ecu["message"].startswith("interrupted by SIGTERM at t = ")
    plant = evaluation(run / "plant" / "evaluation.json")
    assert plant["status"] == "completed" and plant["can"]["fallbacks"] == 1
    log = run / "plant" / "frames.log"
    origin = frames(log, rx=False)[0].timestamp  # the first feedback frame: plant time 0
    last_command = max(_bus_times(log, origin, scale, True, "SteeringCommand"))
    fallback = next(float(line.split()[0]) for line in (run / "plant" / "events.log").read_text().splitlines()
                    if "actuator fallback" in line)
    stale = ActuatorLimits().stale_cycles * CYCLE
    late = lateness(plant["plant"], *PLANT_LATENESS)
    assert -late < fallback - last_command <= stale + 0.005 + late
    steps = np.genfromtxt(run / "plant" / "timeseries.csv", delimiter=",", names=True)
    after = steps["time"] > fallback + 0.05
    assert np.allclose(steps["beta"][after], ActuatorLimits().fallback_beta)
    assert steps["vx"].min() > 0


def check_plant_killed(run: Path, scale: float) -> None:
    """The ECU drops its request within its feedback timeout once the plant's frames stop (and its
    own lateness: its loop notices)."""
    assert (run / "ecu.status").read_text().strip() == "0"
    ecu = evaluation(run / "ecu" / "evaluation.json")
    assert ecu["ecu"]["request_drops"]["stale_feedback"] == 1
    log = run / "ecu" / "frames.log"
    origin = frames(log, rx=True)[0].timestamp
    last_feedback = max(_bus_times(log, origin, scale, True, "VehicleMotion"))
    dropped = _bus_times(log, origin, scale, False, "SteeringCommand", SteerRequest=0)
    assert dropped and all(t > last_feedback for t in dropped)
    assert dropped[0] - last_feedback <= FEEDBACK_TIMEOUT_CYCLES * CYCLE + 0.005 + lateness(ecu["ecu"], *ECU_LATENESS)
    assert "request dropped (stale_feedback)" in (run / "ecu" / "events.log").read_text()


def test_killing_the_ecu_makes_the_actuator_fall_back_within_its_stale_time(runs):
    check_ecu_killed(runs / "kill_ecu", TIME_SCALE)


def test_killing_the_plant_makes_the_ecu_drop_its_request_within_its_timeout(runs):
    check_plant_killed(runs / "kill_plant", TIME_SCALE)
