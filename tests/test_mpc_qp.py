"""The MPC's dense QP solver (Goldfarb-Idnani dual active set) against the KKT conditions, and
its prepared form (H factorised ahead, bounds as bounds) against the reference form."""

import numpy as np
import pytest

from lkfmu.control.mpc.dense_qp import (INFEASIBLE, NOT_POSITIVE_DEFINITE, SOLVED, active_set_sensitivity, dual_active_set,
                                        factor, inequality_rows, satisfied, solve_qp)
from lkfmu.control.mpc.qp import INFINITE, PreparedQpSolver, QpSolver


def test_a_qp_solved_by_hand():
    """min (x0 - 2)^2 + (x1 - 1)^2 s.t. x0 + x1 <= 2: x = (1.5, 0.5), multiplier 1."""
    x, lam, status, _ = solve_qp(2 * np.eye(2), np.array([-4.0, -2.0]), np.array([[-1.0, -1.0]]),
                                 np.array([-2.0]), 100)
    assert status == SOLVED
    assert x == pytest.approx([1.5, 0.5], abs=1e-14) and lam == pytest.approx([1.0], abs=1e-14)


def test_random_feasible_qps_meet_the_kkt_conditions(rng):
    for _ in range(200):
        n, m = int(rng.integers(2, 40)), int(rng.integers(1, 120))
        a = rng.standard_normal((n, n))
        h, g = a @ a.T + 0.1 * np.eye(n), 3 * rng.standard_normal(n)
        nm = rng.standard_normal((m, n))
        b = nm @ rng.standard_normal(n) - np.abs(rng.standard_normal(m)) * (rng.random(m) < 0.5)  # feasible
        x, lam, status, _ = solve_qp(h, g, nm, b, 10_000)
        slack = nm @ x - b
        assert status == SOLVED
        assert np.max(np.abs(h @ x + g - nm.T @ lam)) <= 1e-8 * (1 + np.max(np.abs(g)))  # stationarity
        assert np.min(slack) >= -1e-9 and np.min(lam) >= 0.0  # primal and dual feasibility
        assert np.max(np.abs(lam * slack)) <= 1e-8  # complementarity


def test_infeasible_and_indefinite_qps_are_reported():
    rows = np.array([[1.0], [-1.0]])
    assert solve_qp(np.eye(1), np.zeros(1), rows, np.array([1.0, 0.0]), 100)[2] == INFEASIBLE  # x >= 1, x <= 0
    assert solve_qp(-np.eye(1), np.zeros(1), rows, np.zeros(2), 100)[2] == NOT_POSITIVE_DEFINITE


def test_rows_and_boxes_become_inequalities_and_infinite_bounds_are_left_out():
    nm, b = inequality_rows(np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([5.0, 1e20]),
                            np.array([-1.0, -1e20]), np.array([1e20, 2.0]), 1e19)
    assert nm.tolist() == [[-1.0, -2.0], [1.0, 0.0], [0.0, -1.0]] and b.tolist() == [-5.0, -1.0, -2.0]


def _mpc_like_qp(rng, n, m):
    """A QP in the condensed MPC's form: H = 2 R'R + reg, rows C z <= b (some left out at
    1e20), box bounds (some infinite), feasible at a random point inside the box."""
    r = rng.standard_normal((n + 10, n))
    h, g = 2 * r.T @ r + 1e-6 * np.eye(n), 3 * rng.standard_normal(n)
    c = rng.standard_normal((m, n)) * (rng.random((m, n)) < 0.5)
    inside = rng.uniform(-0.5, 0.5, n)
    b = c @ inside + np.abs(rng.standard_normal(m)) * (rng.random(m) < 0.7)
    b[rng.random(m) < 0.2] = INFINITE
    lower, upper = inside - rng.uniform(0, 2, n), inside + rng.uniform(0, 2, n)
    lower[rng.random(n) < 0.2], upper[rng.random(n) < 0.2] = -INFINITE, INFINITE
    return h, g, np.asfortranarray(c), b, lower, upper


def test_the_factor_inverts_the_cholesky_factor(rng):
    for n in (1, 5, 43):
        a = rng.standard_normal((n, n))
        h = a @ a.T + 0.1 * np.eye(n)
        linv = np.empty((n, n))
        assert factor(h, linv)
        assert np.allclose(linv, np.tril(linv), rtol=0, atol=0)  # lower triangular
        assert np.max(np.abs(linv @ h @ linv.T - np.eye(n))) <= 1e-9
    assert not factor(-np.eye(3), np.empty((3, 3)))


def test_the_prepared_solver_meets_the_kkt_conditions_and_agrees_with_the_reference(rng):
    """The bounds as bounds with H factorised ahead (the MPC's feedback) against the reference
    (every bound a dense row, H factorised in the solve): the same minimiser, and the KKT
    conditions of the QP min 1/2 z'Hz + g'z, C z <= b, lower <= z <= upper."""
    for _ in range(100):
        n, m = int(rng.integers(2, 45)), int(rng.integers(1, 150))
        h, g, c, b, lower, upper = _mpc_like_qp(rng, n, m)
        prepared = PreparedQpSolver(n, m)
        prepared.prepare(h)
        z, solved, _ = prepared.solve(h, g, c, b, lower, upper)
        reference, reference_solved, _ = QpSolver().solve(h, g, c, b, lower, upper)
        assert solved and reference_solved
        assert np.max(np.abs(z - reference)) <= 1e-9 * (1 + np.max(np.abs(z)))
        lam = prepared._lam  # rows, then lower and upper bound of each variable
        rows, low, high = lam[:m], lam[m::2], lam[m + 1::2]
        assert np.min(lam) >= 0.0
        assert np.max(np.abs(h @ z + g + c.T @ rows - low + high)) <= 1e-8 * (1 + np.max(np.abs(g)))
        kept = b < INFINITE / 2
        row_slack = b - c @ z
        assert np.min(row_slack[kept]) >= -1e-9 and np.all(rows[~kept] == 0.0)
        assert np.min(z - lower) >= -1e-9 and np.min(upper - z) >= -1e-9
        assert np.max(np.abs(rows[kept] * row_slack[kept])) <= 1e-8
        finite_low, finite_high = lower > -INFINITE / 2, upper < INFINITE / 2
        assert np.max(np.abs(low * (z - lower))[finite_low], initial=0.0) <= 1e-8
        assert np.max(np.abs(high * (upper - z))[finite_high], initial=0.0) <= 1e-8


def test_the_prepared_solver_reports_infeasible_and_indefinite_qps():
    prepared = PreparedQpSolver(1, 1)
    prepared.prepare(np.eye(1))  # z <= -1 and z >= 0
    assert prepared.solve(None, np.zeros(1), np.ones((1, 1)), np.array([-1.0]), np.zeros(1), np.ones(1))[1] is False
    prepared.prepare(-np.eye(1))
    assert prepared.solve(None, np.zeros(1), np.ones((1, 1)), np.array([1.0]), np.zeros(1), np.ones(1))[:2] == (None, False)


def test_the_solve_reads_no_scratch_it_has_not_written(rng):
    """The active-set solve's scratch (J', R, and the rows' slacks in the multipliers' array)
    needs no clearing between solves: filled with NaN before each, the same minimiser,
    multipliers and steps to the bit as from zeros, through QPs that add and drop constraints."""
    steps_seen = []
    for _ in range(40):
        n, m = int(rng.integers(2, 45)), int(rng.integers(1, 150))
        h, g, c, b, lower, upper = _mpc_like_qp(rng, n, m)
        results = []
        for fill in (0.0, np.nan):
            prepared = PreparedQpSolver(n, m)
            prepared.prepare(h)
            prepared._work[n:] = fill  # all but J', which the solve starts from L^-1
            prepared._lam[:] = fill
            z, solved, steps = prepared.solve(h, g, c, b, lower, upper)
            assert solved
            results.append((z, prepared._lam.copy(), steps))
        (z0, lam0, steps0), (z1, lam1, steps1) = results
        assert np.array_equal(z0, z1) and np.array_equal(lam0, lam1) and steps0 == steps1
        steps_seen.append(steps0)
    assert max(steps_seen) >= 3


def _normals(active, c, n):
    """The active constraints' normals (columns) in `dual_active_set`'s form N' x >= b."""
    m = c.shape[0]
    columns = []
    for index in active:
        column = np.zeros(n)
        if index < m:
            column[:] = -c[index]
        else:
            column[(index - m) // 2] = 1.0 if (index - m) % 2 == 0 else -1.0
        columns.append(column)
    return np.array(columns).T.reshape(n, len(active))


def test_the_solution_moves_with_its_data_while_its_active_set_stays(rng):
    """`active_set_sensitivity` on the factors a solve leaves: where the gradient and the rows'
    bounds move with parameters p and the solution moved by its Jacobian keeps its multipliers
    non-negative and meets every constraint (`satisfied`, what the MPC's feedback checks), it
    is the moved QP's minimiser: the KKT conditions hold and the reference solver (every bound a
    dense row, H factorised anew) finds it; where the moves change the active set, the check
    says so. QPs with active rows, active bounds, both and none."""
    kept, refused, kinds = 0, 0, set()
    for trial in range(80):
        n, m = int(rng.integers(2, 45)), int(rng.integers(1, 150))
        h, g, c, b, lower, upper = _mpc_like_qp(rng, n, m)
        if trial % 5 == 0:  # the unconstrained minimum inside: nothing active
            free = -np.linalg.solve(h, g)
            b, lower, upper = np.maximum(b, c @ free + 1.0), np.minimum(lower, free - 1.0), np.maximum(upper, free + 1.0)
        linv, work, lam, z = np.empty((n, n)), np.empty((2 * n + 4, n)), np.empty(m + 2 * n), np.empty(n)
        assert factor(h, linv)
        work[:n] = linv
        status, _, q = dual_active_set(linv, g, c, b, lower, upper, INFINITE / 2, 10_000, work, z, lam, False)
        assert status == SOLVED
        active = work[n, :q].astype(int)
        u = work[n + 3, :q].copy()
        parameters = 3
        g_jac, b_rows = rng.standard_normal((n, parameters)), rng.standard_normal((m, parameters))
        b_rows[b >= INFINITE / 2] = 0.0
        b_jac = np.array([-b_rows[i] if i < m else np.zeros(parameters) for i in active]).reshape(q, parameters)
        x_jac, u_jac = np.empty((parameters, n)), np.empty((parameters, n))
        active_set_sensitivity(work, q, b_jac, g_jac, x_jac, u_jac)
        for scale in (1e-7, 1e-3, 1.0):
            step = scale * rng.standard_normal(parameters)
            moved_g, moved_b = g + g_jac @ step, b + b_rows @ step
            x, multipliers = z + step @ x_jac, u + step @ u_jac[:, :q]
            if np.all(multipliers >= 0.0) and satisfied(c, moved_b, lower, upper, INFINITE / 2, x, np.empty(m)):
                kept += 1
                kinds.add((bool(np.any(active < m)), bool(np.any(active >= m))))  # rows, bounds active
                assert np.max(np.abs(h @ x + moved_g - _normals(active, c, n) @ multipliers)) <= 1e-8 * (
                    1 + np.max(np.abs(moved_g)))  # stationarity on the active set; feasibility checked above
                reference, solved, _ = QpSolver().solve(h, moved_g, c, moved_b, lower, upper)
                assert solved and np.max(np.abs(x - reference)) <= 1e-8 * (1 + np.max(np.abs(x)))
            else:
                refused += 1
    assert kept >= 40 and refused >= 20 and kinds == {(False, False), (True, False), (False, True), (True, True)}


def test_satisfied_is_the_solvers_stopping_test():
    """A point meets the constraints to 1e-10 (`dual_active_set`'s tolerance), rows left out at
    INFINITE / 2 and beyond not read, bounds on both sides."""
    c = np.asfortranarray([[1.0, 1.0], [1.0, -1.0]])
    lower, upper = np.array([-1.0, -INFINITE]), np.array([1.0, INFINITE])
    slack = np.empty(2)
    assert satisfied(c, np.array([1.0, INFINITE]), lower, upper, INFINITE / 2, np.array([0.5, 0.5 + 5e-11]), slack)
    assert slack[0] == pytest.approx(-5e-11, abs=1e-15)
    assert not satisfied(c, np.array([1.0, INFINITE]), lower, upper, INFINITE / 2, np.array([0.5, 0.5 + 2e-10]), slack)
    assert not satisfied(c, np.array([10.0, 10.0]), lower, upper, INFINITE / 2, np.array([-1.0 - 2e-10, 0.0]), slack)
    assert not satisfied(c, np.array([10.0, 0.0]), lower, upper, INFINITE / 2, np.array([0.0, -1.0]), slack)
