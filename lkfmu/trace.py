"""What a run records: one row per base step (plant) and one per controller sample.

`Trace` derives every logged quantity from the state and command in one place, so that the
in-process simulation and the FMU co-simulation record exactly the same columns. Rows are
passed on to sinks (CSV writers, the Rerun recorder) in blocks: as they come, or, with
`batch_rows`, gathered over several samples (always before an event, and at `flush`), so that
a run cut short still leaves everything logged up to then; and kept in compact column tables
(`lkfmu.columns`: blocks on disk), so that a long run's memory stays flat.
"""

import math
from dataclasses import replace
from typing import Protocol

import numpy as np

from lkfmu.columns import BOOL, INT, STR, ColumnTable
from lkfmu.control import Decision
from lkfmu._jit import FREE, bind, kernel
from lkfmu.risk import FIGURES, RiskMonitor, figures_of
from lkfmu.road import LineArrays, project_point
from lkfmu.scenario import Scenario
from lkfmu.vehicle import params_of, params_vector, slip_angles

STEP_COLUMNS = (
    "time", "sample", "X", "Y", "psi", "vx", "vy", "r", "speed", "delta", "beta",
    "alpha_front", "alpha_rear", "lateral_deviation", "heading_error",
    "tlc", "ttc", "obstacle_clearance", "lane_clearance", "cog_offset",
    "lane_departure_warning", "collision_warning",
)
SAMPLE_COLUMNS = (
    "time", "sample", "delta", "beta", "dt", "dt_applied", "cost", "cost_position",
    "cost_orientation", "cost_speed", "cost_slip", "alpha_front_predicted", "alpha_rear_predicted",
    "iterations", "evaluations", "status", "solve_time",
)
STEP_KINDS = {"sample": INT, "lane_departure_warning": BOOL, "collision_warning": BOOL}
SAMPLE_KINDS = {"sample": INT, "iterations": INT, "evaluations": INT, "status": STR}
UNITS = {
    "time": "s", "X": "m", "Y": "m", "psi": "rad", "vx": "m/s", "vy": "m/s", "r": "rad/s",
    "speed": "m/s", "delta": "rad", "alpha_front": "rad", "alpha_rear": "rad",
    "lateral_deviation": "m", "heading_error": "rad", "tlc": "s", "ttc": "s",
    "obstacle_clearance": "m", "lane_clearance": "m", "cog_offset": "m", "dt": "s",
    "dt_applied": "s", "alpha_front_predicted": "rad", "alpha_rear_predicted": "rad",
    "solve_time": "s",
}


class Sink(Protocol):
    def add_steps(self, rows: np.ndarray) -> None: ...  # (n, STEP_COLUMNS) floats, booleans as 0/1
    def add_samples(self, rows: list[dict]) -> None: ...  # SAMPLE_COLUMNS and "step" (see record_sample)
    def event(self, time: float, level: str, text: str) -> None: ...


_COLUMN = {name: j for j, name in enumerate(STEP_COLUMNS)}
_RISK_START = _COLUMN[FIGURES[0]]  # the risk figures' columns, in order
_RISK_END = _RISK_START + len(FIGURES)
_LANE, _OBSTACLE = _COLUMN["lane_clearance"], _COLUMN["obstacle_clearance"]
_SPEED, _DELTA, _LINE = _COLUMN["speed"], _COLUMN["delta"], _COLUMN["alpha_front"]
# the kernel's row: time, sample, the state, ..., delta, beta, then alpha_front, alpha_rear, lateral_deviation, heading_error
assert STEP_COLUMNS[:8] == ("time", "sample", "X", "Y", "psi", "vx", "vy", "r")
assert STEP_COLUMNS[_DELTA:_DELTA + 2] == ("delta", "beta")
assert STEP_COLUMNS[_LINE:_LINE + 4] == ("alpha_front", "alpha_rear", "lateral_deviation", "heading_error")


class Trace:
    """The rows of one run, passed to sinks as they come and kept in column tables (`steps`,
    `samples`: sequences of row dicts; `column` reads one column). With `batch_rows`, rows
    wait until that many step rows have gathered, an event comes or `flush` is called."""

    def __init__(self, scenario: Scenario, sinks=(), batch_rows: int = 0):
        self.scenario = scenario
        self.sinks = list(sinks)
        self._steps = ColumnTable(STEP_COLUMNS, STEP_KINDS)
        self._samples = ColumnTable(SAMPLE_COLUMNS, SAMPLE_KINDS)
        self.events: list[tuple[float, str, str]] = []
        self._batch_rows = batch_rows
        self._step_blocks: list[np.ndarray] = []  # rows not yet in the tables and sinks
        self._sample_rows: list[dict] = []
        self._recorded = 0  # step rows recorded, waiting ones included
        self._values = params_vector(scenario.vehicle)
        self._was = np.zeros(4, dtype=bool)  # lane departure, collision, front and rear slip at the last row
        self.use_road(scenario.road)

    def use_road(self, road) -> None:
        """Measure the rows from now on against `road` (an ECU that rebuilds its road from the
        camera's lane set, lkfmu.lane_road); the box clearances start again with its boxes."""
        if road is not self.scenario.road:
            self.scenario = replace(self.scenario, road=road)
        self._risk = RiskMonitor(road, self.scenario.vehicle, self.scenario.tlc_warning, self.scenario.ttc_warning)
        self._u = None
        self._rows = bind(_rows_of, *self._risk.fixed_arguments(), *road.ideal_line.arrays, self._values,
                          self.scenario.controller.cost.slip_limit, self._was, *[FREE] * 10)  # the same objects

    def record_step(self, time: float, sample: int, state, delta: float, beta: float) -> dict:
        """Derive and record the step row of a plant state under the applied command."""
        values = self.record_steps(np.array([time], dtype=float), sample,
                                   np.asarray(state, dtype=float).reshape(1, 6), delta, beta)[0]
        row = dict(zip(STEP_COLUMNS, values.tolist()))
        row["sample"] = int(row["sample"])
        row["lane_departure_warning"] = bool(row["lane_departure_warning"])
        row["collision_warning"] = bool(row["collision_warning"])
        return row

    def record_steps(self, times: np.ndarray, sample: int, states: np.ndarray, delta: float, beta: float) -> np.ndarray:
        """Derive and record the step rows (n, STEP_COLUMNS) of successive plant states (n, 6) at
        `times` under one applied command, in one compiled call (the footprints' in another)."""
        rows = np.empty((len(states), len(STEP_COLUMNS)))
        if not len(rows):
            return rows
        line = self.scenario.road.ideal_line
        if self._u is None:
            self._u = line.nearest_sample(float(states[0, 0]), float(states[0, 1]))
        begins = np.empty((len(rows), len(self._was)), dtype=bool)
        risk_u, self._u, began = self._rows(*self._risk.state_arguments(states), times, float(sample), self._u,
                                            float(delta), float(beta), rows, begins)
        self._risk.advance(risk_u)
        rows[:, _SPEED] = list(map(math.hypot, states[:, 3].tolist(), states[:, 4].tolist()))
        self._recorded += len(rows)
        start = 0
        for k in np.flatnonzero(begins.any(axis=1)).tolist() if began else ():
            self._step_blocks.append(rows[start:k + 1])  # each row where a condition begins followed by its events
            start = k + 1
            self._edge_events(float(times[k]), begins[k], rows[k])
        if start < len(rows):
            self._step_blocks.append(rows[start:])
        if self._recorded - len(self._steps) >= self._batch_rows:
            self.flush()
        return rows

    def flush(self) -> None:
        """Hand the rows waiting to the tables and the sinks."""
        if self._sample_rows:
            samples, self._sample_rows = self._sample_rows, []
            for row in samples:
                self._samples.append(row)
            for sink in self.sinks:
                sink.add_samples(samples)
        if self._step_blocks:
            blocks, self._step_blocks = self._step_blocks, []
            rows = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
            self._steps.extend(rows)
            for sink in self.sinks:
                sink.add_steps(rows)

    @property
    def steps(self) -> ColumnTable:
        self.flush()
        return self._steps

    @property
    def samples(self) -> ColumnTable:
        self.flush()
        return self._samples

    def record_sample(self, time: float, sample: int, decision: Decision, dt_applied: float) -> dict:
        """Record one controller sample; the row handed to the sinks also holds "step", the
        index of the last step row recorded before it (0 before any)."""
        row = {"time": time, "sample": sample, "delta": decision.delta, "beta": decision.beta,
               "dt": decision.dt, "dt_applied": dt_applied, "cost": decision.cost["total"],
               **{f"cost_{k}": decision.cost[k] for k in ("position", "orientation", "speed", "slip")},
               "alpha_front_predicted": decision.alpha_front,
               "alpha_rear_predicted": decision.alpha_rear, "iterations": decision.iterations,
               "evaluations": decision.evaluations, "status": decision.status,
               "solve_time": decision.wall_time, "step": max(self._recorded - 1, 0)}
        self._sample_rows.append(row)
        if decision.events:
            for level, text in decision.events:
                self.event(time, level, text)
        elif not self._batch_rows:
            self.flush()
        return row

    def event(self, time: float, level: str, text: str) -> None:
        """A text event (start, end, violations, faults), level "info", "warn" or "error"; the
        rows waiting go to the sinks first."""
        self.flush()
        self.events.append((time, level, text))
        for sink in self.sinks:
            sink.event(time, level, text)

    def _edge_events(self, time: float, begins, row: np.ndarray) -> None:
        """Events of the conditions that begin at a row: lane departure, collision, slip beyond the penalty limit."""
        limit = self.scenario.controller.cost.slip_limit
        lane, collision, front, rear = begins.tolist()
        if lane:
            self.event(time, "warn", f"lane departure: footprint {-row[_COLUMN['lane_clearance']]:.3f} m "
                                     f"beyond the lane edge")
        if collision:
            self.event(time, "error", f"collision: footprint overlaps an obstacle by "
                                      f"{-row[_COLUMN['obstacle_clearance']]:.3f} m")
        for began, axle in ((front, "front"), (rear, "rear")):
            if began:
                self.event(time, "warn", f"constraint: {axle} slip angle {row[_COLUMN['alpha_' + axle]]:.4f} rad "
                                         f"beyond the penalty limit {limit:.4f} rad")

    def reached(self) -> float:
        """The time of the last step row recorded (0 before any): where a run cut short by a
        signal, the bus or an FMU's error ended, within a sample as well (Ctrl-C falls anywhere,
        the co-simulation's bus loop checks for a signal at each of its steps, a failed doStep of
        many steps gives those it took)."""
        steps = self.steps
        return steps[-1]["time"] if len(steps) else 0.0

    @property
    def box_clearances(self) -> list[float]:
        """The least clearance [m] from the footprint to each obstacle box over the steps (< 0: overlap)."""
        return [float(value) for value in self._risk.box_clearances]

    @property
    def n_steps(self) -> int:
        return len(self.steps)

    @property
    def n_samples(self) -> int:
        return len(self.samples)

    def column(self, name: str, table: str = "steps") -> np.ndarray:
        """One column as an array."""
        return (self.steps if table == "steps" else self.samples).column(name)


@kernel
def _rows_of(breaks, cx, cy, half, obstacles, least, tlc_warning, ttc_warning, line_breaks, line_cx, line_cy, values,
             limit, was, states, risk_u, corners, times, sample, u, delta, beta, rows, begins):
    """Per state (n, 6), its row of `rows`: the risk figures (`figures_of` of
    `RiskMonitor.fixed_arguments` and `state_arguments`, the first eight arguments and states,
    risk_u, corners); the time, sample, state and command, the slip angles (eqs. 8-9; zero at
    rest), the lateral deviation from the ideal line and the course's angle to the line's
    heading (wrapped to [-pi, pi] as `math.remainder` does), its closest point searched from the
    previous one's; and where lane departure, collision, front and rear slip beyond `limit`
    begin (`begins` (n, 4), against `was` (4,), updated). Returns the risk's last u, the line's
    last u and whether any began. The lines' arrays and the vehicle's `params_vector` come as
    arrays (numba converts a NamedTuple argument at every call, a few microseconds); the
    arguments up to `was` are a trace's own for its road (`Trace.use_road` binds them)."""
    risk_u = figures_of(breaks, cx, cy, half, obstacles, least, tlc_warning, ttc_warning, states, risk_u, corners,
                        rows[:, _RISK_START:_RISK_END])
    line, p = LineArrays(line_breaks, line_cx, line_cy), params_of(values)
    began = False
    for i in range(states.shape[0]):
        x, y, psi, vx, vy, r = states[i, 0], states[i, 1], states[i, 2], states[i, 3], states[i, 4], states[i, 5]
        rows[i, 0], rows[i, 1], rows[i, _DELTA], rows[i, _DELTA + 1] = times[i], sample, delta, beta
        rows[i, 2], rows[i, 3], rows[i, 4], rows[i, 5], rows[i, 6], rows[i, 7] = x, y, psi, vx, vy, r
        u, deviation, tx, ty = project_point(line, x, y, u)
        alpha_front, alpha_rear = slip_angles(vx, vy, r, delta, p) if vx != 0.0 else (0.0, 0.0)
        rows[i, _LINE], rows[i, _LINE + 1], rows[i, _LINE + 2] = alpha_front, alpha_rear, deviation
        rows[i, _LINE + 3] = _remainder((psi + math.atan2(vy, vx)) - math.atan2(ty, tx), 2 * math.pi)
        now = (rows[i, _LANE] < 0.0, rows[i, _OBSTACLE] < 0.0, abs(alpha_front) > limit, abs(alpha_rear) > limit)
        for k in range(4):
            begins[i, k] = now[k] and not was[k]
            began = began or begins[i, k]
            was[k] = now[k]
    return risk_u, u, began


@kernel
def _remainder(x, y):
    """`math.remainder(x, y)` of finite x and y > 0: CPython's operations in its order
    (`m_remainder` in Modules/mathmodule.c; fmod is exact), so the same double."""
    absx = abs(x)
    m = np.fmod(absx, y)
    c = y - m
    if m < c:
        r = m
    elif m > c:
        r = -c
    else:  # half-way: the even multiple
        r = m - 2.0 * np.fmod(0.5 * (absx - m), y)
    return math.copysign(1.0, x) * r
