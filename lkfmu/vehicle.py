"""The 3-DOF four-wheel vehicle model (eqs. 1-5, 8-9, Assumptions 1-4).

State vector, SI units: ``[X, Y, psi, vx, vy, r]``: global position of the CoG, yaw angle,
longitudinal and lateral velocity in the body frame, yaw rate. Eqs. 1-3 are written in the body
frame; the global position is integrated as in the source model (Falcone et al. 2007):
X' = vx cos psi - vy sin psi, Y' = vx sin psi + vy cos psi.

Inputs: steering angle delta of both front wheels (Assumption 1) and braking ratio beta in
(-1, 1) applied at all four wheels (eq. 6). Wheels: 1 front-left, 2 front-right, 3 rear-left,
4 rear-right.

The kernels return a status instead of raising (they run inside the optimiser); the public
functions `derivatives` and `simulate_hold` check the domain and raise `ModelDomainError`.
The plant (`plant_step`, for the closed loop and the vehicle FMU) adds a stopped regime: a car
braked below V_STOP comes to rest and stays there instead of leaving the domain at vx = 0.
"""

import functools
import math
from typing import NamedTuple

import numpy as np

from lkfmu._jit import kernel
from lkfmu.errors import ModelDomainError
from lkfmu.params import VehicleParams
from lkfmu.tire import braking_eta, lateral_force, longitudinal_force

STATE_NAMES = ("X", "Y", "psi", "vx", "vy", "r")
STATE_UNITS = ("m", "m", "rad", "m/s", "m/s", "rad/s")
X, Y, PSI, VX, VY, R = range(6)
# |state| bounds of the public API (positions of a road at most 1e5 m long, with margin; speeds;
# yaw angle unwrapped for many turns), so that geometry at the state stays well conditioned.
STATE_BOUNDS = (1e6, 1e6, 1e4, 1e3, 1e3, 1e3)

OK = 0
OUT_OF_DOMAIN = 1  # vx <= 0 (Assumption 4), |beta| >= 1 (eq. 13) or a non-finite value
_AT_REST, _CHECK = 2, 3  # further outcomes of the plant's kernel: come to rest; input for check_domain
V_STOP = 0.3  # m/s: braked (beta <= 0) below this speed, the plant comes to rest (`plant_step`)


class TireState(NamedTuple):
    """Slip angles (eqs. 8-9) and tire-frame forces (eqs. 6-7) of one axle's wheels."""

    alpha_front: float
    alpha_rear: float
    fx_front: float
    fy_front: float
    fx_rear: float
    fy_rear: float


@kernel
def slip_angles(vx, vy, r, delta, p):
    """Front and rear slip angles, alpha_1,2 (eq. 8) and alpha_3,4 (eq. 9)."""
    return (vy + p.lf * r) / vx - delta, (vy - p.lr * r) / vx


@kernel
def in_domain(state, beta):
    """True where the model is defined: finite state, vx > 0, |beta| < 1."""
    for value in state:
        if not math.isfinite(value):
            return False
    return state[VX] > 0.0 and abs(beta) < 1.0 and math.isfinite(beta)


@kernel
def _derivatives_into(state, delta, beta, p, out):
    """Write d(state)/dt into `out` (eqs. 1-5); the caller guarantees the domain."""
    psi, vx, vy, r = state[PSI], state[VX], state[VY], state[R]
    alpha_f, alpha_r = slip_angles(vx, vy, r, delta, p)
    eta = braking_eta(beta)
    fy_f = lateral_force(alpha_f, eta, p.mu, p.fz_front, p.c_alpha)
    fy_r = lateral_force(alpha_r, eta, p.mu, p.fz_rear, p.c_alpha)
    out[X] = vx * math.cos(psi) - vy * math.sin(psi)
    out[Y] = vx * math.sin(psi) + vy * math.cos(psi)
    out[PSI] = r
    body_rates(vx, vy, r, longitudinal_force(beta, p.mu, p.fz_front), fy_f, longitudinal_force(beta, p.mu, p.fz_rear),
               fy_r, math.cos(delta), math.sin(delta), p, out)


@kernel
def body_rates(vx, vy, r, fx_f, fy_f, fx_r, fy_r, cos_d, sin_d, p, out):
    """out[VX], out[VY], out[R] (eqs. 1-5) from each axle's tire-frame forces and cos, sin delta."""
    # eqs. 4-5 for wheels 1, 2 (steered by delta) and 3, 4 (delta_3 = delta_4 = 0)
    fx1 = fx2 = fx_f * cos_d - fy_f * sin_d
    fy1 = fy2 = fx_f * sin_d + fy_f * cos_d
    fx3 = fx4 = fx_r
    fy3 = fy4 = fy_r
    out[VX] = vy * r + (fx1 + fx2 + fx3 + fx4) / p.m  # eq. 1
    out[VY] = -vx * r + (fy1 + fy2 + fy3 + fy4) / p.m  # eq. 2
    out[R] = (p.lf * (fy1 + fy2) - p.lr * (fy3 + fy4)  # eq. 3
              + 0.5 * p.wt * (-fx1 + fx2 - fx3 + fx4)) / p.jz


@kernel
def rk4_hold(state, delta, beta, duration, n_steps, p, out):
    """Integrate with delta and beta held for `duration`, in `n_steps` classical RK4 steps.

    Writes the final state into `out` and returns OK, or OUT_OF_DOMAIN as soon as a stage
    leaves the model's domain (out then holds the last state inside it).
    """
    h = duration / n_steps
    k1, k2, k3, k4, stage = np.empty(6), np.empty(6), np.empty(6), np.empty(6), np.empty(6)
    out[:] = state
    if not in_domain(out, beta):
        return OUT_OF_DOMAIN
    for _ in range(n_steps):  # element by element, the array expressions' operations in their order
        _derivatives_into(out, delta, beta, p, k1)
        for i in range(6):
            stage[i] = out[i] + 0.5 * h * k1[i]
        if not in_domain(stage, beta):
            return OUT_OF_DOMAIN
        _derivatives_into(stage, delta, beta, p, k2)
        for i in range(6):
            stage[i] = out[i] + 0.5 * h * k2[i]
        if not in_domain(stage, beta):
            return OUT_OF_DOMAIN
        _derivatives_into(stage, delta, beta, p, k3)
        for i in range(6):
            stage[i] = out[i] + h * k3[i]
        if not in_domain(stage, beta):
            return OUT_OF_DOMAIN
        _derivatives_into(stage, delta, beta, p, k4)
        for i in range(6):
            stage[i] = out[i] + (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        if not in_domain(stage, beta):
            return OUT_OF_DOMAIN
        out[:] = stage
    return OK


def _describe(state) -> str:
    return ", ".join(f"{name}={float(value):.6g}" for name, value in zip(STATE_NAMES, state))


def _left_domain(delta: float, beta: float, last_valid) -> ModelDomainError:
    return ModelDomainError(f"the vehicle left the model's domain while holding delta={delta}, "
                            f"beta={beta} (last valid state {_describe(last_valid)}): vx must stay > 0")


def check_domain(state, delta: float, beta: float) -> np.ndarray:
    """Return `state` as a float array, or raise ModelDomainError naming what is outside."""
    state = np.asarray(state, dtype=float)
    if state.shape != (6,):
        raise ModelDomainError(f"state must have 6 entries {STATE_NAMES}, got shape {state.shape}")
    for name, value, bound in zip(STATE_NAMES, state.tolist(), STATE_BOUNDS):
        if not math.isfinite(value):
            raise ModelDomainError(f"state {name} is not finite ({value})")
        if abs(value) > bound:
            raise ModelDomainError(f"state {name}={value:.6g} beyond +/-{bound:g} (no road car is there)")
    if not math.isfinite(delta):
        raise ModelDomainError(f"steering angle delta is not finite ({delta})")
    if not (math.isfinite(beta) and abs(beta) < 1.0):
        raise ModelDomainError(f"braking ratio beta={beta} outside (-1, 1): eq. 13 is singular")
    if state[VX] <= 0.0:
        raise ModelDomainError(
            f"longitudinal velocity vx={state[VX]} m/s <= 0: eqs. 8-9 divide by vx (Assumption 4)"
        )
    return state


def derivatives(state, delta: float, beta: float, p: VehicleParams) -> np.ndarray:
    """d(state)/dt of eqs. 1-5 and the global kinematics."""
    state = check_domain(state, delta, beta)
    out = np.empty(6)
    _derivatives_into(state, float(delta), float(beta), p, out)
    return out


def tire_state(state, delta: float, beta: float, p: VehicleParams) -> TireState:
    """Slip angles and tire-frame forces at a state (eqs. 6-9)."""
    state = check_domain(state, delta, beta)
    alpha_f, alpha_r = slip_angles(state[VX], state[VY], state[R], delta, p)
    eta = braking_eta(beta)
    return TireState(
        alpha_front=alpha_f,
        alpha_rear=alpha_r,
        fx_front=longitudinal_force(beta, p.mu, p.fz_front),
        fy_front=lateral_force(alpha_f, eta, p.mu, p.fz_front, p.c_alpha),
        fx_rear=longitudinal_force(beta, p.mu, p.fz_rear),
        fy_rear=lateral_force(alpha_r, eta, p.mu, p.fz_rear, p.c_alpha),
    )


def at_rest(state) -> bool:
    """True for a vehicle at rest: vx = vy = r = 0 (the plant's stopped regime)."""
    return state[VX] == 0.0 and state[VY] == 0.0 and state[R] == 0.0


def plant_step(state, delta: float, beta: float, h: float, p: VehicleParams) -> np.ndarray:
    """The plant over one step of length h: one RK4 step of eqs. 1-5, or the stopped regime.

    Eqs. 8-9 divide by vx, so the model cannot follow a car braked to a halt. Below V_STOP with
    the brakes on or released (beta <= 0), or where a braked step would take vx to 0, the
    vehicle comes to rest: vx = vy = r = 0 with its position and heading kept, and it stays at
    rest whatever the command (driving off from rest is outside the model). The controller's
    predictions do not use this regime (there such a state is infeasible, Algorithm 1 as is).
    """
    states, error = plant_steps(state, delta, beta, h, 1, p)
    if error is not None:
        raise error
    return states[0]


def plant_steps(state, delta: float, beta: float, duration: float, n: int,
                p: VehicleParams) -> tuple[np.ndarray, ModelDomainError | None]:
    """`plant_step` n times over `duration` (steps of duration / n, the command held), in one
    compiled call: the states after each step (n, 6), or fewer rows and the error the next
    step raises (the rows end at a state at rest where the vehicle came to rest)."""
    return timed_plant_steps(0.0, state, delta, beta, duration, n, p)[1:]


def timed_plant_steps(t: float, state, delta: float, beta: float, duration: float, n: int,
                      p: VehicleParams) -> tuple[np.ndarray, np.ndarray, ModelDomainError | None]:
    """`plant_steps` from time t, also giving the states' instants (`substep_times`'), in the
    same compiled call."""
    state = np.asarray(state, dtype=float)
    if state.shape != (6,):
        check_domain(state, delta, beta)  # raises, naming the shape
    out, times = np.empty((n, 6)), np.empty(n)
    count, outcome = _plant_block(state, float(delta), float(beta), float(t), float(duration), n, params_vector(p),
                                  out, times)
    if outcome == OUT_OF_DOMAIN:
        return times[:count], out[:count], _left_domain(delta, beta, out[count])
    if outcome == _CHECK:
        try:
            check_domain(state if count == 0 else out[count - 1], delta, beta)
        except ModelDomainError as error:
            return times[:count], out[:count], error
        raise AssertionError("unreachable: the plant kernel and check_domain disagree")  # pragma: no cover
    return times[:count], out[:count], None


@functools.cache
def params_vector(p: VehicleParams) -> np.ndarray:
    """The parameters' fields as a read-only float array, for the compiled calls made every
    sample: numba takes an array in a fraction of a microsecond, a NamedTuple of floats in 4
    (see `params_of`)."""
    values = np.array(p, dtype=float)
    values.flags.writeable = False
    return values


assert len(VehicleParams._fields) == 11  # params_of's fields


@kernel
def params_of(values):
    """The VehicleParams of `params_vector`'s array, inside compiled code."""
    return VehicleParams(values[0], values[1], values[2], values[3], values[4], values[5], values[6], values[7],
                         values[8], values[9], values[10])


@kernel
def _plant_block(state, delta, beta, t, duration, n, values, out, times):
    """n plant steps of duration / n from `state` at t into the rows of `out` (n, 6), their
    instants into `times` (n,) as `substep_times` makes them: (rows written, OK) after all of
    them, or after the step that came to rest (its row at rest); (rows written, OUT_OF_DOMAIN)
    with the last valid state in the next row; (rows, _CHECK) where `check_domain` rejects the
    state before the next step. `values`: `params_vector`'s."""
    p = params_of(values)
    h = duration / n
    current = state.copy()
    for i in range(n):
        times[i] = t + duration * (i + 1) / n
        outcome = _plant_kernel(current, delta, beta, h, p, out[i])
        if outcome == _AT_REST:
            out[i, VX] = out[i, VY] = out[i, R] = 0.0
            return i + 1, OK
        if outcome != OK:
            return i, outcome
        if out[i, VX] == 0.0 and out[i, VY] == 0.0 and out[i, R] == 0.0:
            return i + 1, OK
        current[:] = out[i]
    return n, OK


@kernel
def _plant_kernel(state, delta, beta, h, p, out):
    """One plant step in compiled code: OK with the RK4 step in `out`; _AT_REST with `out` the state
    to come to rest at; OUT_OF_DOMAIN with `out` the last valid state; _CHECK where
    `check_domain` rejects the input."""
    out[:] = state
    if (state[VX] == 0.0 and state[VY] == 0.0 and state[R] == 0.0) or (state[VX] < V_STOP and beta <= 0.0):
        return _AT_REST
    for k in range(6):
        if not math.isfinite(state[k]) or abs(state[k]) > STATE_BOUNDS[k]:
            return _CHECK
    if not (math.isfinite(delta) and math.isfinite(beta) and abs(beta) < 1.0 and state[VX] > 0.0):
        return _CHECK
    if rk4_hold(state, delta, beta, h, 1, p, out) == OK:
        return OK
    if beta < 0.0 and in_domain(out, beta):  # braked through vx = 0 within the step
        return _AT_REST
    return OUT_OF_DOMAIN


def plant_substeps(duration: float, max_step: float) -> int:
    """Number of equal RK4 steps, none longer than max_step, that cover `duration`."""
    return max(1, math.ceil(duration / max_step - 1e-9))


@kernel
def substep_times(t, duration, n, m):
    """The instants t + duration k / n after the first m of n substeps (k = 1..m), as numpy's
    `t + duration * np.arange(1, m + 1) / n` rounds them, without its five array operations."""
    times = np.empty(m)
    for k in range(m):
        times[k] = t + duration * (k + 1) / n
    return times


def simulate_hold(state, delta: float, beta: float, duration: float, p: VehicleParams,
                  max_step: float = 1e-3) -> np.ndarray:
    """State after holding delta and beta for `duration` seconds (RK4, steps <= max_step)."""
    state = check_domain(state, delta, beta)
    if not (duration > 0 and max_step > 0):
        raise ValueError(f"duration ({duration}) and max_step ({max_step}) must be > 0")
    out = np.empty(6)
    n_steps = plant_substeps(duration, max_step)
    if rk4_hold(state, float(delta), float(beta), float(duration), n_steps, p, out) != OK:
        raise _left_domain(delta, beta, out)
    return out
