"""What every controller shares: the decision it returns and the interface it implements.

A controller is built from a validated scenario (`from_scenario`) and called once per sample
with the measured state; it returns a `Decision`: the command to hold, how long to hold it,
the predicted outcome and the solver's figures. The simulation, the FMU and the bus nodes see
controllers only through this interface.
"""

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from lkfmu.errors import ModelDomainError
from lkfmu.vehicle import VX, check_domain

MIN_SPEED = 0.01  # m/s: the slowest car a controller steers (its predictions divide by vx, eqs. 8-9)
CONVERGED, MAX_ITERATIONS, STALLED, NO_FEASIBLE_POINT, FALLBACK, BRAKING_TO_STOP = range(6)
# "fallback": the solve failed and the controller sent its previous plan's next command;
# "braking_to_stop": no path passes a box ahead, the controller brakes to stop short of it
STATUS_NAMES = ("converged", "max_iterations", "stalled", "no_feasible_point", "fallback", "braking_to_stop")
COST_COMPONENTS = ("position", "orientation", "speed", "slip")


@dataclass(frozen=True)
class Decision:
    """One controller sample: the command, its predicted outcome and the solver's figures."""

    delta: float  # steering angle to hold [rad]
    beta: float  # braking ratio to hold [-]
    dt: float  # how long to hold it [s]
    cost: dict[str, float]  # COST_COMPONENTS and "total"
    alpha_front: float  # predicted slip angles at the end of the sample [rad]
    alpha_rear: float
    predicted_state: np.ndarray  # predicted state at the end of the sample
    iterations: int
    evaluations: int
    status: str  # one of STATUS_NAMES
    wall_time: float  # s
    events: tuple = ()  # (level, text) of what the controller decided this sample, for the run's events


def check_state(state) -> np.ndarray:
    """A measured state as a float array, or ModelDomainError: in the model's domain and moving
    at MIN_SPEED at least (slower, the predictions' divisions by vx lose all precision: at 1e-8
    m/s Algorithm 1 finds no feasible point, at 1e-200 m/s they divide by zero)."""
    state = check_domain(state, 0.0, 0.0)
    if state[VX] < MIN_SPEED:
        raise ModelDomainError(f"longitudinal velocity vx={state[VX]:.3g} m/s below {MIN_SPEED} m/s: "
                               "a controller steers a moving car (eqs. 8-9 divide by vx)")
    return state


class Controller(Protocol):
    """The interface of a controller kind (see `lkfmu.control.CONTROLLER_KINDS`)."""

    @classmethod
    def from_scenario(cls, scenario) -> "Controller":
        """The controller a validated scenario describes."""

    def prepare(self, expected_state=None) -> None:
        """Do the next sample's work that needs no measurement (a real-time loop calls it while
        it waits; `step` does it itself when it was not called, with the same result). Before
        the first sample, `expected_state` (e.g. the scenario's initial state) is where it is
        prepared around."""

    def step(self, state) -> Decision:
        """Decide the next sample from the measured state (raises ModelDomainError outside
        the model's domain)."""

    def reset(self) -> None:
        """Forget the warm start."""

    def warm_start(self) -> dict:
        """The controller's memory as JSON-ready data (FMU state saving)."""

    def restore_warm_start(self, memory: dict) -> None:
        """Resume from `warm_start()`'s data."""


def warm_up(controller: Controller, state) -> None:
    """Have `controller` load every kernel its samples call before a real-time loop starts, then
    forget: two samples from `state` with the preparation between them (a warm sample takes
    another path than a first one: the MPC's feedback kernels, which load from numba's cache in
    75-150 ms on an idle host, a stall past the actuator's stale time at 100 Hz), a reset, and
    the first sample prepared around `state`."""
    controller.step(state)
    controller.prepare()
    controller.step(state)
    controller.reset()  # completes the second sample (the MPC's plan after its command) and forgets both
    controller.prepare(state)
