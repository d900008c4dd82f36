"""`lkfmu ecu`: the controller as a bus node of its own, in real time.

The ECU knows the vehicle only from the bus: the feedback messages of the DBC (VehicleMotion,
VehiclePose, VehicleYaw), checked frame by frame with the actuator's rules (`FeedbackInput`:
length, E2E CRC and the E2E counter state machine of harness/can/actuator.py). The three
messages the plant sends at one instant form a feedback set; the sets come every cycle time c
(10 ms) and set n holds the state at bus time n c. Bus time starts with the first set that
arrived and is moved back whenever a set comes sooner after its bus time than any before, so
that the grid follows the plant's least delay, not the first set's (a set's index: the one
nearest its arrival time on the cycle grid that its E2E counter fits, so arrival jitter below 8
cycles does not change it).

Schedule. Sample k starts at bus time T_k (T_0 = 0, T_k+1 = T_k + dt_k, dt the controller's
choice: Algorithm 1's own variable length, the MPC's fixed period). It waits until set
floor(T_k / c) has arrived, for at most `WAIT_CYCLES` cycles past T_k, then decides from that
set's state advanced to T_k with the vehicle model under the commands the ECU gave since (the
feedback is up to one cycle old; the paper's controller samples every 2 ms at times). A sample
on the feedback grid (the MPC's 20 ms) starts as the set arrives. Decisions depend only on the
frames and their sets, not on how late a computation ran: an ECU fed a recorded plant log
answers with the same commands (`replay`). The commands go out at once, status and risk right
after them (the risk is computed while the commands travel), and all four again every cycle
while the sample holds (harness/can/nodes.py ControllerNode).

Start-up. Until the first complete feedback set the ECU sends no commands (the actuator stays
unarmed: no fallback however long the plant ran before) and ControllerStatus every cycle with
EcuState waiting_for_feedback; with its samples it reports active, after a drop request_dropped.

Lane. With `lane_from` "scenario" the controller steers on the scenario file's road; with "bus"
(`lkfmu ecu --lane-from bus`) on the road rebuilt from the camera's lane set alone
(harness/nodes/lane.py, lkfmu/lane_road.py), which is then feedback too: the ECU waits (EcuState
waiting_for_feedback, no commands) until its first lane set is matched to its feedback set, a
sample due when a new lane set is waits for it as for its feedback set (at most `WAIT_CYCLES`),
and the lane messages' timeouts and bad frames drop the request as the feedback's do. At each new
road, as its lane set is matched, the controller is made anew on it with its warm start carried
over (the road's stations go on) and prepared, and the ECU's rows (its risk frames,
timeseries.csv) are measured on it; the scenario file gives the settings (weights, vmax, bounds,
the vehicle) and never the road.

Request. SteerRequest and BrakeRequest are set only while the inputs are valid. The ECU drops
them (commands 0 with the request bits clear) and logs why when a feedback message has had no
valid frame for FEEDBACK_TIMEOUT_CYCLES cycle times (10, as opendbc's CANParser), after
MAX_BAD_FRAMES rejected feedback frames in a row, or when the controller reports a model-domain
error; it requests again once every feedback message has had `recovery_frames` valid frames in a
row (a domain error: at the next sample that succeeds).
"""

import math
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from harness.can.actuator import ActuatorLimits
from harness.can.codec import COUNTER_MODULUS, FrameCodec
from harness.can.feedback import FEEDBACK_TIMEOUT_CYCLES, REQUEST_DROPS, FeedbackInput
from harness.can.network import CanError
from harness.can.nodes import ECU_STATES, FEEDBACK, NONE_TIME, ControllerNode
from harness.can.secoc import SecOcSender
from harness.cosim import CAN_ERROR
from harness.nodes.bus import NodeBus
from harness.nodes.clock import SPIN, NodeClock, no_collector_pauses, raise_priority
from harness.nodes.lane import LaneInput
from harness.nodes.warm import warm_trace
from harness.timing import SuccessiveDifferences, TimingFigures
from lkfmu import interrupt
from lkfmu.control import STATUS_NAMES, make_controller
from lkfmu.control.base import warm_up
from lkfmu.errors import ModelDomainError
from lkfmu.lane_road import LaneMap, LaneSet
from lkfmu.road import DEFAULT_LANE_WIDTH
from lkfmu.simulation import COMPLETED, INTERRUPTED, RunResult, interrupted_message
from lkfmu.trace import Trace
from lkfmu.vehicle import PSI, STATE_NAMES, X, Y, simulate_hold

WAIT_CYCLES = 1.0  # how long past T_k a sample waits for its feedback set [cycles]
REPEAT_HOLD_CYCLES = 0.25  # a repeat of the held frames due when a sample is waits this long for it [cycles]
HISTORY = 8  # feedback sets kept
MAX_QUEUED_FRAMES = 256  # frames read in one go before the ECU services what is due
NO_SOLVER_STATUS = 7  # the DBC's SolverStatus "none"
LANE_SOURCES = ("scenario", "bus")  # where the ECU's road comes from (`lkfmu ecu --lane-from`)
REPLAY_STEP = 1e-9  # s: a replay serves a deadline this much after it (a real clock is always past it)


@dataclass
class FeedbackSet:
    index: int  # the state is the plant's at bus time index * cycle
    state: np.ndarray
    arrival: float  # bus time the set was complete


class EcuCore:
    """The ECU's logic, driven by `take(frame, t)` and `service(t)` (t: the ECU's clock, in
    simulated seconds); `network` sends (a NodeBus, or a recorder in a replay)."""

    def __init__(self, scenario, network, trace, limits: ActuatorLimits = ActuatorLimits(), secoc=None,
                 realtime: bool = True, lane_from: str = "scenario"):
        if lane_from not in LANE_SOURCES:
            raise ValueError(f"lane_from must be one of {LANE_SOURCES}, got {lane_from!r}")
        self.scenario = scenario
        self.trace = trace
        self.codec = FrameCodec()
        self.network = network
        self.realtime = realtime
        self.limits = limits
        self.input = FeedbackInput(self.codec, limits, trace.event, start=0.0)
        self.node = ControllerNode(self, self.codec, secoc)
        self.cycle = self.codec.cycle_time("VehicleMotion")
        self.lanes = LaneInput(self.codec, limits, trace.event, self.cycle) if lane_from == "bus" else None
        self.road = scenario.road if self.lanes is None else _warm_up_road(scenario)  # the controller's
        if self.lanes is not None:
            trace.use_road(self.road)
        self.controller = make_controller(replace(scenario, road=self.road))
        self.timeout = FEEDBACK_TIMEOUT_CYCLES * self.cycle
        self.anchor = None  # ECU time of bus time 0
        self.counter_origin = 0  # the E2E counter of set 0
        self.pending: dict[int, dict] = {}  # set index: {message: signals}
        self.refused_sets = 0  # complete sets whose messages' E2E counters differ
        self.sets: list[FeedbackSet] = []
        self.next_sample = 0.0  # bus time
        self.sample = 0
        self.commands = deque([(-math.inf, 0.0, 0.0)])  # (bus time, delta, beta) the plant was told
        self.requesting = False
        self.recovering = False
        self.drops = dict.fromkeys(REQUEST_DROPS, 0)
        self.resumes = 0
        self.latency = TimingFigures()  # feedback set complete -> the command that used it sent
        self.send_lateness = TimingFigures()  # command sent - sample time T_k
        self.jitter = SuccessiveDifferences()  # of the lateness: (sent_k - sent_k-1) - (T_k - T_k-1)
        self.latency_jitter = SuccessiveDifferences()  # of the latency: the jitter the ECU adds
        self.missed_cycles = 0  # cyclic repetitions skipped after a stall
        self.next_waiting = 0.0  # ECU time of the next "waiting for feedback" status
        self.finished = False
        self._now = 0.0

    # the network interface ControllerNode sends through
    def transmit(self, node, name, frame, t) -> None:
        self.network.transmit(node, name, frame, t)

    def wall_time(self) -> float:
        return self._clock_now() - self.anchor

    def warm_up(self) -> None:
        """Load the compiled kernels (controller, model, risk) before the clock matters, and have
        the controller prepare its first sample."""
        state = self.scenario.initial_state.copy()
        warm_up(self.controller, state)  # ends with the first sample's work prepared around the expected start
        simulate_hold(state, 0.0, 0.0, self.cycle, self.scenario.vehicle, self.scenario.step)
        warm_trace(replace(self.scenario, road=self.road), state)

    @property
    def waiting(self) -> bool:
        """No commands yet: no feedback set so far (or, steering from the bus, no lane set)."""
        return self.anchor is None or (self.lanes is not None and self.lanes.road is None)

    def take(self, frame, t: float) -> None:
        """A frame received at ECU time t."""
        self._now = t
        tau = t - self.anchor if self.anchor is not None else 0.0
        if self.lanes is not None and self.lanes.takes(frame):
            self.lanes.take(frame, tau if self.anchor is not None else None)
            self._match_lanes()
            return
        name = self.input.take(frame, tau)
        if name is None:
            return
        index = self._set_index(tau, int(self.input.signals[name]["Counter"]))
        parts = self.pending.setdefault(index, {})
        parts[name] = self.input.signals[name]
        if len(parts) < len(FEEDBACK):
            return
        if self._counters_apart(tau, parts):
            return  # kept: each message's next frame replaces its own (an ECU that joined mid-set)
        self.pending = {k: v for k, v in self.pending.items() if k > index}
        if self.anchor is None:
            self.anchor = t
            self.counter_origin = int(self.input.signals[name]["Counter"])
            tau = 0.0
            self.trace.event(0.0, "info", "ecu: first feedback set; bus time starts")
        elif tau < index * self.cycle:
            tau = self._move_anchor(index * self.cycle - tau)
        values = {state_name: float(parts[message][signal])
                  for message, signals in FEEDBACK.items() for signal, state_name in signals.items()}
        self.sets = (self.sets + [FeedbackSet(index, np.array([values[n] for n in STATE_NAMES]), tau)])[-HISTORY:]
        if self.lanes is not None:
            self._match_lanes()

    def _match_lanes(self) -> None:
        """Rebuild the road from a lane set whose feedback set is in; the first one starts the
        samples at its instant (an ECU that joined a running plant)."""
        first = self.lanes.road is None
        if not self.lanes.match(self.sets):
            return
        if first and self.sample == 0:
            self.next_sample = max(self.next_sample, self.lanes.instant)
        self._follow(self.lanes.road)

    def _counters_apart(self, tau: float, parts: dict) -> bool:
        """Refuse (and count) a set whose messages carry different E2E counters: the three are
        sent at one instant with one counter, so such a set mixes states of different instants.
        Before bus time starts every frame goes to the first set, which this checks at each frame
        once all three are in: an ECU that started between the frames of a set has its first one
        refused and the next frame completes a set of one counter; counters that never agree
        are refused at every frame. After it, a frame's counter chooses its set, so the messages
        of a set share their counter."""
        counters = {message: int(signals["Counter"]) for message, signals in parts.items()}
        if len(set(counters.values())) == 1:
            return False
        self.refused_sets += 1
        if self.refused_sets == 1:
            self.trace.event(tau, "error", "ecu: feedback set refused: the E2E counters do not advance together ("
                                           + ", ".join(f"{m} {c}" for m, c in counters.items()) + ")")
        return True

    def _move_anchor(self, earlier: float) -> float:
        """Bus time 0 moved `earlier` ECU seconds back, since a set came sooner after its bus time
        than the first one did (the first set's own delay, not the bus's, set the anchor): the
        bus times noted so far move on by as much. Returns the current bus time."""
        self.anchor -= earlier
        for channel in self._channels():
            channel.last_accepted += earlier
        for kept in self.sets:
            kept.arrival += earlier
        return self._now - self.anchor

    def _set_index(self, tau: float, counter: int) -> int:
        """The set a frame belongs to: the index nearest tau / c whose E2E counter it carries
        (the three messages of a set share their counter), so arrival jitter up to 8 cycles is
        tolerated."""
        if self.anchor is None:
            return 0
        estimate = round(tau / self.cycle)
        step = (counter - self.counter_origin - estimate) % COUNTER_MODULUS["P02"]
        return estimate + (step - COUNTER_MODULUS["P02"] if step >= COUNTER_MODULUS["P02"] // 2 else step)

    def _channels(self):
        """The E2E channels of every message the ECU needs (feedback, and lane set from the bus)."""
        yield from self.input.channels.values()
        if self.lanes is not None:
            yield from self.lanes.input.channels.values()

    def next_deadline(self) -> float:
        """ECU time of the next thing due (before the first feedback set: the waiting status)."""
        if self.finished:
            return math.inf
        if self.waiting:
            return self.next_waiting
        times = [self._sample_deadline(), self._repeat_time() if self.node.signals else math.inf]
        if self.requesting:
            times.append(min(ch.last_accepted for ch in self.input.channels.values()) + self.timeout)
            if self.lanes is not None:
                times.append(min(ch.last_accepted for ch in self.lanes.input.channels.values()) + self.lanes.timeout)
        return self.anchor + min(times)

    def _sample_deadline(self) -> float:
        """The next sample's time, or the end of its wait while its feedback set is missing (the
        set's arrival calls `service` anyway)."""
        needed = math.floor(self.next_sample / self.cycle + 1e-9)
        ready = any(s.index == needed for s in self.sets) and (self.lanes is None or self.lanes.ready(self.next_sample))
        if self.next_sample >= self.scenario.t_end - 1e-9 or ready:
            return self.next_sample
        return self.next_sample + WAIT_CYCLES * self.cycle

    def _repeat_time(self) -> float:
        """When the held frames go out again: at their cycle; but a repeat due when a sample is
        (whose new commands restart the cycle) waits for the sample, up to REPEAT_HOLD_CYCLES,
        so that it does not delay the commands its set's arrival calls for."""
        due = self.node.next_cyclic
        held = due >= self.next_sample - 1e-9 and self.requesting
        return due + REPEAT_HOLD_CYCLES * self.node.cycle if held else due

    def service(self, t: float) -> None:
        """Do what is due at ECU time t: request checks, the sample, cyclic frames."""
        self._now = t
        if self.waiting and not self.finished:
            self._report_waiting(t)
            if self.anchor is not None and t - self.anchor >= self.scenario.t_end:
                self.finished = True
                self.trace.event(t - self.anchor, "error", "ecu: no complete lane set by the scenario's end")
        if self.waiting or self.finished:
            return
        tau = t - self.anchor
        problem = self._input_problem(tau)
        if self.requesting and problem:
            self._drop(tau, *problem)
        if tau >= self.next_sample - 1e-12:
            if self.next_sample >= self.scenario.t_end - 1e-9:
                self.finished = True
                return
            self._sample(tau, problem)
        hold = self._repeat_time() - self.node.next_cyclic
        missed = math.floor((tau - hold - self.node.next_cyclic) / self.node.cycle) if self.node.signals else 0
        if missed > 0:  # after a stall, the held frames go out once, not once per missed cycle
            self.node.next_cyclic += missed * self.node.cycle
            self.missed_cycles += missed
        self.node.tick(tau - hold)

    def _report_waiting(self, t: float) -> None:
        """ControllerStatus with EcuState waiting_for_feedback, every cycle until the first set
        (no commands: the actuator stays unarmed)."""
        if t < self.next_waiting - 1e-12:
            return
        signals = {"Cost": 0.0, "SampleLength": 0.0, "SolverStatus": NO_SOLVER_STATUS, "LaneDepartureWarning": 0,
                   "CollisionWarning": 0, "EcuState": ECU_STATES.index("waiting_for_feedback")}
        frame = self.codec.encode("ControllerStatus", signals, self.node.counters.next("ControllerStatus"))
        self.network.transmit("controller", "ControllerStatus", frame, t)
        self.next_waiting = t + self.cycle

    def _input_problem(self, tau: float) -> tuple[str, str] | None:
        problem = self.input.problem(tau, self.timeout, self.recovering)
        if problem is None and self.lanes is not None:
            problem = self.lanes.problem(tau, self.recovering)
        if problem is None:
            self.recovering = False
        return problem

    def _drop(self, tau: float, reason: str, why: str) -> None:
        self.requesting = False
        self.recovering = reason != "model_domain_error"
        self.drops[reason] += 1
        self.trace.event(tau, "error", f"ecu: request dropped ({reason}): {why}")
        self._commanded(tau, 0.0, 0.0)
        self.node.new_sample(tau, {"delta": 0.0, "beta": 0.0, "cost": 0.0, "dt": 0.0,
                                   "solver_status": NO_SOLVER_STATUS, "lane_departure_warning": False,
                                   "collision_warning": False, "tlc": NONE_TIME, "ttc": NONE_TIME,
                                   "obstacle_clearance": 0.0, "ecu_state": "request_dropped"}, request=False)

    def _feedback_for(self, when: float, tau: float) -> FeedbackSet | None:
        """The newest set at or before `when`, once it has arrived or the wait is over."""
        needed = math.floor(when / self.cycle + 1e-9)
        usable = sorted((s for s in self.sets if s.index <= needed), key=lambda s: s.index)
        if usable and usable[-1].index == needed:
            return usable[-1]
        if tau < when + WAIT_CYCLES * self.cycle:
            return None
        return usable[-1] if usable else (self.sets[0] if self.sets else None)

    def _sample(self, tau: float, problem) -> None:
        when = self.next_sample
        if problem:
            self.next_sample = when + self.cycle  # look again at the next feedback cycle
            return
        feedback = self._feedback_for(when, tau)
        if feedback is None:
            return  # waiting for the set
        if self.lanes is not None:
            if not self.lanes.ready(when) and tau < when + WAIT_CYCLES * self.cycle:
                return  # waiting for the lane set due
        try:
            state = self._predict(feedback, when)
            decision = self.controller.step(state)
        except ModelDomainError as error:
            if self.requesting:
                self._drop(tau, "model_domain_error", str(error))
            self.next_sample = when + self.cycle
            return
        self.node.send_commands(when, decision.delta, decision.beta)
        sent = self._clock_now() - self.anchor
        # a sample decided a cycle or more late (its set was lost) is repeated a cycle after it, not at once
        self.node.next_cyclic += math.floor((tau - when) / self.node.cycle + 1e-9) * self.node.cycle
        self._commanded(when, decision.delta, decision.beta)
        if not self.requesting:
            if self.sample > 0:
                self.resumes += 1
                self.trace.event(tau, "info", "ecu: request resumed, feedback valid again")  # events in time order
            self.requesting = True
        row = self.trace.record_step(when, self.sample, state, decision.delta, decision.beta)
        self.node.send_status(when, {"cost": decision.cost["total"], "dt": decision.dt,
                                     "solver_status": STATUS_NAMES.index(decision.status),
                                     "lane_departure_warning": row["lane_departure_warning"],
                                     "collision_warning": row["collision_warning"], "tlc": row["tlc"],
                                     "ttc": row["ttc"], "obstacle_clearance": row["obstacle_clearance"]})
        latency, lateness = sent - feedback.arrival, sent - when
        self.latency.add(latency)
        self.latency_jitter.follow(latency)
        self.send_lateness.add(lateness)
        self.jitter.follow(lateness)
        self.trace.record_sample(when, self.sample, decision, min(decision.dt, self.scenario.t_end - when))
        self.sample += 1
        self.next_sample = when + decision.dt
        self.controller.prepare()  # the next sample's work that needs no feedback, while none is due

    def _follow(self, road) -> None:
        """Steer on a new road as its lane set is matched, not at the sample that needs it: the
        controller made anew on it with its warm start and its next sample prepared (2-3 ms for
        the MPC, which a sample due 7 ms after a lane set's arrival no longer waits for; `step`
        would prepare as much itself), the rows measured on it."""
        memory = self.controller.warm_start()
        self.controller = make_controller(replace(self.scenario, road=road))
        self.controller.restore_warm_start(memory)
        self.controller.prepare()
        self.trace.use_road(road)
        self.road = road

    def _commanded(self, t: float, delta: float, beta: float) -> None:
        """Note a command given at bus time t, forgetting those no kept feedback set needs."""
        self.commands.append((t, delta, beta))
        oldest = self.sets[0].index * self.cycle if self.sets else t
        while len(self.commands) > 1 and self.commands[1][0] <= oldest:
            self.commands.popleft()

    def _clock_now(self) -> float:
        return self.network.clock.now() if self.realtime else self._now

    def _predict(self, feedback: FeedbackSet, when: float) -> np.ndarray:
        """The set's state advanced to `when` under the commands given since (held piecewise)."""
        state = feedback.state
        t = feedback.index * self.cycle
        if when <= t:
            return state
        for k, (start, delta, beta) in enumerate(self.commands):
            end = self.commands[k + 1][0] if k + 1 < len(self.commands) else math.inf
            a, b = max(start, t), min(end, when)
            if b - a > 1e-12:
                state = simulate_hold(state, delta, beta, b - a, self.scenario.vehicle, self.scenario.step)
        return state

    def report(self) -> dict:
        feedback = self.input.report
        return {"bus": self.network.spec,
                "frames_sent": self.network.sent, "frames_received": self.network.received,
                "feedback_accepted": feedback.accepted, "feedback_lost": feedback.lost_frames,
                "feedback_rejected": dict(feedback.rejected), "ignored": feedback.ignored,
                "feedback_sets_refused": self.refused_sets,
                "request_drops": dict(self.drops), "request_resumes": self.resumes,
                "missed_cycles": self.missed_cycles, "lane_from": "scenario" if self.lanes is None else "bus",
                **(self.lanes.report() if self.lanes is not None else {}),
                "samples": self.sample, **timing_figures(self)}


def _warm_up_road(scenario):
    """A straight lane at the scenario's start with a box and a detour 30 m ahead, for the
    controller before the first lane set (it loads the kernels, those of the obstacles too; the
    file's road is not read)."""
    state = scenario.initial_state
    lane = LaneSet(0.0, 0.0, 0.0, 0.0, 0.0, DEFAULT_LANE_WIDTH, box=(30.0, -1.0, -1.5, 2.0),
                   detour=(28.0, 34.0, 0.3, "smooth"))
    return LaneMap().update(lane, (state[X], state[Y], state[PSI]))


def timing_figures(core: EcuCore) -> dict:
    """Latency (feedback set complete -> command out), command lateness and period jitter, and the
    part of the jitter the ECU adds (successive latency differences; the rest comes with the
    feedback's arrival) [ms]."""
    if not core.realtime:
        return {}
    return {"state_to_command_latency_ms": core.latency.figures(),
            "command_lateness_ms": core.send_lateness.figures(),
            "command_period_jitter_ms": core.jitter.figures(),
            "latency_jitter_ms": core.latency_jitter.figures(),
            "cyclic_frame_lateness_ms": core.node.cyclic_lateness.figures()}

def run_ecu(scenario, options, sinks=(), progress=None) -> RunResult:
    """Run the ECU on `options.bus` until the scenario's end in bus time, a stop or a failure."""
    started = time.perf_counter()
    trace = Trace(scenario, sinks)
    clock = NodeClock(options.time_scale)
    bus = NodeBus(options.bus, options.directory, clock)
    secoc = SecOcSender(options.secoc_key, FrameCodec()) if options.secoc_key else None
    core = EcuCore(scenario, bus, trace, options.limits, secoc, lane_from=options.lane_from)
    status, message = COMPLETED, f"ran {scenario.t_end} s of bus time"
    try:
        core.warm_up()
        trace.event(0.0, "info", f"ecu: scenario {scenario.name} ({scenario.kind}), road from the "
                             f"{options.lane_from}, listening on {options.bus}")
        options.ready()
        if (refused := raise_priority()) is not None:
            trace.event(0.0, "warn", f"ecu: {refused}")
        with no_collector_pauses():
            clock.start()
            _serve(core, bus, clock, options, progress)
    except KeyboardInterrupt as signal:
        t = core.wall_time() if core.anchor is not None else 0.0
        status, message = INTERRUPTED, interrupted_message(signal, t)
        trace.event(t, "warn", f"ecu: {message}")
    except CanError as error:
        status, message = CAN_ERROR, str(error)
        trace.event(0.0, "error", message)
    finally:
        bus.close()
    trace.event(core.next_sample, "info", f"ecu: scenario {scenario.name} ended: {status}")
    return RunResult(replace(scenario, road=core.road), trace, status, message, time.perf_counter() - started,
                     {"ecu": core.report()})


def _serve(core: EcuCore, bus, clock: NodeClock, options, progress) -> None:
    waited_from = time.perf_counter()
    flushed = 0
    while not core.finished:
        interrupt.check()
        deadline = core.next_deadline()
        if core.waiting and time.perf_counter() - waited_from > options.feedback_wait:
            refused = f" ({core.refused_sets} refused: E2E counters apart)" if core.refused_sets else ""
            what = "feedback set" if core.anchor is None else "lane set (--lane-from bus)"
            raise CanError(f"no complete {what} on {options.bus} within {options.feedback_wait:g} s{refused}")
        timeout = min(clock.remaining(deadline) - SPIN, 0.1) if math.isfinite(deadline) else 0.1
        taken = _take_queued(core, bus, clock, bus.recv(max(0.0, timeout)))
        if not taken and math.isfinite(deadline):
            clock.wait_until(deadline)
        core.service(clock.now())
        bus.write_log()
        if core.sample >= flushed + 64:
            flushed = core.sample
            bus.flush()
            if progress is not None:
                progress(min(core.next_sample / core.scenario.t_end, 1.0))


def _take_queued(core: EcuCore, bus, clock: NodeClock, frame) -> int:
    """Take `frame` and every frame queued behind it (up to MAX_QUEUED_FRAMES), each at its
    arrival (the stale timers and the latency count from there), before `service` judges the
    feedback: an ECU stalled 150 ms took one frame, then judged the others' messages stale."""
    taken = 0
    while frame is not None:
        core.take(frame, clock.arrival(frame.timestamp))
        taken += 1
        frame = bus.recv(0.0) if taken < MAX_QUEUED_FRAMES else None
    return taken


class _Recorder:
    """The network of a replayed ECU: keeps the frames it sends."""

    spec = "replay"

    def __init__(self):
        self.frames = []
        self.received = 0

    @property
    def sent(self) -> int:
        return len(self.frames)

    def transmit(self, node, name, frame, t) -> None:
        self.frames.append((t, frame))


def replay(scenario, frames, sinks=(), time_scale: float = 1.0, lane_from: str = "scenario") -> tuple[EcuCore, list]:
    """Feed an ECU recorded frames (an iterable of can.Message with timestamps, e.g. a plant's
    frames.log through can.LogReader; recorded with `time_scale`) at their recorded times, open
    loop, without waiting: returns the ECU and the frames it sent, as (bus time, frame)."""
    recorder = _Recorder()
    core = EcuCore(scenario, recorder, Trace(scenario, sinks), realtime=False, lane_from=lane_from)
    core.warm_up()  # as a live ECU starts: the same first sample
    start = None
    for frame in frames:
        start = frame.timestamp if start is None else start
        t = (frame.timestamp - start) / time_scale
        while core.next_deadline() <= t and not core.finished:
            core.service(core.next_deadline() + REPLAY_STEP)
        recorder.received += 1
        core.take(frame, t)
        core.service(t)
    while not core.waiting and math.isfinite(core.next_deadline()) and not core.finished:
        core.service(core.next_deadline() + REPLAY_STEP)
    return core, recorder.frames
