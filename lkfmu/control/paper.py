"""The receding optimisation of Algorithm 1.

At each sample t_s the controller finds the steering angle delta, braking ratio beta and sample
length dt that minimise the cost C (eq. 25) evaluated at t_s + dt, after integrating the model
from the current state with delta and beta held (eqs. 26-27 and Table 2's bounds); the command
is applied until t_s + dt and the search repeats from there, warm-started from its last solution.

Solvers (both bounded local searches, as Mathematica's FindMinimum the paper uses):
- "lm": projected Levenberg-Marquardt on the residuals of eq. 25 (C is a sum of squares),
  compiled with the model; the default, fast enough for the loop at CAN rates.
- "lbfgsb": scipy's L-BFGS-B quasi-Newton search on C with finite-difference gradients, the
  reference implementation of the paper's method.
Both work on the variables scaled to [0, 1]^3 and report iterations, cost evaluations, status
and wall time.
"""

import math
import time
from dataclasses import dataclass

import numpy as np

from lkfmu._jit import FREE, bind, kernel
from lkfmu.control.base import (CONVERGED, MAX_ITERATIONS, NO_FEASIBLE_POINT, STALLED, STATUS_NAMES,
                                Decision, check_state)
from lkfmu.cost import N_RESIDUALS, CostParams, residuals, split_components
from lkfmu.errors import import_needed
from lkfmu.params import VehicleParams
from lkfmu.road import CentreLine
from lkfmu.vehicle import OK, R, VX, VY, X, Y, rk4_hold, slip_angles

SOLVERS = ("lm", "lbfgsb")
LBFGSB_NEEDS = 'the L-BFGS-B reference solver (controller.solver = "lbfgsb")'

# eqs. 8-9 of the decision's outcome in Python: the same operations, without the compiled
# call's conversion of the vehicle's parameters (most of its cost)
_slip_angles = getattr(slip_angles, "py_func", slip_angles)
_FD_STEP = 1e-6  # forward-difference step in the scaled variables
_INFEASIBLE_COST = 1e6  # stands in for C where the prediction leaves the model's domain
# The cost a decision reports when no point is feasible (no residuals exist): the stand-in total.
INFEASIBLE_COMPONENTS = {"position": 0.0, "orientation": 0.0, "speed": 0.0, "slip": 0.0,
                         "total": _INFEASIBLE_COST}


@dataclass(frozen=True)
class ControllerConfig:
    """Everything the controller needs besides the road. Bounds from Table 2 and Sec. II-C."""

    vehicle: VehicleParams
    cost: CostParams
    dt_max: float  # (t_end - t_start) / N_d [s]
    delta_bounds: tuple[float, float] = (-0.06, 0.06)  # rad
    beta_bounds: tuple[float, float] = (-0.99, 0.99)  # (-1 + eps, 1 - eps), eps = 1e-2
    dt_min_fraction: float = 0.05  # dt_min = 0.05 dt_max (Algorithm 1)
    predict_step: float = 0.01  # largest RK4 step of the prediction [s]
    solver: str = "lm"
    max_iterations: int = 30
    tolerance: float = 1e-10  # relative decrease of C that ends the search

    def __post_init__(self):
        lo, hi = self.delta_bounds
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"delta_bounds must be finite with lower < upper, got {self.delta_bounds}")
        lo, hi = self.beta_bounds
        if not (-1 < lo < hi < 1):
            raise ValueError(f"beta_bounds must lie inside (-1, 1) (eq. 13 is singular at |beta| = 1), "
                             f"got {self.beta_bounds}")
        if not (math.isfinite(self.dt_max) and self.dt_max > 0):
            raise ValueError(f"dt_max must be > 0 s, got {self.dt_max}")
        if not 0 < self.dt_min_fraction <= 1:
            raise ValueError(f"dt_min_fraction must be in (0, 1], got {self.dt_min_fraction}")
        if not self.predict_step > 0:
            raise ValueError(f"predict_step must be > 0 s, got {self.predict_step}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        if self.solver == "lbfgsb":
            import_needed("scipy.optimize", LBFGSB_NEEDS)  # said at set-up, not at the first sample
        if not (isinstance(self.max_iterations, int) and self.max_iterations >= 1):
            raise ValueError(f"max_iterations must be an integer >= 1, got {self.max_iterations!r}")

    @property
    def lower(self) -> np.ndarray:
        return np.array([self.delta_bounds[0], self.beta_bounds[0], self.dt_min_fraction * self.dt_max])

    @property
    def upper(self) -> np.ndarray:
        return np.array([self.delta_bounds[1], self.beta_bounds[1], self.dt_max])

    @property
    def predict_substeps(self) -> int:
        """RK4 steps per prediction, fixed so that C is smooth in dt."""
        return max(1, math.ceil(self.dt_max / self.predict_step - 1e-9))


@kernel
def _evaluate(z, x0, lo, span, line, u0, vp, cp, n_sub, end_state, r):
    """C at scaled decision z; fills end_state and r. Returns (C, feasible)."""
    delta = lo[0] + z[0] * span[0]
    beta = lo[1] + z[1] * span[1]
    dt = lo[2] + z[2] * span[2]
    if rk4_hold(x0, delta, beta, dt, n_sub, vp, end_state) != OK:
        return _INFEASIBLE_COST, False
    residuals(end_state, delta, line, u0, vp, cp, r)
    cost = 0.0
    for value in r:
        cost += value * value
    return cost, True


@kernel
def _solve_free(a, b, free):
    """Solve a x = b on the free variables (3x3, Gaussian elimination with pivoting)."""
    n = 3
    m = np.zeros((n, n + 1))
    for i in range(n):
        for j in range(n):
            m[i, j] = a[i, j] if (free[i] and free[j]) else (1.0 if i == j else 0.0)
        m[i, n] = b[i] if free[i] else 0.0
    for col in range(n):
        pivot = col
        for row in range(col + 1, n):
            if abs(m[row, col]) > abs(m[pivot, col]):
                pivot = row
        if m[pivot, col] == 0.0:
            return np.zeros(n), False
        if pivot != col:
            for j in range(n + 1):
                m[col, j], m[pivot, j] = m[pivot, j], m[col, j]
        for row in range(col + 1, n):
            factor = m[row, col] / m[col, col]
            for j in range(col, n + 1):
                m[row, j] -= factor * m[col, j]
    x = np.zeros(n)
    for i in range(n - 1, -1, -1):
        acc = m[i, n]
        for j in range(i + 1, n):
            acc -= m[i, j] * x[j]
        x[i] = acc / m[i, i]
    return x, True


@kernel
def solve_lm(x0, z0, lo, span, line, u0, vp, cp, n_sub, max_iterations, tolerance):
    """Projected Levenberg-Marquardt on the residuals of eq. 25 over z in [0, 1]^3.

    Variables at a bound whose gradient points outward are held; the others take the damped
    Gauss-Newton step, projected onto the box. Returns (z, C, iterations, evaluations, status).
    """
    n = 3
    end_state = np.empty(6)
    r = np.empty(N_RESIDUALS)
    r_trial = np.empty(N_RESIDUALS)
    jac = np.empty((N_RESIDUALS, n))
    z = np.minimum(np.maximum(z0, 0.0), 1.0)
    cost, feasible = _evaluate(z, x0, lo, span, line, u0, vp, cp, n_sub, end_state, r)
    evaluations = 1
    if not feasible:  # fall back to the command nearest neutral, with the shortest sample
        z[0] = min(max(-lo[0] / span[0], 0.0), 1.0)
        z[1] = min(max(-lo[1] / span[1], 0.0), 1.0)
        z[2] = 0.0
        cost, feasible = _evaluate(z, x0, lo, span, line, u0, vp, cp, n_sub, end_state, r)
        evaluations += 1
        if not feasible:
            return z, cost, 0, evaluations, NO_FEASIBLE_POINT
    damping = 1e-3
    status = MAX_ITERATIONS
    iteration = 0
    while iteration < max_iterations:
        iteration += 1
        for j in range(n):
            step = _FD_STEP if z[j] + _FD_STEP <= 1.0 else -_FD_STEP
            trial = z.copy()
            trial[j] += step
            _, ok = _evaluate(trial, x0, lo, span, line, u0, vp, cp, n_sub, end_state, r_trial)
            evaluations += 1
            for i in range(N_RESIDUALS):
                jac[i, j] = (r_trial[i] - r[i]) / step if ok else 0.0
        gradient = np.zeros(n)  # J^T r and J^T J by hand: 5x3, and no BLAS in the kernel
        normal = np.zeros((n, n))
        for i in range(N_RESIDUALS):
            for j in range(n):
                gradient[j] += jac[i, j] * r[i]
                for k in range(n):
                    normal[j, k] += jac[i, j] * jac[i, k]
        free = np.ones(n, dtype=np.bool_)
        projected = 0.0
        for j in range(n):
            if (z[j] <= 0.0 and gradient[j] > 0.0) or (z[j] >= 1.0 and gradient[j] < 0.0):
                free[j] = False
            else:
                projected = max(projected, abs(gradient[j]))
        if projected <= 1e-14:
            status = CONVERGED
            break
        improved = False
        while damping < 1e10:
            damped = normal.copy()
            for j in range(n):
                damped[j, j] += damping * (normal[j, j] + 1e-12)
            step, solved = _solve_free(damped, -gradient, free)
            if solved:
                trial = np.minimum(np.maximum(z + step, 0.0), 1.0)
                trial_cost, ok = _evaluate(trial, x0, lo, span, line, u0, vp, cp, n_sub,
                                           end_state, r_trial)
                evaluations += 1
                if ok and trial_cost < cost:
                    decrease = cost - trial_cost
                    z = trial
                    cost = trial_cost
                    r[:] = r_trial
                    damping = max(damping / 3.0, 1e-12)
                    improved = True
                    break
            damping *= 4.0
        if not improved:
            status = STALLED
            break
        if decrease <= tolerance * max(cost, 1e-300):
            status = CONVERGED
            break
    return z, cost, iteration, evaluations, status


class LaneKeepingController:
    """Algorithm 1 on a road's ideal line; call `step(state)` at each sample instant."""

    @classmethod
    def from_scenario(cls, scenario) -> "LaneKeepingController":
        return cls(scenario.controller, scenario.road.ideal_line)

    def __init__(self, config: ControllerConfig, line: CentreLine):
        self.config = config
        self.line = line
        self._lo = config.lower
        self._span = config.upper - config.lower
        self._n_sub = config.predict_substeps
        fixed = (self._lo, self._span, line.arrays, FREE, config.vehicle, config.cost, self._n_sub)  # u0 free
        self._solve_lm = bind(solve_lm, FREE, FREE, *fixed, config.max_iterations, config.tolerance)
        self._evaluate = bind(_evaluate, FREE, FREE, *fixed, FREE, FREE)
        self.reset()

    def reset(self) -> None:
        """Forget the warm start: the next search starts from zero command and dt_max."""
        self._z = np.clip([-self._lo[0] / self._span[0], -self._lo[1] / self._span[1], 1.0], 0.0, 1.0)
        self._u = None

    def warm_start(self) -> dict:
        """The search's memory (last solution, line parameter) as plain data."""
        return {"z": [float(v) for v in self._z], "u": self._u}

    def restore_warm_start(self, memory: dict) -> None:
        """Resume from `warm_start()`'s data, e.g. when an FMU state is restored."""
        self._z = np.array(memory["z"], dtype=float)
        self._u = memory["u"]

    def prepare(self, expected_state=None) -> None:
        """Nothing to prepare: every step of Algorithm 1 starts from the measurement."""

    def step(self, state) -> Decision:
        """Optimise the next sample from `state` (raises ModelDomainError outside the model)."""
        state = check_state(state)
        started = time.perf_counter()
        u, _, _ = self.line.project(state[X], state[Y], self._u)
        if self.config.solver == "lm":
            z, _, iterations, evaluations, status = self._solve_lm(state, self._z, u)
        else:
            z, iterations, evaluations, status = self._solve_lbfgsb(state, u)
        end_state = np.empty(6)
        r = np.empty(N_RESIDUALS)
        _, feasible = self._evaluate(z, state, u, end_state, r)
        wall_time = time.perf_counter() - started
        self._z, self._u = z, u
        delta, beta, dt = (self._lo + z * self._span).tolist()
        vx, vy, yaw_rate = end_state[VX:R + 1].tolist()
        alpha_front, alpha_rear = _slip_angles(vx, vy, yaw_rate, delta, self.config.vehicle)
        cost = split_components(r) if feasible else dict(INFEASIBLE_COMPONENTS)
        return Decision(delta=delta, beta=beta, dt=dt, cost=cost, alpha_front=alpha_front, alpha_rear=alpha_rear,
                        predicted_state=end_state, iterations=int(iterations),
                        evaluations=int(evaluations), status=STATUS_NAMES[status],
                        wall_time=wall_time)

    def _solve_lbfgsb(self, state, u):
        minimize = import_needed("scipy.optimize", LBFGSB_NEEDS).minimize
        end_state = np.empty(6)
        r = np.empty(N_RESIDUALS)

        def cost(z):
            return self._evaluate(np.asarray(z, dtype=float), state, u, end_state, r)[0]

        result = minimize(cost, self._z, method="L-BFGS-B", bounds=[(0.0, 1.0)] * 3,
                          options={"maxiter": self.config.max_iterations, "ftol": self.config.tolerance})
        status = CONVERGED if result.success else (
            MAX_ITERATIONS if result.nit >= self.config.max_iterations else STALLED)
        if result.fun >= _INFEASIBLE_COST:
            status = NO_FEASIBLE_POINT
        return np.clip(result.x, 0.0, 1.0), result.nit, result.nfev, status
