"""The LaneKeepingController FMU model: Algorithm 1 behind FMI 2.0 co-simulation.

Inputs: the vehicle state. Outputs: the command (delta, beta), the sample length dt it chose and
the time the sample ends (`next_sample_time`), the cost and its components, the predicted slip
angles and state, the risk figures and the solver's figures.

Timing: a new sample is decided the first time the outputs are read (or doStep is called) at a
communication point at or after the end of the current sample, from the inputs set there; the
command is then held until `next_sample_time`. A master that steps exactly to
`next_sample_time` (as lkfmu's harness does; canHandleVariableCommunicationStepSize) realises
the paper's sample lengths exactly; a fixed-step master realises them to its step. The risk
figures of a sample are computed when one of them is first read (`assess`).

Inputs outside the model's domain (vx <= 0, a non-finite value) end the run with fmi2Discard,
except before the first sample: a master may step the controller before it propagated the
vehicle's state (fmpy.ssp gives every input 0 in its first step), so the first sample waits,
with delta = beta = 0 and a warning, for the first communication point with a valid state.
"""

import numpy as np

from lkfmu.control import STATUS_NAMES, make_controller
from lkfmu.errors import ModelDomainError
from lkfmu.fmu.model import WARNING, FmuModel, Variable, finite_or_large
from lkfmu.risk import RiskMonitor
from lkfmu.vehicle import STATE_NAMES, STATE_UNITS

NO_SAMPLE = -1
RISK_OUTPUTS = frozenset(("tlc", "ttc", "obstacle_clearance", "lane_clearance", "lane_departure_warning",
                          "collision_warning"))
UNASSESSED_SAMPLES = 4096  # assessed then, read or not: a run that never reads them keeps no more states
SAMPLE_TOLERANCE = 1e-9  # s: a communication point this close to the sample end starts the next one

OUTPUTS = {  # name: (kind, description)
    "delta": ("Real", "steering angle command [rad]"),
    "beta": ("Real", "braking ratio command, -1 full braking .. 1 full throttle [-]"),
    "dt": ("Real", "sample length chosen by the optimiser [s]"),
    "next_sample_time": ("Real", "time at which the current sample ends [s]"),
    "sample": ("Integer", "index of the current sample, -1 before the first [-]"),
    "cost": ("Real", "cost C at the end of the sample (eq. 25) [-]"),
    "cost_position": ("Real", "position component p1 ds^4 [-]"),
    "cost_orientation": ("Real", "orientation component p2 (1 - cos^2 theta)^2 [-]"),
    "cost_speed": ("Real", "speed component p3 (vmax - v)^2 [-]"),
    "cost_slip": ("Real", "slip penalty component [-]"),
    "alpha_front_predicted": ("Real", "front slip angle predicted at the sample end [rad]"),
    "alpha_rear_predicted": ("Real", "rear slip angle predicted at the sample end [rad]"),
    **{f"predicted.{name}": ("Real", f"{name} predicted at the sample end [{unit}]")
       for name, unit in zip(STATE_NAMES, STATE_UNITS)},
    "tlc": ("Real", "time to lane crossing at the sample start, 1e9 = not approaching [s]"),
    "ttc": ("Real", "time to collision with the nearest obstacle ahead, 1e9 = none [s]"),
    "obstacle_clearance": ("Real", "smallest footprint-obstacle distance, < 0 overlap, 1e9 = none [m]"),
    "lane_clearance": ("Real", "footprint distance to the nearer lane edge, < 0 outside [m]"),
    "lane_departure_warning": ("Boolean", "TLC below risk.tlc_warning or outside the lane"),
    "collision_warning": ("Boolean", "TTC below risk.ttc_warning"),
    "solver_status": ("Integer", "0 converged, 1 max iterations, 2 stalled, 3 no feasible point, 4 fallback (MPC: previous plan), -1 none"),
    "iterations": ("Integer", "solver iterations of the sample [-]"),
    "evaluations": ("Integer", "cost evaluations of the sample [-]"),
    "solve_time": ("Real", "wall time of the sample's optimisation [s]"),
}


class ControllerModel(FmuModel):
    model_name = "LaneKeepingController"
    description = ("Lane-keeping and collision-avoidance controller (Fahmy et al., Algorithm 1): "
                   "steering angle, braking ratio and sample length by receding optimisation")
    parameter_tables = ("vehicle", "road", "controller", "mpc", "simulation", "risk")
    with_obstacles = True

    def __init__(self, log, resources=None):
        super().__init__(log, resources)
        self.inputs = {name: 0.0 for name in STATE_NAMES}
        self.inputs["vx"] = 1.0
        self.outputs = {name: (0 if kind != "Real" else 0.0) for name, (kind, _) in OUTPUTS.items()}
        self.outputs.update(sample=NO_SAMPLE, solver_status=NO_SAMPLE, lane_departure_warning=False,
                            collision_warning=False)
        self.controller = None
        self.risk = None
        self.unassessed = []  # the sample states whose risk figures no one has read yet (`assess`)
        self.waiting = False  # the first sample waits for inputs in the domain (warned once)

    def signals(self) -> list[Variable]:
        inputs = [Variable(name, "Real", "input", f"vehicle state {name} [{unit}]",
                           lambda n=name: self.inputs[n],
                           lambda value, n=name: self.inputs.__setitem__(n, float(value)))
                  for name, unit in zip(STATE_NAMES, STATE_UNITS)]
        outputs = [Variable(name, kind, "output", description, lambda n=name: self.output(n))
                   for name, (kind, description) in OUTPUTS.items()]
        return inputs + outputs

    def start(self) -> None:
        self.controller = make_controller(self.scenario)
        s = self.scenario
        self.risk = RiskMonitor(s.road, s.vehicle, s.tlc_warning, s.ttc_warning)
        self.unassessed = []
        self.outputs["next_sample_time"] = self.time

    def load_kernels(self) -> None:
        """One sample and one risk assessment, then both forgotten (`start` built them)."""
        state = self.scenario.initial_state
        self.controller.step(state)
        self.controller.reset()
        self.risk.assess(state)
        self.risk.reset()

    def output(self, name: str):
        self.decide()
        if name in RISK_OUTPUTS and self.unassessed:
            self.assess()
        return self.outputs[name]

    def assess(self) -> None:
        """The risk figures of the samples decided since they were last read, in turn (the
        monitor searches each closest point from the last one's): the outputs show the latest.
        A master that never reads them (lkfmu's without a bus) does not pay for them."""
        for state in self.unassessed:
            risk = self.risk.assess(state)
        self.unassessed = []
        self.outputs.update({
            "tlc": finite_or_large(risk.tlc), "ttc": finite_or_large(risk.ttc),
            "obstacle_clearance": finite_or_large(risk.obstacle_clearance),
            "lane_clearance": risk.lane_clearance,
            "lane_departure_warning": risk.lane_departure_warning,
            "collision_warning": risk.collision_warning,
        })

    def decide(self) -> None:
        """Start a new sample from the current inputs if the current one has ended."""
        if self.controller is None or self.failure:
            return
        if self.time < self.outputs["next_sample_time"] - SAMPLE_TOLERANCE:
            return
        state = np.array([self.inputs[name] for name in STATE_NAMES])
        try:
            decision = self.controller.step(state)
        except ModelDomainError as error:
            if self.outputs["sample"] != NO_SAMPLE:
                self.fail(f"{self.model_name} at t = {self.time:.6f} s: input {error}")
            elif not self.waiting:
                self.waiting = True
                self.log(f"{self.model_name} at t = {self.time:.6f} s: no sample yet, input {error}; "
                         "delta = beta = 0 until the inputs are a state in the model's domain", WARNING)
            return
        self.unassessed.append(state)
        if len(self.unassessed) >= UNASSESSED_SAMPLES:
            self.assess()
        self.outputs.update({
            "delta": decision.delta, "beta": decision.beta, "dt": decision.dt,
            "next_sample_time": self.time + decision.dt, "sample": self.outputs["sample"] + 1,
            "cost": decision.cost["total"],
            **{f"cost_{k}": decision.cost[k] for k in ("position", "orientation", "speed", "slip")},
            "alpha_front_predicted": decision.alpha_front, "alpha_rear_predicted": decision.alpha_rear,
            **{f"predicted.{n}": float(v) for n, v in zip(STATE_NAMES, decision.predicted_state)},
            "solver_status": STATUS_NAMES.index(decision.status), "iterations": decision.iterations,
            "evaluations": decision.evaluations, "solve_time": decision.wall_time,
        })

    def do_step(self, current_time: float, step_size: float) -> bool:
        if self.failure:
            return self.fail(f"{self.model_name}: refusing doStep after an error: {self.failure}")
        self.time = current_time
        self.decide()
        if self.failure:
            return False
        self.time = current_time + step_size
        return True

    def dynamic_state(self) -> dict:
        if self.unassessed:  # the saved outputs are whole
            self.assess()
        return {"inputs": dict(self.inputs), "outputs": dict(self.outputs),
                "warm_start": self.controller.warm_start() if self.controller else None}

    def restore_dynamic_state(self, state: dict) -> None:
        self.inputs = dict(state["inputs"])
        self.outputs = dict(state["outputs"])
        self.unassessed = []
        if self.risk is not None:
            self.risk.reset()
        if self.controller is not None and state["warm_start"] is not None:
            self.controller.restore_warm_start(state["warm_start"])
