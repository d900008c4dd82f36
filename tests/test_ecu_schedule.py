"""The ECU's schedule against feedback sets of known arrival times (harness/nodes/ecu.py, no bus):
a sample on the feedback grid starts as its set arrives, whatever the first set's delay; and a
frame counts from its receive timestamp (harness/nodes/clock.py)."""

import pytest

from harness.can.codec import FrameCodec
from harness.can.nodes import VehicleNode
from harness.cosim import with_overrides
from harness.nodes.ecu import REPLAY_STEP, EcuCore
from lkfmu.scenario import resolve_scenario
from lkfmu.trace import Trace

CYCLE = FrameCodec().cycle_time("VehicleMotion")
FIRST_DELAY, DELAY = 0.003, 0.0002  # s after its bus time: set 0, every later set


class _Wire:
    """The network on both sides: keeps the feedback frames a VehicleNode sends."""

    realtime = False
    sent = received = 0

    def __init__(self):
        self.feedback = []

    def transmit(self, node, name, frame, t) -> None:
        if node == "vehicle":
            self.feedback.append(frame)


def _serve_until(core, t: float) -> None:
    while core.next_deadline() <= t and not core.finished:
        core.service(core.next_deadline() + REPLAY_STEP)


def test_grid_samples_start_as_their_set_arrives_when_the_first_set_came_late():
    scenario = with_overrides(resolve_scenario("table4_mpc"), stop_time=0.2)  # 20 ms samples
    wire = _Wire()
    core = EcuCore(scenario, wire, Trace(scenario), realtime=False)
    starts = []  # the ECU's clock when each sample's commands went out
    send = core.node.send_commands
    core.node.send_commands = lambda *args, **kwargs: (starts.append(core._now), send(*args, **kwargs))
    vehicle = VehicleNode(wire, FrameCodec())
    arrivals = []
    for n in range(round(scenario.t_end / CYCLE) + 1):
        arrival = n * CYCLE + (FIRST_DELAY if n == 0 else DELAY)
        _serve_until(core, arrival)
        wire.feedback.clear()
        vehicle.send_state(n * CYCLE, scenario.initial_state)
        for frame in wire.feedback:
            core.take(frame, arrival)
            core.service(arrival)
        arrivals.append(arrival)
    # bus time 0 follows the sets' least delay, not the first set's
    assert core.anchor == pytest.approx(DELAY, abs=1e-12)
    assert core.sample >= 9 and starts[1:] == pytest.approx([arrivals[2 * k] for k in range(1, core.sample)],
                                                            abs=1e-9)


def test_a_frame_arrived_at_its_receive_timestamp_on_the_node_clock():
    import time

    from harness.nodes.clock import NodeClock

    clock = NodeClock(time_scale=10.0)
    clock.start(5.0)
    assert clock.arrival(time.time() - 0.02) == pytest.approx(clock.now() - 0.002, abs=2e-4)  # 20 wall ms
    for stamp in (None, 0.0, 12345.6, time.time() + 60.0):  # none, another time base, the future: now
        assert clock.arrival(stamp) == pytest.approx(clock.now(), abs=2e-4)
