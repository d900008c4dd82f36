"""The car is not the model: how the simulated vehicle, its sensors and actuators differ from
what the controller assumes. One concept for every path (in-process, the vehicle FMU, the bus).

A scenario's [vehicle] table is the controller's model. Three optional tables describe the car
it is tested on (SCHEMA in lkfmu/scenario.py):
- [plant]: any [vehicle] field for the simulated car only (mass, inertia, geometry, mu,
  cornering stiffness, loads, overhangs), and a road friction that changes along the road:
  `patch = [start, end, mu]` (stations, the friction between them) and `split = [station, mu]`
  (from that station to the road's end; the patch lies on top of it). The model has one mu for
  all four wheels (eqs. 6-7), so a friction zone holds for the whole car, taken where its CoG is
  (projected on the centre line); a left/right split-mu is outside the model.
- [sensors]: per state (x, y, psi, vx, vy, r) a Gaussian noise (standard deviation), a bias, a
  dead time and a sample rate [Hz] (0: continuous); `delay` adds a dead time to every state and
  `seed` seeds the noise. The controller sees the state through them: the value sensed at t is
  the true state at the sensor's last sample instant t_k = floor(t rate) / rate (t without a
  rate), taken `delay` earlier, plus the bias and noise. The noise of state i at sample k is a
  pure function of (seed, i, k) (k counts NOISE_SLOT-long slots without a rate), so that every
  path that asks at the same instant sees the same value, however often it asks.
- [actuators]: the steering follows its command after `steering_dead_time` through a first-order
  lag of time constant `steering_lag`; the braking ratio through a lag `braking_lag`. Both act on
  the command the car gets (on the bus: after the actuator node's checks and rate limits) and
  are held over each plant step at their value at its end (the lag's exact solution over the step,
  driven by the command in force a dead time before the step starts).

A scenario without them (or with every value nominal) runs exactly the nominal path: the plant
steps with [vehicle], the controller sees the state itself.
"""

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from lkfmu.params import VehicleParams
from lkfmu.vehicle import at_rest, plant_steps, substep_times, timed_plant_steps

SENSED = ("x", "y", "psi", "vx", "vy", "r")  # the [sensors] tables, in the state's order
SENSOR_FIELDS = ("noise", "bias", "delay", "rate")
ACTUATOR_FIELDS = ("steering_lag", "steering_dead_time", "braking_lag")
NOISE_SLOT = 1e-3  # s: a sensor without a rate draws new noise every slot
TIME_EPS = 1e-9  # s: instants this close count as one (sample times computed in floating point)


def plant_vehicle(data: dict) -> VehicleParams:
    """The simulated car's parameters: the validated data's [plant] fields (filled in by the
    scenario loader from [vehicle] where [plant] leaves them out)."""
    return VehicleParams(**{name: float(data["plant"][name]) for name in VehicleParams._fields})


@dataclass(frozen=True)
class Friction:
    """The road's friction along the road: a patch on top of a split, over the car's own mu."""

    patch: tuple | None  # (start, end, mu)
    split: tuple | None  # (station, mu)

    @property
    def uniform(self) -> bool:
        """No patch and no split: the car's own mu everywhere."""
        return self.patch is None and self.split is None

    def mu_at(self, station: float, base: float) -> float:
        if self.patch is not None and self.patch[0] <= station <= self.patch[1]:
            return self.patch[2]
        if self.split is not None and station >= self.split[0]:
            return self.split[1]
        return base


class ActuatorModel:
    """Steering dead time and first-order lag, braking lag; starts at rest (0, 0)."""

    def __init__(self, steering_lag: float, steering_dead_time: float, braking_lag: float):
        self.steering_lag, self.dead_time, self.braking_lag = steering_lag, steering_dead_time, braking_lag
        self.commands = deque([(-math.inf, 0.0)])  # (time, steering command), for the dead time
        self.delta = self.beta = 0.0

    @property
    def nominal(self) -> bool:
        return self.steering_lag == self.dead_time == self.braking_lag == 0.0

    def apply(self, t: float, delta: float, beta: float, h: float) -> tuple[float, float]:
        """The (delta, beta) the car has over [t, t + h] when commanded (delta, beta) from t."""
        if delta != self.commands[-1][1]:
            self.commands.append((t, delta))
        due = t - self.dead_time  # the command in force a dead time before the step starts
        while len(self.commands) > 1 and self.commands[1][0] <= due + TIME_EPS:
            self.commands.popleft()
        self.delta = _lag(self.delta, self.commands[0][1], h, self.steering_lag)
        self.beta = _lag(self.beta, beta, h, self.braking_lag)
        return self.delta, self.beta

    def saved(self) -> dict:
        return {"commands": [list(c) for c in self.commands], "delta": self.delta, "beta": self.beta}

    def restore(self, saved: dict) -> None:
        self.commands = deque(tuple(c) for c in saved["commands"])
        self.delta, self.beta = saved["delta"], saved["beta"]


def _lag(value: float, target: float, h: float, tau: float) -> float:
    """A first-order lag of time constant tau over h (its exact solution; tau 0: the target)."""
    return target if tau <= 0.0 else target + (value - target) * math.exp(-h / tau)


class PlantModel:
    """The simulated car: [plant]'s parameters and friction, [actuators]' dynamics.

    `step(t, state, delta, beta, h)` is `lkfmu.vehicle.plant_step` with the car's parameters at
    its CoG's station and the commands through the actuators; `applied` is what the car got."""

    def __init__(self, scenario):
        data = scenario.data
        self.params = plant_vehicle(data)
        plant = data["plant"]
        self.friction = Friction(tuple(plant["patch"]) if "patch" in plant else None,
                                 tuple(plant["split"]) if "split" in plant else None)
        self.actuators = ActuatorModel(*(data["actuators"][name] for name in ACTUATOR_FIELDS))
        self.centre = scenario.road.centre
        self._station = None
        self.applied = (0.0, 0.0)

    def step(self, t: float, state, delta: float, beta: float, h: float) -> np.ndarray:
        states, error = self.steps(t, state, delta, beta, h, 1)
        if error is not None:
            raise error
        return states[0]

    def steps(self, t: float, state, delta: float, beta: float, duration: float, n: int):
        """`step` n times over [t, t + duration] (steps of duration / n, commanded (delta,
        beta) from t): `lkfmu.vehicle.plant_steps`' states and error."""
        return self.timed_steps(t, state, delta, beta, duration, n)[1:]

    def timed_steps(self, t: float, state, delta: float, beta: float, duration: float, n: int):
        """`steps` with the states' instants first (`lkfmu.vehicle.timed_plant_steps`'). The
        nominal car takes them in one compiled call; actuator dynamics and friction zones one
        step at a time."""
        if self.actuators.nominal and self.friction.uniform:
            self.applied = (delta, beta)
            return timed_plant_steps(t, state, delta, beta, duration, n, self.params)
        states = np.empty((n, 6))
        for i in range(n):
            applied = (delta, beta)
            if not self.actuators.nominal:
                applied = self.actuators.apply(t + duration * i / n, delta, beta, duration / n)
            self.applied = applied
            row, error = plant_steps(state, *applied, duration / n, 1, self.params_at(state))
            if error is not None or at_rest(row[0]):
                states[i:i + len(row)] = row
                return substep_times(t, duration, n, i + len(row)), states[:i + len(row)], error
            states[i] = state = row[0]
        return substep_times(t, duration, n, n), states, None

    def params_at(self, state) -> VehicleParams:
        """The car's parameters where it is: mu of the friction zone under its CoG."""
        if self.friction.uniform:
            return self.params
        self._station, _, _ = self.centre.project(float(state[0]), float(state[1]), self._station)
        mu = self.friction.mu_at(self._station, self.params.mu)
        return self.params if mu == self.params.mu else self.params._replace(mu=mu)


@dataclass(frozen=True)
class StateSensor:
    noise: float
    bias: float
    delay: float
    rate: float

    @property
    def nominal(self) -> bool:
        return self.noise == self.bias == self.delay == self.rate == 0.0


class SensorModel:
    """What the controller sees: `observe(t, state)` after every plant step (and at t = 0),
    `measure(t)` the sensed state at t (module docstring)."""

    def __init__(self, data: dict):
        table = data["sensors"]
        self.seed = table["seed"]
        self.sensors = [StateSensor(table[name]["noise"], table[name]["bias"],
                                    table[name]["delay"] + table["delay"], table[name]["rate"])
                        for name in SENSED]
        self.nominal = all(s.nominal for s in self.sensors)
        self.keep = max(s.delay + (1.0 / s.rate if s.rate else 0.0) for s in self.sensors) + 2 * NOISE_SLOT
        self.history: deque = deque()  # (time, state), oldest first
        self._noise: dict = {}  # (state index, slot): the noise drawn there

    def observe(self, t: float, state) -> None:
        if self.nominal:
            return
        self.history.append((t, np.array(state, dtype=float)))
        while len(self.history) > 2 and self.history[1][0] < t - self.keep:
            self.history.popleft()

    def _true_at(self, t: float) -> np.ndarray:
        """The last observed state at or before t (the first one before it)."""
        for when, state in reversed(self.history):
            if when <= t + TIME_EPS:
                return state
        return self.history[0][1]

    def noise(self, index: int, slot: int) -> float:
        """The standard-normal noise of state `index` at sample `slot`, a function of the seed."""
        key = (index, slot)
        if key not in self._noise:
            if len(self._noise) > 64:
                self._noise.clear()
            self._noise[key] = float(np.random.default_rng([self.seed, index, slot]).standard_normal())
        return self._noise[key]

    def measure(self, t: float) -> np.ndarray:
        if not self.history:
            raise ValueError("the sensors have observed no state yet")
        sensed = np.empty(len(self.sensors))
        for i, sensor in enumerate(self.sensors):
            if sensor.rate:
                slot = math.floor(t * sensor.rate + TIME_EPS)
                instant = slot / sensor.rate
            else:
                slot, instant = math.floor(t / NOISE_SLOT + TIME_EPS), t
            value = self._true_at(instant - sensor.delay)[i] + sensor.bias
            sensed[i] = value + sensor.noise * self.noise(i, slot) if sensor.noise else value
        return sensed

    def saved(self) -> list:
        return [[t, [float(v) for v in state]] for t, state in self.history]

    def restore(self, saved: list) -> None:
        self.history = deque((t, np.array(state, dtype=float)) for t, state in saved)


def tested_under(data: dict) -> dict:
    """What a run was tested under, for its evaluation: the car's parameters where they differ
    from the model's, its friction zones, the sensors and actuators that are not ideal."""
    model, car = data["vehicle"], data["plant"]
    differences = {name: car[name] for name in VehicleParams._fields if car[name] != model[name]}
    differences.update({key: car[key] for key in ("patch", "split") if key in car})
    sensors = {name: {k: v for k, v in data["sensors"][name].items() if v}
               for name in SENSED if any(data["sensors"][name].values())}
    if data["sensors"]["delay"]:
        sensors["delay"] = data["sensors"]["delay"]
    if sensors:
        sensors["seed"] = data["sensors"]["seed"]
    actuators = {k: v for k, v in data["actuators"].items() if v}
    return {"plant": differences, "sensors": sensors, "actuators": actuators,
            "nominal": not (differences or sensors or actuators)}
