"""The ECU's schedule against feedback sets of known arrival times (harness/nodes/ecu.py, no bus):
a sample on the feedback grid starts as its set arrives, whatever the first set's delay; and a
frame counts from its receive timestamp (harness/nodes/clock.py)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harness.can.codec import FrameCodec
from harness.can.nodes import VehicleNode
from harness.cosim import with_overrides
from harness.nodes.ecu import REPEAT_HOLD_CYCLES, REPLAY_STEP, WAIT_CYCLES, EcuCore, timing_figures
from lkfmu.scenario import resolve_scenario
from lkfmu.trace import Trace

REPO = Path(__file__).parents[1]
CYCLE = FrameCodec().cycle_time("VehicleMotion")
FIRST_DELAY, DELAY = 0.003, 0.0002  # s after its bus time: set 0, every later set


class _Wire:
    """The network on both sides: keeps the feedback frames a VehicleNode sends, and the ECU's
    clock at each SteeringCommand it sends."""

    realtime = False
    sent = received = 0

    def __init__(self):
        self.feedback = []
        self.steering = []
        self.core = None

    def transmit(self, node, name, frame, t) -> None:
        if node == "vehicle":
            self.feedback.append(frame)
        elif name == "SteeringCommand":
            self.steering.append(self.core._now)


def _serve_until(core, t: float) -> None:
    while core.next_deadline() <= t and not core.finished:
        core.service(core.next_deadline() + REPLAY_STEP)


class _Clock:
    """The ECU's clock in a run with `realtime`: each sample k takes latencies[k] to decide."""

    def __init__(self, wire, latencies):
        self.wire, self.latencies = wire, latencies

    def now(self) -> float:
        core = self.wire.core
        return core._now + self.latencies[min(core.sample, len(self.latencies) - 1)]


def _fed(delays: dict, t_end: float = 0.2, latencies=None, scenario: str = "table4_mpc", sinks=()):
    """An ECU of `scenario` (the MPC's: 20 ms samples) fed sets n at n c + DELAY, or + delays[n]
    (None: lost on the way); with `latencies`, timed as in real time, sample k taking latencies[k];
    its trace's rows go to `sinks`."""
    scenario = with_overrides(resolve_scenario(scenario), stop_time=t_end)
    wire = _Wire()
    if latencies is not None:
        wire.clock = _Clock(wire, latencies)
    core = wire.core = EcuCore(scenario, wire, Trace(scenario, sinks), realtime=latencies is not None)
    core.warm_up()  # as run_ecu starts it
    starts = []  # the ECU's clock when each sample's commands went out
    send = core.node.send_commands
    core.node.send_commands = lambda *args, **kwargs: (starts.append(core._now), send(*args, **kwargs))
    vehicle = VehicleNode(wire, FrameCodec())
    arrivals = []
    for n in range(round(scenario.t_end / CYCLE) + 1):
        delay = delays.get(n, DELAY)
        arrivals.append(None if delay is None else n * CYCLE + delay)
        wire.feedback.clear()
        vehicle.send_state(n * CYCLE, scenario.initial_state)  # its counters move on, lost or not
        if delay is None:
            continue
        _serve_until(core, arrivals[-1])
        for frame in wire.feedback:
            core.take(frame, arrivals[-1])
            core.service(arrivals[-1])
    return core, wire, starts, arrivals


def test_grid_samples_start_as_their_set_arrives_when_the_first_set_came_late():
    core, wire, starts, arrivals = _fed({0: FIRST_DELAY})
    # bus time 0 follows the sets' least delay, not the first set's
    assert core.anchor == pytest.approx(DELAY, abs=1e-12)
    assert core.sample >= 9 and starts[1:] == pytest.approx([arrivals[2 * k] for k in range(1, core.sample)],
                                                            abs=1e-9)
    # the commands every cycle: a sample's own as its set arrives, and one repeat a cycle after;
    # no repeat goes out just before a sample's set arrives, ahead of its new commands
    repeats = [core.anchor + (2 * k + 1) * CYCLE for k in range(1, core.sample)]
    assert wire.steering[2:] == pytest.approx(sorted(starts[1:] + repeats)[:len(wire.steering) - 2], abs=1e-6)


def test_a_repeat_waits_for_its_sample_only_so_long():
    """Set 4 (sample 2's) is lost: the repeat due at sample 2 goes out REPEAT_HOLD_CYCLES late;
    sample 2 waits its WAIT_CYCLES, then decides from set 3."""
    core, wire, starts, _ = _fed({4: None})
    due = core.anchor + 4 * CYCLE
    late = [t for t in wire.steering if due - 1e-9 <= t < due + CYCLE + 1e-6]
    assert late == pytest.approx([due + REPEAT_HOLD_CYCLES * CYCLE, due + WAIT_CYCLES * CYCLE], abs=1e-6)
    assert starts[2] == pytest.approx(due + WAIT_CYCLES * CYCLE, abs=1e-6)
    assert starts[3] == pytest.approx(due + 2 * CYCLE, abs=1e-6)  # back on the grid
    assert min(b - a for a, b in zip(wire.steering, wire.steering[1:])) > 0.5 * CYCLE


def test_a_frame_arrived_at_its_receive_timestamp_on_the_node_clock():
    import time

    from harness.nodes.clock import NodeClock

    clock = NodeClock(time_scale=10.0)
    clock.start(5.0)
    assert clock.arrival(time.time() - 0.02) == pytest.approx(clock.now() - 0.002, abs=2e-4)  # 20 wall ms
    for stamp in (None, 0.0, 12345.6, time.time() + 60.0):  # none, another time base, the future: now
        assert clock.arrival(stamp) == pytest.approx(clock.now(), abs=2e-4)


def test_a_node_asks_for_its_niceness_and_says_why_not_where_refused():
    """In a process of its own (the test's keeps its niceness): one that may lower its niceness
    (root with CAP_SYS_NICE) gets NODE_NICENESS, or keeps a lower one; one that may not keeps the
    niceness it had and says why."""
    from harness.nodes.clock import NODE_NICENESS

    script = ("import json, os; from harness.nodes.clock import raise_priority\n"
              "before = os.nice(0); why = raise_priority(); print(json.dumps([before, why, os.nice(0)]))")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    before, why, after = json.loads(done.stdout)
    may_lower = subprocess.run([sys.executable, "-c", "import os; os.nice(-1)"], capture_output=True).returncode == 0
    if may_lower or before <= NODE_NICENESS:
        assert why is None and after == min(before, NODE_NICENESS)
    else:
        assert after == before and why.startswith(f"its scheduling priority stays (niceness {before})")


def test_a_road_from_the_bus_is_followed_as_its_lane_set_is_matched_not_inside_a_sample(monkeypatch):
    """The MPC made anew on a rebuilt road (2-3 ms) and its first sample prepared (1-2 ms) come
    as the lane set is matched, before the sample that steers on it, not inside that sample's
    window (the MPC's sample 10 ms after a lane set no longer pays them)."""
    from test_lane_from_bus import pair_run

    inside, follows = [], []
    sample, follow = EcuCore._sample, EcuCore._follow

    def sampled(self, *args):
        inside.append(True)
        try:
            return sample(self, *args)
        finally:
            inside.pop()

    def followed(self, road):
        follows.append(bool(inside))
        follow(self, road)

    monkeypatch.setattr(EcuCore, "_sample", sampled)
    monkeypatch.setattr(EcuCore, "_follow", followed)
    _, core = pair_run(with_overrides(resolve_scenario("table4_mpc"), stop_time=0.4), lane_from="bus")
    assert len(follows) >= 6 and not any(follows) and core.sample >= 15


def test_the_jitter_the_ecu_adds_is_told_from_the_feedbacks():
    """Command period jitter: the feedback's arrival and the ECU's latency both move the command;
    latency_jitter_ms is the ECU's part alone."""
    latencies = [0.001, 0.0012, 0.0011, 0.0019, 0.0010, 0.0011, 0.0012, 0.0011, 0.0010, 0.0011]
    core, _, _, _ = _fed({4: DELAY + 0.002}, latencies=latencies)  # sample 2's set 2 ms late
    figures = timing_figures(core)
    steps = np.abs(np.diff(latencies[:core.sample]))
    assert figures["latency_jitter_ms"]["max"] == pytest.approx(1e3 * steps.max(), abs=1e-6)
    assert figures["state_to_command_latency_ms"]["max"] == pytest.approx(1e3 * max(latencies), abs=1e-6)
    # the late set: sample 2's command 2 ms later on top of its latency step, then as much earlier
    lateness = np.array(latencies[:core.sample]) + np.where(np.arange(core.sample) == 2, 0.002, 0.0)
    assert figures["command_period_jitter_ms"]["max"] == pytest.approx(1e3 * np.abs(np.diff(lateness)).max(),
                                                                       abs=1e-6)


LOADS_AFTER_WARM_UP = """
import json, sys, tempfile
from harness.nodes.ecu import EcuCore
from harness.rundir import RunFiles
from kernel_cache import on_first_calls
from test_ecu_schedule import _fed

loads, warm_up = [], EcuCore.warm_up


def warm_up_then_count(core):
    warm_up(core)
    assert on_first_calls(lambda kernel: loads.append(kernel.py_func.__qualname__))


EcuCore.warm_up = warm_up_then_count
files = RunFiles(tempfile.mkdtemp(), "")  # the ECU's run files, as `lkfmu ecu` writes them
core = _fed({}, t_end=0.3, scenario=sys.argv[1], sinks=[files])[0]
files.flush()  # their write, every WRITE_INTERVAL in a live run
print(json.dumps({"samples": core.sample, "loads": loads}))
"""


def _in_a_process_of_its_own(script: str, *args: str) -> dict:
    """What `script` printed last (JSON), run with numba's dispatchers (LKFMU_AOT=0)."""
    done = subprocess.run([sys.executable, "-c", script, *args], cwd=REPO / "tests", capture_output=True, text=True,
                          timeout=900, env={**os.environ, "LKFMU_AOT": "0",
                                            "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")])})
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.splitlines()[-1])


@pytest.mark.parametrize("scenario", ["table4_mpc", "rough_obstacle_mpc", "curve_r80_26", "table4"])
def test_a_live_sample_loads_no_kernel_once_the_ecu_warmed_up(scenario):
    """Every kernel a sample calls, and the run files' writing of its rows, is loaded by
    `EcuCore.warm_up`, in a process of its own (one that loaded them before proves nothing) and
    with numba's dispatchers (LKFMU_AOT=0: a kernel of the module compiled ahead loads nothing,
    so with it the count would miss what a fresh clone loads): the MPC's second sample took its
    feedback kernels from numba's cache in 75-150 ms on an idle host, past the actuator's 30 ms
    stale time at 100 Hz, a fallback on every real-time run; the run files' first write loaded
    `csv_layout`'s kernel in the first sample (10-15 ms)."""
    pytest.importorskip("numba")
    found = _in_a_process_of_its_own(LOADS_AFTER_WARM_UP, scenario)
    assert found["samples"] >= 10 and found["loads"] == []


FALLBACKS_AFTER_WARM_UP = """
import json, sys
from harness.nodes.ecu import EcuCore
from kernel_cache import on_first_calls
from test_ecu_schedule import _fed

loads, warm_up, FAILING = [], EcuCore.warm_up, {0, 1, 2, 6}  # the live samples whose QP has no solution


def warm_up_then_fail(core):
    warm_up(core)
    controller, sample = core.controller, [0]
    condense, qp = controller._condense, controller._arrays

    def fail():  # the QP condensed last made empty: its first box row's upper bound below its lower
        qp["upper"][0] = qp["lower"][0] - 1.0

    def condensed(*args):  # the next sample's QP (one Gauss-Newton iteration a sample)
        status = condense(*args)
        sample[0] += 1
        if sample[0] in FAILING:
            fail()
        return status

    controller._condense = condensed
    fail()  # sample 0's, condensed by the warm-up around the start
    assert on_first_calls(lambda kernel: loads.append(kernel.py_func.__qualname__))


EcuCore.warm_up = warm_up_then_fail
core = _fed({}, t_end=0.3, scenario=sys.argv[1])[0]
print(json.dumps({"failing": sorted(FAILING), "statuses": [row["status"] for row in core.trace.samples],
                  "loads": loads}))
"""


@pytest.mark.parametrize("scenario", ["table4_mpc", "curve_r80_26"])
def test_a_live_sample_whose_qp_fails_loads_no_kernel_once_the_ecu_warmed_up(scenario):
    """A first QP failure (the FALLBACK decision: the last plan's next command) takes a path the
    warm-up's two solved samples do not, at the first live sample (no plan yet: the command held,
    rolled out) and later (the plan shifted on, in the feedback kernels), once or in a row, on a
    road with boxes (the no-passage brake's check) and without: it loads no kernel, in a process
    of its own with numba's dispatchers (as test_a_live_sample_loads_no_kernel_once_the_ecu_warmed_up)."""
    pytest.importorskip("numba")
    found = _in_a_process_of_its_own(FALLBACKS_AFTER_WARM_UP, scenario)
    assert [k for k, status in enumerate(found["statuses"]) if status == "fallback"] == found["failing"]
    assert len(found["statuses"]) >= 10 and found["loads"] == []


LOADS_IN_A_WHOLE_RUN = """
import json, sys
from harness.nodes.ecu import EcuCore
from kernel_cache import on_first_calls
from lkfmu.scenario import resolve_scenario
from lkfmu.simulation import run_closed_loop
from lkfmu.trace import Trace
from test_ecu_schedule import _Wire

scenario = resolve_scenario(sys.argv[1])
core = EcuCore(scenario, _Wire(), Trace(scenario), realtime=False)
core.warm_up()
loads, inside = [], []


def noted(kernel):
    if inside:
        loads.append(kernel.py_func.__qualname__)


def timed(method):
    def call(self, *args, **kwargs):
        inside.append(True)
        try:
            return method(self, *args, **kwargs)
        finally:
            inside.pop()
    return call


kind = type(core.controller)
kind.step, kind.prepare = timed(kind.step), timed(kind.prepare)
assert on_first_calls(noted)
result = run_closed_loop(scenario)  # the same controller class, driven through the whole scenario
print(json.dumps({"statuses": sorted({row["status"] for row in result.trace.samples}), "loads": loads}))
"""


def test_the_ecu_warm_up_loads_the_mpc_brake_to_a_stop_too():
    """The paths a warm-up's two samples from the start do not take (the no-passage brake in front
    of a box that blocks the lane, tests/data/mpc_blocked_lane.toml) call no kernel the warm-up
    left unloaded: the controller's calls through the whole in-process run, after an ECU's
    warm-up, in a process of its own with numba's dispatchers."""
    pytest.importorskip("numba")
    found = _in_a_process_of_its_own(LOADS_IN_A_WHOLE_RUN, str(REPO / "tests" / "data" / "mpc_blocked_lane.toml"))
    assert "braking_to_stop" in found["statuses"] and found["loads"] == []

