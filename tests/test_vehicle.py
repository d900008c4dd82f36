"""The 3-DOF model (eqs. 1-5, 8-9) against hand calculations and physics."""

import math

import numpy as np
import pytest

from lkfmu.errors import ModelDomainError
from lkfmu.params import GRAVITY, paper_parameters, static_parameters, vehicle_parameters
from lkfmu.tire import lateral_force
from lkfmu.vehicle import derivatives, plant_step, simulate_hold, tire_state


def test_static_loads_carry_the_weight_and_paper_loads_do_not():
    p = static_parameters()
    assert 2 * (p.fz_front + p.fz_rear) == pytest.approx(p.m * GRAVITY)
    assert p.fz_front * p.lf == pytest.approx(p.fz_rear * p.lr)  # moment balance about the CoG
    q = paper_parameters()
    assert (q.fz_front, q.fz_rear, q.m, q.jz, q.c_alpha) == (26_719.0, 21_295.0, 2050.0, 3344.0, 80_000.0)
    assert 2 * (q.fz_front + q.fz_rear) > 2 * q.m * GRAVITY


def test_derivatives_match_the_equations_by_hand(params):
    state = np.array([1.0, 2.0, 0.3, 12.0, 0.4, 0.1])
    delta, beta = 0.03, -0.2
    p = params
    vx, vy, r = state[3:]
    alpha_f = (vy + p.lf * r) / vx - delta  # eq. 8
    alpha_r = (vy - p.lr * r) / vx  # eq. 9
    eta = math.sqrt(1 - beta**2)
    fyf = lateral_force(alpha_f, eta, p.mu, p.fz_front, p.c_alpha)
    fyr = lateral_force(alpha_r, eta, p.mu, p.fz_rear, p.c_alpha)
    fxf, fxr = beta * p.mu * p.fz_front, beta * p.mu * p.fz_rear
    Fx = [fxf * math.cos(delta) - fyf * math.sin(delta)] * 2 + [fxr] * 2
    Fy = [fxf * math.sin(delta) + fyf * math.cos(delta)] * 2 + [fyr] * 2
    expected = [
        vx * math.cos(0.3) - vy * math.sin(0.3),
        vx * math.sin(0.3) + vy * math.cos(0.3),
        r,
        vy * r + sum(Fx) / p.m,
        -vx * r + sum(Fy) / p.m,
        (p.lf * (Fy[0] + Fy[1]) - p.lr * (Fy[2] + Fy[3]) + p.wt / 2 * (-Fx[0] + Fx[1] - Fx[2] + Fx[3])) / p.jz,
    ]
    np.testing.assert_allclose(derivatives(state, delta, beta, p), expected, rtol=1e-12, atol=1e-12)
    tires = tire_state(state, delta, beta, p)
    assert (tires.alpha_front, tires.alpha_rear) == pytest.approx((alpha_f, alpha_r))


def test_straight_driving_keeps_heading_and_lateral_position(params):
    start = np.array([0.0, 0.5, 0.0, 10.0, 0.0, 0.0])
    end = simulate_hold(start, 0.0, 0.0, 3.0, params)
    assert end[1] == 0.5 and end[2] == 0.0 and end[4] == 0.0 and end[5] == 0.0
    assert end[3] == 10.0
    assert end[0] == pytest.approx(30.0, rel=1e-12)


def test_braking_decelerates_by_beta_mu_g_on_static_loads():
    p = static_parameters()
    rate = derivatives([0, 0, 0, 10.0, 0, 0], 0.0, -0.5, p)[3]
    assert rate == pytest.approx(-0.5 * p.mu * GRAVITY)


@pytest.mark.parametrize("speed", [5.0, 10.0, 20.0])
def test_steady_yaw_rate_matches_linear_single_track(speed):
    p = static_parameters()
    delta = 0.004
    end = simulate_hold([0, 0, 0, speed, 0, 0], delta, 0.0, 4.0, p)
    wheelbase = p.lf + p.lr
    axle = 2 * p.c_alpha  # both wheels of an axle
    understeer = p.m / wheelbase * (p.lr / axle - p.lf / axle)  # rad / (m/s^2)
    vx = end[3]
    theory = vx * delta / (wheelbase + understeer * vx**2)
    assert end[5] == pytest.approx(theory, rel=2e-3)


def test_mirrored_inputs_give_mirrored_paths(params):
    start = np.array([0.0, 0.3, 0.05, 9.0, 0.2, 0.04])
    mirror = np.array([1, -1, -1, 1, -1, -1])
    for delta, beta in ((0.05, 0.3), (-0.02, -0.4)):
        a = simulate_hold(start, delta, beta, 0.4, params)
        b = simulate_hold(start * mirror, -delta, beta, 0.4, params)
        np.testing.assert_allclose(b, a * mirror, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("state, delta, beta, words", [
    ([0, 0, 0, 0.0, 0, 0], 0.0, 0.0, "vx"),
    ([0, 0, 0, -3.0, 0, 0], 0.0, 0.0, "vx"),
    ([0, 0, 0, 5.0, math.nan, 0], 0.0, 0.0, "vy"),
    ([0, 0, 0, 5.0, 0, math.inf], 0.0, 0.0, "r"),
    ([0, 0, 0, 5.0, 0, 0], math.nan, 0.0, "delta"),
    ([0, 0, 0, 5.0, 0, 0], 0.0, 1.0, "beta"),
    ([0, 0, 0, 5.0, 0, 0], 0.0, -1.2, "beta"),
    ([0, 0, 5.0, 0], 0.0, 0.0, "6 entries"),
])
def test_outside_the_domain_raises_a_named_error(params, state, delta, beta, words):
    with pytest.raises(ModelDomainError, match=words):
        derivatives(state, delta, beta, params)


@pytest.mark.parametrize("state, delta, beta, words", [
    ([0, 0, 0, 5.0, math.nan, 0], 0.0, 0.0, "vy"),
    ([0, 0, 0, 5.0, 0, math.inf], 0.0, 0.0, "r"),
    ([2e6, 0, 0, 5.0, 0, 0], 0.0, 0.0, "X=2e\\+06 beyond"),
    ([0, 0, 0, 5.0, 0, 0], math.nan, 0.0, "delta"),
    ([0, 0, 0, 5.0, 0, 0], 0.0, 1.0, "beta"),
    ([0, 0, 0, 5.0, 0, 0], 0.0, math.nan, "beta"),
    ([0, 0, 5.0, 0], 0.0, 0.0, "6 entries"),
])
def test_the_plant_rejects_a_moving_state_outside_the_domain_by_name(params, state, delta, beta, words):
    with pytest.raises(ModelDomainError, match=words):
        plant_step(state, delta, beta, 1e-3, params)


def test_a_plant_step_is_one_classical_rk4_step_of_the_derivatives(params):
    state, delta, beta, h = np.array([1.0, 2.0, 0.3, 12.0, 0.4, 0.1]), 0.03, -0.2, 1e-3
    k1 = derivatives(state, delta, beta, params)
    k2 = derivatives(state + h / 2 * k1, delta, beta, params)
    k3 = derivatives(state + h / 2 * k2, delta, beta, params)
    k4 = derivatives(state + h * k3, delta, beta, params)
    expected = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(plant_step(state, delta, beta, h, params), expected, rtol=1e-14, atol=1e-14)


def test_leaving_the_domain_while_integrating_raises():
    with pytest.raises(ModelDomainError, match="vx must stay > 0"):
        simulate_hold([0, 0, 0, 1.0, 0, 0], 0.0, -0.99, 2.0, paper_parameters())


def test_parameters_are_validated():
    fields = paper_parameters()._asdict()
    with pytest.raises(ValueError, match="m must be > 0"):
        vehicle_parameters(**{**fields, "m": -1.0})
    with pytest.raises(ValueError, match="mu"):
        vehicle_parameters(**{**fields, "mu": 1.5})
    with pytest.raises(ValueError, match="missing"):
        vehicle_parameters(m=1.0)
