"""The ECU's feedback input against what a plant or a host may do to it (issue 18.6, 18.7): an
ECU process stopped while frames queue, and feedback counters that do not advance together."""

import math
from types import SimpleNamespace

import pytest

from harness.can.codec import FrameCodec
from harness.can.nodes import VehicleNode
from harness.cosim import with_overrides
from harness.nodes.ecu import EcuCore, _serve
from lkfmu.scenario import resolve_scenario
from lkfmu.trace import Trace

CYCLE = FrameCodec().cycle_time("VehicleMotion")
DELAY = 0.0005  # s: each set's frames arrive this long after their bus time


class _Plant:
    """The bus and the ECU's clock in one, in simulated time: the plant sends its feedback set
    n at n c (arriving DELAY later) whatever the ECU does; the ECU's process does not run between
    `stall` = (start, end) (SIGSTOP, SIGCONT), so the frames of that time wait in its queue;
    the first `missed` frames sent never reach it (it started after them)."""

    def __init__(self, scenario, stall=(math.inf, math.inf), offsets=None, missed=0):
        self.scenario, self.stall, self.missed = scenario, stall, missed
        self.t = 0.0
        self.queue = []
        self.vehicle = VehicleNode(self, FrameCodec())
        for name, offset in (offsets or {}).items():  # counters start at `offset` instead of 0
            self.vehicle.counters.values[name] = offset - 1
        self.sent_up_to = -1
        self.spec = "plant"
        self.sent = self.received = 0
        self.core = None

    def transmit(self, node, name, frame, t) -> None:
        if node == "vehicle" and self.missed:
            self.missed -= 1
        elif node == "vehicle":
            frame.timestamp = t + DELAY
            self.queue.append(frame)

    # the bus
    def recv(self, timeout: float):
        self._advance(self.t + max(timeout, 0.0) if not self.queue else self.t)
        if not self.queue and self.t >= self.scenario.t_end + 10 * CYCLE:
            raise AssertionError(f"the ECU went on past the scenario's end ({self.core_state()})")
        return self.queue.pop(0) if self.queue and self.queue[0].timestamp <= self.t else None

    def write_log(self):
        pass

    def flush(self):
        pass

    def core_state(self) -> str:
        return "no feedback set accepted" if self.core is None or self.core.anchor is None else "running"

    # the clock
    def now(self) -> float:
        return self.t

    def arrival(self, stamp: float) -> float:
        return stamp

    def remaining(self, t: float) -> float:
        return t - self.t

    def wait_until(self, t: float) -> None:
        self._advance(t)

    def _advance(self, t: float) -> None:
        if self.stall[0] <= t and self.t < self.stall[1]:  # the process sleeps through the stall
            t = max(t, self.stall[1])
        t = min(t, self.scenario.t_end + 10 * CYCLE)
        while (self.sent_up_to + 1) * CYCLE + DELAY <= t:
            self.sent_up_to += 1
            self.vehicle.send_state(self.sent_up_to * CYCLE, self.scenario.initial_state)
        self.t = max(self.t, t)


def _run(stall=(math.inf, math.inf), offsets=None, t_end=0.4, missed=0):
    scenario = with_overrides(resolve_scenario("table4_mpc"), stop_time=t_end)
    plant = _Plant(scenario, stall, offsets, missed)
    trace = Trace(scenario)
    core = plant.core = EcuCore(scenario, plant, trace, realtime=False)
    core.warm_up()
    options = SimpleNamespace(feedback_wait=1.0, bus="plant")
    _serve(core, plant, plant, options, None)
    return core, trace


def test_a_stalled_ecu_reads_what_is_queued_before_judging_the_feedback_stale():
    """18.6: stopped 150 ms while the feedback kept coming, the ECU took one frame, then judged
    the other messages stale (their frames were waiting in its queue) and dropped its request."""
    core, trace = _run(stall=(0.10, 0.25))
    assert core.drops["stale_feedback"] == 0
    assert core.sample >= 10 and core.finished
    times = [t for t, _, _ in trace.events]
    assert times == sorted(times)  # events.log in time order


def test_feedback_sets_whose_counters_do_not_advance_together_are_refused_and_counted():
    """18.7: counters starting at 0, 5 and 10 gave sets assembled from different instants."""
    scenario = with_overrides(resolve_scenario("table4_mpc"), stop_time=0.2)
    plant = _Plant(scenario, offsets={"VehicleMotion": 0, "VehiclePose": 5, "VehicleYaw": 10})
    trace = Trace(scenario)
    core = plant.core = EcuCore(scenario, plant, trace, realtime=False)
    with pytest.raises(AssertionError, match="no feedback set accepted"):  # a live ECU: CanError at feedback_wait
        _serve(core, plant, plant, SimpleNamespace(feedback_wait=math.inf, bus="plant"), None)
    assert core.refused_sets >= 20 and core.sample == 0 and core.report()["feedback_sets_refused"] == core.refused_sets
    refusals = [text for _, _, text in trace.events if "refused" in text]
    assert len(refusals) == 1 and "VehicleMotion 0, VehiclePose 5, VehicleYaw 10" in refusals[0]


def test_together_counters_from_any_start_are_accepted():
    core, _ = _run(offsets={"VehicleMotion": 7, "VehiclePose": 7, "VehicleYaw": 7}, t_end=0.2)
    assert core.refused_sets == 0 and core.finished and core.sample >= 5


@pytest.mark.parametrize("missed", [1, 2])
def test_an_ecu_started_between_the_frames_of_a_set_takes_the_next_whole_set(missed):
    """Started after the first frames of a set, the ECU's first three frames carry two counters:
    each frame that completes a window of two counters is refused until the older set's last
    frame is replaced, and then a set of one counter is taken (the ECU used to refuse every set
    after, each mixing the same two instants, until its feedback wait ran out)."""
    core, trace = _run(t_end=0.2, missed=missed)
    older = 3 - missed  # the frames of the first, partly missed set the ECU did get
    assert core.refused_sets == older and core.finished and core.sample >= 5
