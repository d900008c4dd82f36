"""Nonlinear MPC: warm-started real-time iterations (Gauss-Newton SQP) on the Frenet model.

Each sample (every `period`) is a real-time iteration in two phases (Diehl, Bock, Schloeder
2005). The preparation (`prepare`, between samples) shifts the last plan by one period (the
warm start), starts it at the state the held command predicts, linearises the shooting
intervals around it, condenses the QP, factorises its Hessian and solves it there. The
feedback (`step`) maps the measured state onto the centre line, moves the QP to it
(`feedback_qp`: affine in the difference) and solves it (the prepared solution moved with it
while its active set stays, `qp.predicted_solution`); the first interval's command is held for
the period. A QP that fails (not solved, non-finite data) or a plan that leaves the model's
domain keeps the shifted plan: its first command is sent, status "fallback". Deterministic:
no wall-clock limits inside, and the same commands whether `prepare` was called between samples
or `step` prepared for itself. Each phase is one compiled kernel (`rti`) over arrays allocated
once per controller.
"""

import math
import time
from dataclasses import dataclass, fields

import numpy as np

from lkfmu._jit import entry_point
from lkfmu.control.base import (BRAKING_TO_STOP, COST_COMPONENTS, CONVERGED, FALLBACK, MAX_ITERATIONS, STATUS_NAMES,
                                Decision, check_state)
from lkfmu.control.mpc.config import MpcConfig
from lkfmu.control.mpc.frenet import EPSI, N_INPUTS, N_STATES, OK, OUT_OF_DOMAIN, U, global_to_frenet, held_rollout
from lkfmu.control.mpc.obstacles import ObstacleSides
from lkfmu.control.mpc.qp import N_SLACKS, row_counts
from lkfmu.control.mpc.rti import (HEADER, IN_DENSE, IN_LENGTH, IN_LANE, IN_OBSTACLES, IN_PER_BETA, IN_STEPS,
                                   NOT_STEERABLE, STEP_TOLERANCE, WORKSPACE, command_in, complete_in,
                                   condense, feedback, finish, shift_plan, shift_states, steerable, workspace)
from lkfmu.control.mpc.speed_profile import SpeedProfile
from lkfmu.control.mpc.stopping import NoPassageBrake
from lkfmu.passage import lane_allowance
from lkfmu.road import Road

MAX_QP_STEPS = 2000  # active-set steps of a QP before it counts as failed

_FLOAT = np.dtype(np.float64)
_STRIDES = (_FLOAT.itemsize,)  # a vector's, contiguous
_COST_KEYS = COST_COMPONENTS + ("total",)
_SOLVED = frozenset((CONVERGED, MAX_ITERATIONS))  # `rti.command_in`'s statuses that give the command
EXPECTED_TOLERANCE = 0.05  # a first state further from the expected one (any component) is prepared anew


class _Shift:
    """The plan's nodes moved on by one period, with the interpolation worked out once: states
    interpolated linearly between the old nodes (as np.interp, to the bit; held beyond the
    horizon), inputs those in force at each new interval's midpoint."""

    def __init__(self, times: np.ndarray, period: float):
        shifted = times + period
        midpoints = 0.5 * (shifted[:-1] + shifted[1:])
        self.inputs = np.minimum(np.searchsorted(times, midpoints, side="right") - 1, len(times) - 2)
        self.inside = np.flatnonzero(shifted < times[-1])
        self.node = np.searchsorted(times, shifted[self.inside], side="right") - 1
        self.span = times[self.node + 1] - times[self.node]
        self.offset = shifted[self.inside] - times[self.node]

    def states(self, xs: np.ndarray) -> np.ndarray:
        return shift_states(xs, self.inside, self.node, self.span, self.offset, np.empty_like(xs))


class _Outputs:
    """A sample's result arrays: the plan (states (N+1, 6), inputs (N, 2)), the command and the
    state it leads to (Frenet, global); allocated with the preparation, so that the feedback
    phase allocates none."""

    def __init__(self, shape):
        self.xs, self.us = np.empty(shape), np.empty((shape[0] - 1, N_INPUTS))
        self.command, self.predicted, self.predicted_global = np.empty(N_INPUTS), np.empty(N_STATES), np.empty(N_STATES)
        self.arrays = self.xs, self.us, self.command, self.predicted, self.predicted_global  # `rti.complete_in`'s order


@dataclass
class _Condensed:
    """A QP condensed around the plan (xs, us), whose first node xs[0] the measurement will be
    compared with; its data are in the controller's arrays. `finite` False: no QP to solve
    (the plan left the model's domain, or the data are not finite). `outputs`: the sample's;
    `complete_args`: the arguments of `rti.complete_in` but the status and whether it
    finishes, and `decision` (its command not filled in yet), where `prepare` made them for the
    one-kernel feedback (`rti.command_in` reads the rest from the controller's buffer): the
    feedback phase makes no object but the tuple of the kernel's results."""

    xs: np.ndarray
    us: np.ndarray
    ideal_u: np.ndarray | None = None
    finite: bool = False
    complete_args: tuple | None = None
    decision: Decision | None = None

    def __post_init__(self):
        self.outputs = _Outputs(self.xs.shape)


_COMPLETED = ("cost", "alpha_front", "alpha_rear", "predicted_state")  # what `_Commanded` has once made whole


class _Commanded(Decision):
    """The Decision of a prepared sample, returned as soon as its command is known: the cost,
    the slip angles and the predicted state, which the command does not need, are computed at
    their first read or at the controller's next call (`MpcController._complete`), whichever
    comes first; the same values as where they are computed before `step` returns. Pickled and
    copied as a Decision."""

    def __getattr__(self, name):  # a field not in the instance yet
        if name not in _COMPLETED or "_controller" not in self.__dict__:
            raise AttributeError(name)
        self.__dict__["_controller"]._complete()
        return self.__dict__[name]

    def __reduce__(self):
        return Decision, tuple(getattr(self, field.name) for field in fields(Decision))


def _near(x, expected) -> bool:
    """Within EXPECTED_TOLERANCE in every Frenet component (heading difference wrapped)."""
    difference = x - expected
    difference[EPSI] = math.remainder(difference[EPSI], 2.0 * math.pi)
    return bool(np.all(np.abs(difference) <= EXPECTED_TOLERANCE))


class MpcController:
    """The NMPC on a road; call `step(state)` every `config.period` seconds."""

    @classmethod
    def from_scenario(cls, scenario) -> "MpcController":
        return cls(scenario.mpc, scenario.road, lane_allowance(scenario.data["evaluation"]))

    def __init__(self, config: MpcConfig, road: Road, lane_allowance: float = 0.0, reference: bool = False):
        """`lane_allowance`: how far the footprint may leave the lane (the scenario's criterion)
        when the MPC judges whether a box leaves room to pass; `reference`: solve each QP with the
        reference solver (`dense_qp.solve_qp`: H factorised in the feedback, the bounds as dense
        rows), for benchmarks and tests; the same decisions."""
        self.config = config
        self.road = road
        self._centre = road.centre.arrays
        self._ideal = road.ideal_line.arrays
        p = config.vehicle
        self.lengths = np.array(config.interval_lengths)
        self.times = np.concatenate([[0.0], np.cumsum(self.lengths)])
        self._taus = np.concatenate([[config.period], self.lengths[:-1]])
        (d_min, d_max), (b_min, b_max) = config.delta_bounds, config.beta_bounds
        self._speed_profile = SpeedProfile(self._centre, config.vmax, p.mu, config.lateral_acceleration_fraction,
                                           config.braking_fraction)
        self._lane_bound = 0.5 * road.lane_width - config.lane_margin
        spans = (d_max - d_min, b_max - b_min)
        rates = (config.steering_rate_limit, config.braking_rate_limit)
        # slew rows only where the limit can bind inside the bounds
        self._rate_pairs = np.array([(k, j) for k in range(1, config.intervals) for j in range(2)
                                     if rates[j] * self._taus[k] < spans[j]], dtype=np.int64).reshape(-1, 2)
        self._stop = NoPassageBrake(road, config, lane_allowance)  # hooks: _condensed, step
        self._obstacles = ObstacleSides(self._stop.rooms, p, config.obstacle_margin)
        n_int = config.intervals
        self._n = N_INPUTS * n_int + N_SLACKS
        self._m = row_counts(n_int, 2 * len(self._rate_pairs), self._obstacles.any)
        # no memory between solves but the factor of the prepared QP's H: a restored warm start continues exactly
        self.reference = reference
        # the kernels' working set, allocated once (about 130 kB at N = 20): views of one buffer
        sizes = (n_int, self._m, len(self._centre.breaks), len(self._speed_profile.u))
        self._buffer = np.zeros(workspace(np.empty(0), *sizes)[-1])
        self._buffer[:HEADER] = sizes
        self._arrays = dict(zip(WORKSPACE, workspace(self._buffer, *sizes)), sides=np.zeros(n_int + 1, dtype=np.int64))
        arr = self._arrays
        for key, value in zip(("breaks", "cx", "cy", "stations", "speeds"), (*self._centre, self._speed_profile.u,
                                                                             self._speed_profile.speed)):
            arr[key][:] = value  # `rti.command_in`'s copies
        self._limits, self._geometry, self._weights = arr["limits"], arr["geometry"], arr["weights"]
        self._limits[:] = (d_min, d_max, b_min, b_max, config.steering_rate_limit, config.braking_rate_limit,
                           config.slip_limit)
        self._command_bounds = arr["command_bounds"]  # (delta, beta): lower, upper
        self._command_bounds[:] = self._limits[[[0, 2], [1, 3]]]
        self._slew = arr["slew"]  # largest change of the held command
        self._slew[:] = config.period * self._limits[4:6]
        self._weights[:] = (config.w_lateral, config.w_heading, config.w_speed, config.w_steering_rate,
                            config.w_braking_rate, config.w_terminal_lateral, config.w_terminal_heading,
                            config.slack_linear, config.slack_quadratic)
        self._geometry[:] = p.lf, p.lr, p.lf + p.front_overhang, p.lr + p.rear_overhang, 0.5 * p.wt, 0.0, 0.0
        self.profile = {"preparation": 0.0, "feedback": 0.0}
        self._shift = _Shift(self.times, config.period)
        shift, obstacles = self._shift, self._obstacles
        self._condense_args = (  # the kernels' fixed arguments, in their order
            arr["feedback_in"], self.lengths, self._taus, config.predict_step, self._centre, self._ideal, config.vehicle, self._weights,
            self._limits, self._geometry, self._lane_bound, obstacles.table, obstacles.reach, self._speed_profile.u,
            self._speed_profile.speed, self._rate_pairs, obstacles.any, self._stop.per_beta, not reference,
            *(arr[key] for key in ("ends", "a", "b", "errors", "error_jac", "sides", "bounds", "speed_ref", "h", "g", "c",
                                   "rhs", "lower", "upper", "r0", "rj", "r_dx0", "c_dx0", "g_dx0", "gm", "cm", "phi",
                                   "linv", "work", "lam", "z", "sens_x", "sens_u")))
        self._one_call = config.max_iterations == 1  # the feedback in two kernels (`rti.command_in`, `complete_in`)
        self._command, self._complete_kernel, self._condense_kernel, self._shift_kernel = (command_in, complete_in,
                                                                                          condense, shift_plan)
        self._shift_args = shift.inside, shift.node, shift.span, shift.offset, shift.inputs
        fixed = arr["feedback_in"]
        fixed[[IN_LANE, IN_OBSTACLES, IN_DENSE, IN_STEPS, IN_LENGTH, IN_PER_BETA]] = (
            self._lane_bound, obstacles.any, reference, MAX_QP_STEPS, self.lengths[0], self._stop.per_beta)
        self._complete_fixed = (config.vehicle, *self._shift_args, self._buffer, config.period, config.predict_step,
                                self.lengths)
        self._pending = None  # a sample whose command is out and its Decision not whole yet: `_complete`
        self.reset()

    # -- memory ------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the plan: the next sample starts from zero command."""
        if self._pending is not None:
            self._complete()
        self._xs = None  # plan: node states (N+1, 6) and inputs (N, 2) from the last sample
        self._us = None
        self._u_prev = np.zeros(N_INPUTS)  # the command being held
        self._line_u = None  # centre-line parameter of the last state (projection warm start)
        self._ideal_u = None
        self._predicted = None  # the state the held command leads to, in the Frenet frame
        self._cost = dict.fromkeys(COST_COMPONENTS + ("total",), 0.0)  # of the plan being followed
        self._prepared = None  # the next sample's _Condensed, once `prepare` has run
        self._stop.reset()

    def warm_start(self) -> dict:
        """The plan and the held command as plain data."""
        if self._pending is not None:
            self._complete()
        return {"xs": None if self._xs is None else self._xs.tolist(),
                "us": None if self._us is None else self._us.tolist(),
                "u_prev": self._u_prev.tolist(), "line_u": self._line_u,
                "ideal_u": None if self._ideal_u is None else self._ideal_u.tolist(),
                "predicted": None if self._predicted is None else self._predicted.tolist(),
                "cost": dict(self._cost), "stop": self._stop.memory()}

    def restore_warm_start(self, memory: dict) -> None:
        if self._pending is not None:
            self._complete()
        self._xs = None if memory["xs"] is None else np.array(memory["xs"], dtype=float)
        self._us = None if memory["us"] is None else np.array(memory["us"], dtype=float)
        self._u_prev = np.array(memory["u_prev"], dtype=float)
        self._line_u = None if memory["line_u"] is None else float(memory["line_u"])
        self._ideal_u = None if memory["ideal_u"] is None else np.array(memory["ideal_u"], dtype=float)
        predicted = memory.get("predicted")  # None in a state saved before the preparation split
        self._predicted = None if predicted is None else np.array(predicted, dtype=float)
        self._cost = dict(memory["cost"])
        self._stop.restore(memory.get("stop"))  # absent in a state saved before the brake
        self._prepared = None

    # -- the sample --------------------------------------------------------------------------
    def prepare(self, expected_state=None) -> None:
        """The real-time iteration's preparation for the next sample: the plan shifted by one
        period from the predicted state, linearised and condensed (call it between samples).
        With no plan yet, around `expected_state` (global) if given: a first sample that starts
        there then only solves the QP."""
        if self._pending is not None:
            self._complete()
        if self._prepared is not None:
            return
        if self._us is not None and self._predicted is not None:
            self._prepared = condensed = self._condensed(*self._shifted_plan(self._predicted))
            if self._one_call and self._line_u is not None:  # the feedback's arguments, made ahead of it
                condensed.complete_args = (condensed.xs, condensed.us, self._xs, self._us, self._u_prev,
                                           *self._complete_fixed, *condensed.outputs.arrays)
                condensed.decision = _Commanded.__new__(_Commanded)
                condensed.decision.__dict__ = {"delta": 0.0, "beta": 0.0, "dt": self.config.period, "iterations": 1,
                                               "evaluations": 0, "status": "", "wall_time": 0.0, "events": ()}
        elif self._us is None and expected_state is not None:
            self._prepared = self._condensed(*self._shifted_plan(self._frenet(check_state(expected_state))))

    def _frenet(self, state) -> np.ndarray:
        """A global state on the centre line (projection warm-started from the last one)."""
        u_guess = self._line_u if self._line_u is not None else self.road.centre.project(state[0], state[1])[0]
        return global_to_frenet(state, self._centre, float(u_guess))

    def step(self, state) -> Decision:
        """Decide the next period's command from `state` (raises ModelDomainError outside the
        model's domain)."""
        if not (type(state) is np.ndarray and state.dtype is _FLOAT and state.size == N_STATES
                and state.strides == _STRIDES):  # a contiguous (6,) float array, as the kernels take it
            state = np.ascontiguousarray(check_state(state))  # raises, naming what is wrong, unless only the type was
        started = feedback_started = time.perf_counter()
        if self._pending is not None or (self._us is not None and self._prepared is None):
            self.prepare()  # the pending sample made whole first
            feedback_started = time.perf_counter()
        condensed = self._prepared
        if condensed is not None and condensed.decision is not None:
            # prepared, one iteration: the feedback phase up to the command in one kernel (`rti.command_in`: the
            # check, the projection, the QP, the command), the rest (`rti.complete_in`: the new plan, its cost, the
            # predicted state) after the Decision is out, where it is first needed (`_complete`), or at once where
            # the plan decides the command (the no-passage brake, the shifted plan); the same results as phase by
            # phase. NOT_STEERABLE: nothing done, the check below raises
            status, steps, delta, beta, line_u, speed = self._command(state, self._buffer)
            commanded = time.perf_counter()
            if self._command is command_in:  # from now on without the dispatch: the arguments' types stay
                self._command = entry_point(command_in, (state, self._buffer))
            if status in _SOLVED and (not self._stop.rooms or self._stop.clear(line_u, speed)):
                # the command is out (no brake to decide); the rest in `_complete`
                decision = condensed.decision
                made = decision.__dict__  # a frozen dataclass's fields, written as its __init__ does
                made["delta"], made["beta"], made["evaluations"] = delta, beta, steps
                made["status"], made["wall_time"], made["_controller"] = STATUS_NAMES[status], commanded - started, self
                self._pending = decision, condensed, status, line_u, commanded - feedback_started
                return decision
            self.profile["feedback"] += commanded - feedback_started
            if status != NOT_STEERABLE:
                self._prepared = None
                if status != FALLBACK:
                    self._ideal_u = condensed.ideal_u
                plan = condensed.outputs
                alpha_front, alpha_rear, delta, beta, *costs = self._completed(status, condensed, not self._stop.rooms)
                cost = self._cost if status == FALLBACK else dict(zip(_COST_KEYS, costs))
                if self._stop.rooms:  # the no-passage brake decided in Python, then `finish`
                    return self._finished(self._arrays["x0"], plan.xs, plan.us, status, cost, 1, steps, started, plan)
                return self._decided(line_u, plan.xs, plan.us, plan, status, cost, delta, beta, alpha_front,
                                     alpha_rear, 1, steps, started, ())
        if not steerable(state):
            state = check_state(state)
        x0 = self._frenet(state)
        self._prepared = None
        if condensed is None or (self._us is None and not _near(x0, condensed.xs[0])):
            # no plan yet, and not started where expected: prepared around the measurement
            condensed = self._condensed(*self._shifted_plan(x0))
        status, evaluations, cost = FALLBACK, 0, None
        for iterations in range(1, self.config.max_iterations + 1):
            solution = self._solved(condensed, x0)
            if solution is None:
                status = FALLBACK
                break
            xs, us, qp_iterations, cost, largest = solution
            evaluations += qp_iterations
            status = CONVERGED if largest <= STEP_TOLERANCE else MAX_ITERATIONS
            if status == CONVERGED or iterations == self.config.max_iterations:
                break
            condensed = self._condensed(xs, us)
        if status == FALLBACK:  # follow the last plan; its cost stands (finite, for the bus)
            xs, us = self._shifted_plan(x0)
            cost = self._cost
        return self._finished(x0, xs, us, status, cost, iterations, evaluations, started, _Outputs(xs.shape))

    def _finished(self, x0, xs, us, status, cost, iterations, evaluations, started, out: "_Outputs") -> Decision:
        """The sample's Decision from its plan (xs, us): the no-passage brake decided, `rti.finish`
        (into `out`), the plan kept for the next sample."""
        events = self._stop.update(x0, xs, self._obstacles)  # no passage: brake to a stop
        braking = self._stop.active is not None
        if braking:
            status = BRAKING_TO_STOP
        # while braking the braking held; else no traction planned past the speed reference
        alpha_front, alpha_rear = finish(x0, xs, us, self._u_prev, self._command_bounds, self._slew,
                                         self.config.period, self.config.predict_step, self.lengths,
                                         self._speed_profile.u, self._speed_profile.speed, self._stop.per_beta,
                                         braking, self._stop.beta(x0) if braking else 0.0, status != FALLBACK,
                                         self._centre, self.config.vehicle, self._arrays["node_speeds"], out.command,
                                         out.predicted, out.predicted_global)
        delta, beta = out.command.tolist()
        return self._decided(float(x0[U]), xs, us, out, status, cost, delta, beta, float(alpha_front),
                             float(alpha_rear), iterations, evaluations, started, tuple(events))

    def _decided(self, line_u, xs, us, out: "_Outputs", status, cost, delta, beta, alpha_front, alpha_rear,
                 iterations, evaluations, started, events) -> Decision:
        """The sample's Decision from its plan (xs, us) and finished outputs (the command (delta,
        beta), the state it leads to), all kept for the next sample with the measurement's
        centre-line parameter line_u."""
        self._cost = cost
        self._xs, self._us, self._u_prev, self._predicted = xs, us, out.command, out.predicted
        self._line_u = line_u
        return Decision(delta=delta, beta=beta, dt=self.config.period, cost=dict(cost), alpha_front=alpha_front,
                        alpha_rear=alpha_rear, predicted_state=out.predicted_global, iterations=iterations,
                        evaluations=evaluations, status=STATUS_NAMES[status],
                        wall_time=time.perf_counter() - started, events=events)

    def _completed(self, status, condensed: _Condensed, with_finish: bool) -> tuple:
        """`rti.complete_in` after `rti.command_in` gave `status` on the prepared `condensed` (with
        `rti.finish` where no brake is to be decided): its outputs (slip angles, command, cost)."""
        started = time.perf_counter()
        args = (status, with_finish, *condensed.complete_args)
        result = self._complete_kernel(*args)
        self.profile["feedback"] += time.perf_counter() - started
        if self._complete_kernel is complete_in:  # from now on without the dispatch: the arguments' types stay
            self._complete_kernel = entry_point(complete_in, args)
        return result

    def _complete(self) -> None:
        """The pending sample made whole (`_completed`): its new plan, cost and predicted state,
        into its Decision, and the plan kept for the next sample, as `_decided` does."""
        decision, condensed, status, line_u, feedback_time = self._pending
        self._pending = None
        self.profile["feedback"] += feedback_time
        self._prepared = None
        self._ideal_u = condensed.ideal_u
        alpha_front, alpha_rear, _, _, *costs = self._completed(status, condensed, True)
        self._cost = dict(zip(_COST_KEYS, costs))
        plan = condensed.outputs
        self._xs, self._us, self._u_prev, self._predicted = plan.xs, plan.us, plan.command, plan.predicted
        self._line_u = line_u
        decision.__dict__.pop("_controller", None)
        decision.__dict__.update(cost=dict(self._cost), alpha_front=alpha_front, alpha_rear=alpha_rear,
                                 predicted_state=plan.predicted_global)

    def _shifted_plan(self, x0):
        """The last plan moved on by one period (inputs held, states interpolated), x0 first."""
        if self._us is None:  # no plan yet: hold the current command
            return self._rolled_out(x0, np.tile(self._u_prev, (self.config.intervals, 1)))
        xs, us = np.empty_like(self._xs), np.empty_like(self._us)
        args = (self._xs, self._us, x0, *self._shift_args, xs, us)
        self._shift_kernel(*args)
        if self._shift_kernel is shift_plan:  # from now on without numba's dispatch: the arguments' types stay
            self._shift_kernel = entry_point(shift_plan, args)
        return xs, us

    def _rolled_out(self, x0, us):
        """The plan of inputs `us` with the states of the model rolled out from x0."""
        xs = np.empty((self.config.intervals + 1, N_STATES))
        xs[0] = x0
        for k in range(self.config.intervals):
            xs[k + 1] = held_rollout(xs[k], us[k, 0], us[k, 1], self.lengths[k], self.config.predict_step,
                                     self._centre, self.config.vehicle)[1]
        return xs, us

    def _condensed(self, xs, us) -> _Condensed:
        """The QP of one Gauss-Newton iteration condensed around the plan (xs, us) (`rti.condense`)."""
        started = time.perf_counter()
        ideal_u = self._ideal_u.copy() if self._ideal_u is not None else xs[:, U].copy()
        status = self._condense(xs, us, ideal_u)
        if status == OUT_OF_DOMAIN:
            # the plan leaves the model's domain (it brakes to a stop within the horizon, vx <= 0):
            # start again from its steering without braking, rolled out
            xs, us = self._rolled_out(xs[0], np.column_stack([us[:, 0], np.maximum(us[:, 1], 0.0)]))
            status = self._condense(xs, us, ideal_u)
        self.profile["preparation"] += time.perf_counter() - started
        if status == OUT_OF_DOMAIN:
            return _Condensed(xs, us)
        return _Condensed(xs, us, ideal_u, status == OK)

    def _condense(self, xs, us, ideal_u) -> int:
        stop = self._stop
        held = stop.active is not None
        args = (xs, us, ideal_u, self._u_prev, held, stop.beta(xs[0]) if held else 0.0,
                0.0 if self._line_u is None else self._line_u)
        if not (xs.dtype is _FLOAT and us.dtype is _FLOAT and xs.flags.c_contiguous and us.flags.c_contiguous):
            return condense(*args, *self._condense_args)  # the entry point below takes these only
        status = self._condense_kernel(*args, *self._condense_args)
        if self._condense_kernel is condense:  # from now on without numba's dispatch: the arguments' types stay
            self._condense_kernel = entry_point(condense, args + self._condense_args)
        return status

    def _solved(self, condensed: _Condensed, x0):
        """The QP moved to the measurement x0 and solved (`rti.feedback`): (plan, QP steps, cost,
        largest input step), or None when there is none."""
        if not condensed.finite:
            return None
        arr = self._arrays
        started = time.perf_counter()
        new_xs, new_us = np.empty_like(condensed.xs), np.empty_like(condensed.us)
        solved, qp_iterations, largest = feedback(
            x0, condensed.xs, condensed.us, self._geometry, self._lane_bound, self._obstacles.any, self._limits,
            self._weights[7:], arr["feedback_in"], arr["rj"], arr["r0"], arr["r_dx0"], arr["c_dx0"], arr["g_dx0"],
            arr["h"], arr["g"], arr["c"], arr["rhs"], arr["lower"], arr["upper"], arr["gm"], arr["cm"], arr["phi"],
            arr["linv"], arr["work"], arr["lam"], arr["z"], arr["sens_x"], arr["sens_u"], arr["dx0"], new_xs, new_us,
            arr["cost"])
        self.profile["feedback"] += time.perf_counter() - started
        if not solved:
            return None
        self._ideal_u = condensed.ideal_u
        cost = dict(zip(COST_COMPONENTS + ("total",), arr["cost"].tolist()))
        return new_xs, new_us, int(qp_iterations), cost, largest
