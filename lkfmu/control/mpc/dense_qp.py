"""A small dense QP solver: the dual active-set method of Goldfarb and Idnani (1983).

    min 1/2 x' H x + g' x   s.t.   N x >= b        (H symmetric positive definite)

It starts from the unconstrained minimum and adds the most violated constraint at a time,
dropping those whose multiplier would turn negative, keeping the factor J = L^-T Q of the
active set up to date with Givens rotations (the method of quadprog and eiquadprog). It
terminates in finitely many steps with the exact solution, or reports the QP infeasible; no
tolerance-driven iterations, no history between calls, so it is deterministic. For the MPC's
condensed QP (2N inputs and a few slacks, most constraints inactive) it needs one Cholesky
factorisation and a few O(n^2) updates per active constraint.
"""

import math

import numpy as np

from lkfmu._jit import kernel

SOLVED, INFEASIBLE, NOT_POSITIVE_DEFINITE, ITERATION_LIMIT = range(4)
_VIOLATION = 1e-10  # a constraint counts as violated beyond this (units of its row)
_TINY = 1e-14


@kernel
def _givens(a, b):
    """(c, s, h) with [c s; -s c] [a; b] = [h; 0]."""
    h = math.hypot(a, b)
    if h == 0.0:
        return 1.0, 0.0, 0.0
    return a / h, b / h, h


@kernel
def _add_constraint(jm, rm, d, q):
    """Rotate d[q:] onto d[q] (applying the rotations to J's columns); R's new column is d[:q+1].
    Returns False if the constraint depends linearly on the active ones."""
    n = jm.shape[0]
    for j in range(n - 1, q, -1):
        c, s, h = _givens(d[j - 1], d[j])
        if s == 0.0:
            continue
        d[j - 1] = h
        d[j] = 0.0
        for i in range(n):
            a, b = jm[i, j - 1], jm[i, j]
            jm[i, j - 1] = c * a + s * b
            jm[i, j] = -s * a + c * b
    if abs(d[q]) <= _TINY:
        return False
    for i in range(q + 1):
        rm[i, q] = d[i]
    return True


@kernel
def _drop_constraint(jm, rm, active, u, q, k):
    """Remove the k-th active constraint: shift R's columns, restore its triangle with Givens
    rotations (applied to J's columns too). Returns the new q."""
    n = jm.shape[0]
    for col in range(k, q - 1):
        active[col] = active[col + 1]
        u[col] = u[col + 1]
        for i in range(n):
            rm[i, col] = rm[i, col + 1]
    for i in range(n):
        rm[i, q - 1] = 0.0
    q -= 1
    for j in range(k, q):
        c, s, h = _givens(rm[j, j], rm[j + 1, j])
        if s == 0.0:
            continue
        rm[j, j] = h
        rm[j + 1, j] = 0.0
        for col in range(j + 1, q):
            a, b = rm[j, col], rm[j + 1, col]
            rm[j, col] = c * a + s * b
            rm[j + 1, col] = -s * a + c * b
        for i in range(n):
            a, b = jm[i, j], jm[i, j + 1]
            jm[i, j] = c * a + s * b
            jm[i, j + 1] = -s * a + c * b
    return q


@kernel
def inequality_rows(c, upper_rows, lower, upper, infinite):
    """(N, b) of N x >= b from C x <= upper_rows and lower <= x <= upper; bounds at or beyond
    `infinite` are left out."""
    m, n = c.shape
    count = 0
    for i in range(m):
        if upper_rows[i] < infinite:
            count += 1
    for j in range(n):
        if lower[j] > -infinite:
            count += 1
        if upper[j] < infinite:
            count += 1
    nm = np.zeros((count, n))
    b = np.empty(count)
    row = 0
    for i in range(m):
        if upper_rows[i] < infinite:
            for j in range(n):
                nm[row, j] = -c[i, j]
            b[row] = -upper_rows[i]
            row += 1
    for j in range(n):
        if lower[j] > -infinite:
            nm[row, j] = 1.0
            b[row] = lower[j]
            row += 1
        if upper[j] < infinite:
            nm[row, j] = -1.0
            b[row] = -upper[j]
            row += 1
    return nm, b


@kernel
def solve_qp(h, g, nm, b, max_steps):
    """Solve min 1/2 x'Hx + g'x s.t. nm x >= b. Returns (x, multipliers (m,), status, steps)."""
    n, m = h.shape[0], nm.shape[0]
    x = np.zeros(n)
    lam = np.zeros(m)
    # J = L^-T from the Cholesky factor H = L L'
    lm = np.zeros((n, n))
    for j in range(n):
        acc = h[j, j]
        for k in range(j):
            acc -= lm[j, k] * lm[j, k]
        if not acc > 0.0:
            return x, lam, NOT_POSITIVE_DEFINITE, 0
        lm[j, j] = math.sqrt(acc)
        for i in range(j + 1, n):
            acc = h[i, j]
            for k in range(j):
                acc -= lm[i, k] * lm[j, k]
            lm[i, j] = acc / lm[j, j]
    linv = np.zeros((n, n))  # L^-1, lower triangular
    for j in range(n):
        linv[j, j] = 1.0 / lm[j, j]
        for i in range(j + 1, n):
            acc = 0.0
            for k in range(j, i):
                acc -= lm[i, k] * linv[k, j]
            linv[i, j] = acc / lm[i, i]
    jm = linv.T.copy()
    rm = np.zeros((n, n))
    x = -np.dot(jm, np.dot(jm.T, g))  # unconstrained minimum -H^-1 g
    active = np.zeros(n, dtype=np.int64)
    is_active = np.zeros(m, dtype=np.bool_)
    u = np.zeros(n + 1)
    q = 0
    steps = 0
    d = np.empty(n)
    z = np.empty(n)
    r = np.empty(n)
    while True:
        # the most violated constraint
        p, worst = -1, -_VIOLATION
        for i in range(m):
            if not is_active[i]:
                slack = np.dot(nm[i], x) - b[i]
                if slack < worst:
                    p, worst = i, slack
        if p < 0:
            for k in range(q):
                lam[active[k]] = u[k]
            return x, lam, SOLVED, steps
        u_plus = 0.0
        while True:
            steps += 1
            if steps > max_steps:
                return x, lam, ITERATION_LIMIT, steps
            d[:] = np.dot(jm.T, nm[p])
            for i in range(n):  # primal step direction z = J[:, q:] d[q:]
                acc = 0.0
                for j in range(q, n):
                    acc += jm[i, j] * d[j]
                z[i] = acc
            for k in range(q - 1, -1, -1):  # dual step direction: R r = d[:q]
                acc = d[k]
                for j in range(k + 1, q):
                    acc -= rm[k, j] * r[j]
                r[k] = acc / rm[k, k]
            t1, drop = math.inf, -1  # partial step: an active multiplier reaches zero
            for k in range(q):
                if r[k] > 0.0 and u[k] / r[k] < t1:
                    t1, drop = u[k] / r[k], k
            zn = np.dot(z, nm[p])
            slack = np.dot(nm[p], x) - b[p]
            t2 = -slack / zn if abs(zn) > _TINY else math.inf  # full step: p becomes tight
            t = min(t1, t2)
            if t == math.inf:
                return x, lam, INFEASIBLE, steps
            if t2 < math.inf:
                x += t * z
            for k in range(q):
                u[k] -= t * r[k]
            u_plus += t
            if t2 <= t1:  # full step: p joins the active set
                if not _add_constraint(jm, rm, d, q):
                    return x, lam, INFEASIBLE, steps
                active[q] = p
                u[q] = u_plus
                is_active[p] = True
                q += 1
                break
            is_active[active[drop]] = False  # partial step: drop the blocking constraint
            q = _drop_constraint(jm, rm, active, u, q, drop)
