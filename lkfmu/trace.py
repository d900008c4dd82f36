"""What a run records: one row per base step (plant) and one per controller sample.

`Trace` derives every logged quantity from the state and command in one place, so that the
in-process simulation and the FMU co-simulation record exactly the same columns. Rows are
passed on to sinks (CSV writers, the Rerun recorder) as they come, so that a run cut short
still leaves everything logged up to then, and kept in compact column tables
(`lkfmu.columns`: blocks on disk), so that a long run's memory stays flat.
"""

import math
from dataclasses import replace
from typing import Protocol

import numpy as np

from lkfmu.columns import BOOL, INT, STR, ColumnTable
from lkfmu.control import Decision
from lkfmu.risk import RiskMonitor
from lkfmu.scenario import Scenario
from lkfmu.vehicle import slip_angles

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
    def add_step(self, row: dict) -> None: ...
    def add_sample(self, row: dict) -> None: ...
    def event(self, time: float, level: str, text: str) -> None: ...


class Trace:
    """The rows of one run, passed to sinks as they come and kept in column tables (`steps`,
    `samples`: sequences of row dicts; `column` reads one column)."""

    def __init__(self, scenario: Scenario, sinks=()):
        self.scenario = scenario
        self.sinks = list(sinks)
        self.steps = ColumnTable(STEP_COLUMNS, STEP_KINDS)
        self.samples = ColumnTable(SAMPLE_COLUMNS, SAMPLE_KINDS)
        self.events: list[tuple[float, str, str]] = []
        self._risk = RiskMonitor(scenario.road, scenario.vehicle, scenario.tlc_warning,
                                 scenario.ttc_warning)
        self._u = None
        self._was = {"lane": False, "collision": False, "alpha_front": False, "alpha_rear": False}

    def use_road(self, road) -> None:
        """Measure the rows from now on against `road` (an ECU that rebuilds its road from the
        camera's lane set, lkfmu.lane_road); the box clearances start again with its boxes."""
        self.scenario = replace(self.scenario, road=road)
        self._risk = RiskMonitor(road, self.scenario.vehicle, self.scenario.tlc_warning, self.scenario.ttc_warning)
        self._u = None

    def record_step(self, time: float, sample: int, state, delta: float, beta: float) -> dict:
        """Derive and record the step row of a plant state under the applied command."""
        x, y, psi, vx, vy, r = map(float, state)
        self._u, deviation, heading = self.scenario.road.ideal_line.project(x, y, self._u)
        course = psi + math.atan2(vy, vx)
        alpha_front, alpha_rear = slip_angles(vx, vy, r, delta, self.scenario.vehicle) if vx != 0 else (0.0, 0.0)  # at rest
        risk = self._risk.assess((x, y, psi, vx, vy, r))
        row = {"time": time, "sample": sample, "X": x, "Y": y, "psi": psi, "vx": vx, "vy": vy, "r": r,
               "speed": math.hypot(vx, vy), "delta": delta, "beta": beta,
               "alpha_front": alpha_front, "alpha_rear": alpha_rear,
               "lateral_deviation": deviation,
               "heading_error": math.remainder(course - heading, 2 * math.pi),
               "tlc": risk.tlc, "ttc": risk.ttc, "obstacle_clearance": risk.obstacle_clearance,
               "lane_clearance": risk.lane_clearance, "cog_offset": risk.cog_offset,
               "lane_departure_warning": risk.lane_departure_warning,
               "collision_warning": risk.collision_warning}
        self.steps.append(row)
        for sink in self.sinks:
            sink.add_step(row)
        self._edge_events(time, risk, row)
        return row

    def record_sample(self, time: float, sample: int, decision: Decision, dt_applied: float) -> dict:
        """Record one controller sample."""
        row = {"time": time, "sample": sample, "delta": decision.delta, "beta": decision.beta,
               "dt": decision.dt, "dt_applied": dt_applied, "cost": decision.cost["total"],
               **{f"cost_{k}": decision.cost[k] for k in ("position", "orientation", "speed", "slip")},
               "alpha_front_predicted": decision.alpha_front,
               "alpha_rear_predicted": decision.alpha_rear, "iterations": decision.iterations,
               "evaluations": decision.evaluations, "status": decision.status,
               "solve_time": decision.wall_time}
        self.samples.append(row)
        for sink in self.sinks:
            sink.add_sample(row)
        for level, text in decision.events:
            self.event(time, level, text)
        return row

    def event(self, time: float, level: str, text: str) -> None:
        """A text event (start, end, violations, faults), level "info", "warn" or "error"."""
        self.events.append((time, level, text))
        for sink in self.sinks:
            sink.event(time, level, text)

    def _edge_events(self, time, risk, row) -> None:
        """Events where a condition begins: lane departure, collision, slip beyond the penalty limit."""
        limit = self.scenario.controller.cost.slip_limit
        now = {"lane": risk.lane_clearance < 0, "collision": risk.obstacle_clearance < 0,
               "alpha_front": abs(row["alpha_front"]) > limit, "alpha_rear": abs(row["alpha_rear"]) > limit}
        if now["lane"] and not self._was["lane"]:
            self.event(time, "warn", f"lane departure: footprint {-risk.lane_clearance:.3f} m beyond the lane edge")
        if now["collision"] and not self._was["collision"]:
            self.event(time, "error", f"collision: footprint overlaps an obstacle by {-risk.obstacle_clearance:.3f} m")
        for key, axle in (("alpha_front", "front"), ("alpha_rear", "rear")):
            if now[key] and not self._was[key]:
                self.event(time, "warn", f"constraint: {axle} slip angle {row[key]:.4f} rad beyond the "
                                         f"penalty limit {limit:.4f} rad")
        self._was = now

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
