"""Each component of eq. 25 against its closed form."""

import math

import pytest

from lkfmu.cost import cost_components, cost_params, slip_barrier
from lkfmu.road import parabolic_line, straight_line

P = cost_params(0.45, 0.35, 0.1, 1.0, vmax=10.0)


def _at_rest_barrier(cp):
    return cp.lam - 2 * math.tanh(cp.kappa * cp.slip_limit)


def test_every_component_vanishes_on_the_ideal_line_at_vmax_aligned(params):
    line = parabolic_line(0.006)
    x = 20.0
    heading = line.heading(x)
    state = [x, 0.006 * x**2, heading, 10.0, 0.0, 0.0]
    parts = cost_components(state, 0.0, line, params, P)
    assert parts["position"] < 1e-20
    assert parts["orientation"] < 1e-20
    assert parts["speed"] == 0.0
    # lambda - 2 tanh(kappa xi_t) at alpha = 0, four wheels: below 1e-9 with the defaults
    assert parts["slip"] == pytest.approx(4 * P.p4 * _at_rest_barrier(P) ** 2)
    assert parts["slip"] < 1e-9
    exact = cost_params(0.45, 0.35, 0.1, 1.0, vmax=10.0, lam=2 * math.tanh(100.0 * math.radians(4)))
    assert cost_components(state, 0.0, line, params, exact)["slip"] < 1e-28


@pytest.mark.parametrize("offset", [0.2, -0.5, 1.3])
def test_position_term_is_p1_ds_to_the_fourth(params, offset):
    parts = cost_components([5.0, offset, 0.0, 10.0, 0.0, 0.0], 0.0, straight_line(), params, P)
    assert parts["position"] == pytest.approx(P.p1 * offset**4, rel=1e-12)


@pytest.mark.parametrize("theta", [0.05, -0.2, 1.0, math.pi - 0.1])
def test_orientation_term_is_p2_sin_theta_to_the_fourth(params, theta):
    parts = cost_components([5.0, 0.0, theta, 10.0, 0.0, 0.0], 0.0, straight_line(), params, P)
    assert parts["orientation"] == pytest.approx(P.p2 * math.sin(theta) ** 4, rel=1e-9)


def test_orientation_uses_the_global_velocity_not_the_heading(params):
    # heading along the road but sliding sideways: theta = atan(vy / vx)
    parts = cost_components([5.0, 0.0, 0.0, 10.0, 1.0, 0.0], 0.0, straight_line(), params, P)
    theta = math.atan2(1.0, 10.0)
    assert parts["orientation"] == pytest.approx(P.p2 * math.sin(theta) ** 4, rel=1e-9)


@pytest.mark.parametrize("speed", [4.0, 9.0, 13.0])
def test_speed_term_is_p3_speed_error_squared(params, speed):
    parts = cost_components([5.0, 0.0, 0.0, speed, 0.0, 0.0], 0.0, straight_line(), params, P)
    assert parts["speed"] == pytest.approx(P.p3 * (10.0 - speed) ** 2)


def test_slip_barrier_is_zero_inside_and_lambda_outside():
    assert abs(slip_barrier(0.0, P)) < 1e-5
    assert abs(slip_barrier(0.5 * P.slip_limit, P)) < 1e-2
    assert slip_barrier(P.slip_limit, P) == pytest.approx(P.lam - math.tanh(2 * P.kappa * P.slip_limit))
    assert slip_barrier(0.5, P) == pytest.approx(P.lam, abs=1e-9)
    assert slip_barrier(-0.5, P) == pytest.approx(P.lam, abs=1e-9)
    assert slip_barrier(0.03, P) == pytest.approx(slip_barrier(-0.03, P))


def test_slip_term_sums_four_wheels(params):
    # steering 0.3 rad with no yaw or sideslip: front slip -0.3 (beyond), rear 0 (inside)
    parts = cost_components([5.0, 0.0, 0.0, 10.0, 0.0, 0.0], 0.3, straight_line(), params, P)
    expected = P.p4 * (2 * slip_barrier(-0.3, P) ** 2 + 2 * slip_barrier(0.0, P) ** 2)
    assert parts["slip"] == pytest.approx(expected)
    assert parts["total"] == pytest.approx(sum(parts[k] for k in ("position", "orientation", "speed", "slip")))


def test_cost_parameters_are_validated():
    with pytest.raises(ValueError, match="p2"):
        cost_params(1, -1, 1, 1, vmax=5)
    with pytest.raises(ValueError, match="vmax"):
        cost_params(1, 1, 1, 1, vmax=0)
