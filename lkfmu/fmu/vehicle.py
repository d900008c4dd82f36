"""The VehicleDynamics FMU model: the 3-DOF four-wheel vehicle (eqs. 1-13) as FMI 2.0 CS.

Inputs: steering angle and braking ratio, held over each communication step. Outputs: the
state, the speed, slip angles and tire-frame forces; in initialisation mode the state is the
`initial.*` parameters' as set so far (a master that propagates values before
fmi2ExitInitializationMode hands the controller the right first state). Each doStep integrates
in equal RK4 steps no longer than `simulation.step` (one compiled call for the nominal car); the
local String `step_states` holds the state after each of them (`encode_states`), for a master
that records every base step of a longer communication step. Braked below V_STOP (0.3 m/s) the
vehicle comes to rest and stays there (`lkfmu.vehicle.plant_step`: vx = vy = r = 0, position kept; the
tire outputs 0).
Leaving the model's domain otherwise (|beta| >= 1, a non-finite input) is logged as an error
naming the quantity and the step returns fmi2Discard, the state kept at the last valid value.
The car is the scenario's simulated one (lkfmu/offnominal.py): the `plant.*` and `actuators.*`
parameters set how it differs from the controller's [vehicle], and the `sensed.*` outputs are
the state through its `sensors.*` (what a controller should be given).
"""

import binascii
import math

import numpy as np

from lkfmu.errors import LkfmuError
from lkfmu.fmu.model import FmuModel, Variable
from lkfmu.offnominal import PlantModel, SensorModel
from lkfmu.scenario import INITIAL_FIELDS
from lkfmu.vehicle import STATE_NAMES, STATE_UNITS, at_rest, plant_step, plant_substeps, tire_state

STEP_STATES = "step_states"  # the local variable of the last doStep's states (`encode_states`)


def encode_states(states) -> str:
    """States (k, 6) as text: the hexadecimal digits of little-endian IEEE 754 doubles, row by
    row (exact, and cheap to write and read in every step)."""
    return np.ascontiguousarray(states, dtype="<f8").tobytes().hex()


def decode_states(text) -> np.ndarray:
    """The states (k, 6) of `encode_states`' text (str or ASCII bytes)."""
    data = binascii.unhexlify(text)
    return np.frombuffer(data, dtype="<f8").reshape(-1, len(STATE_NAMES))


TIRE_OUTPUTS = {
    "alpha_front": "slip angle of the front wheels (eq. 8) [rad]",
    "alpha_rear": "slip angle of the rear wheels (eq. 9) [rad]",
    "fx_front": "longitudinal force of each front tire, tire frame (eq. 6) [N]",
    "fy_front": "lateral force of each front tire, tire frame (eq. 7) [N]",
    "fx_rear": "longitudinal force of each rear tire (eq. 6) [N]",
    "fy_rear": "lateral force of each rear tire (eq. 7) [N]",
}


class VehicleModel(FmuModel):
    model_name = "VehicleDynamics"
    description = ("3-DOF four-wheel vehicle with a modified Fiala tire model and braking ratio "
                   "(Fahmy et al., eqs. 1-13; Falcone et al. 2007)")
    parameter_tables = ("vehicle", "initial", "simulation", "plant", "sensors", "actuators")

    def __init__(self, log, resources=None):
        super().__init__(log, resources)
        self.delta = 0.0
        self.beta = 0.0
        self.state = self.scenario.initial_state.copy()
        self.steps = np.empty((0, len(STATE_NAMES)))  # the states after each RK4 step of the last doStep
        self.plant, self.sensors = PlantModel(self.scenario), SensorModel(self.scenario.data)

    def signals(self) -> list[Variable]:
        inputs = [
            Variable("delta", "Real", "input", "steering angle of the front wheels [rad]",
                     lambda: self.delta, lambda v: setattr(self, "delta", float(v))),
            Variable("beta", "Real", "input", "braking ratio in (-1, 1), -1 full braking [-]",
                     lambda: self.beta, lambda v: setattr(self, "beta", float(v))),
        ]
        states = [Variable(name, "Real", "output", f"vehicle state {name} [{unit}]",
                           lambda i=i: float(self.output_state()[i]))
                  for i, (name, unit) in enumerate(zip(STATE_NAMES, STATE_UNITS))]
        sensed = [Variable(f"sensed.{name}", "Real", "output", f"{name} as the sensors give it [{unit}]",
                           lambda i=i: float(self.sensed_state()[i]))
                  for i, (name, unit) in enumerate(zip(STATE_NAMES, STATE_UNITS))]
        derived = sensed + [Variable("speed", "Real", "output", "speed sqrt(vx^2 + vy^2) [m/s]",
                            lambda: math.hypot(*self.output_state()[3:5]))]
        derived += [Variable(name, "Real", "output", description, lambda n=name: self._tires(n))
                    for name, description in TIRE_OUTPUTS.items()]
        block = Variable(STEP_STATES, "String", "local",
                         "the state (X, Y, psi, vx, vy, r) after each RK4 step of the last doStep, as the "
                         "hexadecimal digits of little-endian IEEE 754 doubles, row by row; '' before the first",
                         lambda: encode_states(self.steps))
        return inputs + states + derived + [block]

    def output_state(self) -> np.ndarray:
        """The state the outputs show: in initialisation mode the initial.* parameters'."""
        if self.initializing:
            return np.array([float(self.store.value(f"initial.{key}")) for key in INITIAL_FIELDS])
        return self.state

    def sensed_state(self) -> np.ndarray:
        """The state through the sensors (in initialisation mode, and without sensors, the state)."""
        if self.initializing or self.sensors.nominal:
            return self.output_state()
        return self.sensors.measure(self.time)

    def _tires(self, name: str) -> float:
        if at_rest(self.state):
            return 0.0  # no slip, no force: the car stands
        try:
            if self.initializing:
                return float(getattr(tire_state(self.output_state(), self.delta, self.beta,
                                                self.store.scenario().vehicle), name))
            car = self.plant.params_at(self.state)  # the simulated car, with what its actuators apply
            return float(getattr(tire_state(self.state, *self.plant.applied, car), name))
        except LkfmuError:
            return math.nan  # inputs outside the domain (|beta| >= 1), parameters that do not validate

    def start(self) -> None:
        self.state = self.scenario.initial_state.copy()
        self.steps = self.steps[:0]
        self.plant, self.sensors = PlantModel(self.scenario), SensorModel(self.scenario.data)
        self.sensors.observe(self.time, self.state)

    def load_kernels(self) -> None:
        plant_step(self.state, 0.0, 0.0, self.scenario.step, self.scenario.vehicle)
        tire_state(self.state, 0.0, 0.0, self.scenario.vehicle)

    def do_step(self, current_time: float, step_size: float) -> bool:
        if self.failure:
            return self.fail(f"{self.model_name}: refusing doStep after an error: {self.failure}")
        n = plant_substeps(step_size, self.scenario.step)
        states, error = self.plant.steps(current_time, self.state, self.delta, self.beta, step_size, n)
        if len(states) < n and error is None:  # came to rest: it stays there for the rest of the step
            states = np.concatenate([states, np.repeat(states[-1:], n - len(states), axis=0)])
        if not self.sensors.nominal:
            for i, row in enumerate(states):
                self.sensors.observe(current_time + step_size * (i + 1) / n, row)
        self.steps = states
        if len(states):
            self.state = states[-1]
        if error is not None:  # the state and `step_states` end at the last valid step
            failed = current_time + step_size * len(states) / n
            return self.fail(f"{self.model_name} at t = {failed:.6f} s: {error}")
        self.time = current_time + step_size
        return True

    def dynamic_state(self) -> dict:
        return {"state": [float(v) for v in self.state], "steps": self.steps.tolist(), "delta": self.delta,
                "beta": self.beta, "actuators": self.plant.actuators.saved(), "sensors": self.sensors.saved()}

    def restore_dynamic_state(self, state: dict) -> None:
        self.state = np.array(state["state"], dtype=float)
        self.steps = np.array(state["steps"], dtype=float).reshape(-1, len(STATE_NAMES))
        self.delta, self.beta = state["delta"], state["beta"]
        self.plant.actuators.restore(state["actuators"])
        self.sensors.restore(state["sensors"])
