"""The MPC's dense QP solver (Goldfarb-Idnani dual active set) against the KKT conditions."""

import numpy as np
import pytest

from lkfmu.control.mpc.dense_qp import INFEASIBLE, NOT_POSITIVE_DEFINITE, SOLVED, inequality_rows, solve_qp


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
