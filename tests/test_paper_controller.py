"""Algorithm 1: bounds, determinism, direction of the response, and the two solvers."""

import dataclasses

import numpy as np
import pytest

from lkfmu.control.paper import ControllerConfig, LaneKeepingController
from lkfmu.cost import cost_components, cost_params
from lkfmu.params import paper_parameters
from lkfmu.road import parabolic_line, straight_line
from lkfmu.vehicle import simulate_hold

VEHICLE = paper_parameters()
CONFIG = ControllerConfig(VEHICLE, cost_params(0.75, 0.45, 0.1, 0.1, vmax=9.5), dt_max=0.04)


def _random_states(rng, n):
    return [np.array([rng.uniform(0, 30), rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3),
                      rng.uniform(2, 20), rng.uniform(-1, 1), rng.uniform(-0.3, 0.3)]) for _ in range(n)]


def test_decisions_never_leave_the_bounds(rng):
    controller = LaneKeepingController(CONFIG, parabolic_line(0.005))
    lower, upper = CONFIG.lower, CONFIG.upper
    assert lower[2] == pytest.approx(0.05 * 0.04) and upper[2] == 0.04
    for state in _random_states(rng, 150):
        decision = controller.step(state)
        command = np.array([decision.delta, decision.beta, decision.dt])
        assert np.all(command >= lower) and np.all(command <= upper), command
        assert decision.status in ("converged", "stalled", "max_iterations")


def test_same_inputs_give_the_same_outputs_bit_for_bit(rng):
    states = _random_states(rng, 20)
    runs = []
    for _ in range(2):
        controller = LaneKeepingController(CONFIG, parabolic_line(0.005))
        runs.append([controller.step(s) for s in states])
    for a, b in zip(*runs):
        assert (a.delta, a.beta, a.dt, a.cost, a.iterations) == (b.delta, b.beta, b.dt, b.cost, b.iterations)
        assert np.array_equal(a.predicted_state, b.predicted_state)


def test_reported_cost_is_the_cost_of_the_predicted_state():
    controller = LaneKeepingController(CONFIG, straight_line())
    state = np.array([0.0, 0.8, 0.0, 9.0, 0.0, 0.0])
    decision = controller.step(state)
    end = simulate_hold(state, decision.delta, decision.beta, decision.dt, VEHICLE, CONFIG.predict_step)
    np.testing.assert_allclose(decision.predicted_state, end, rtol=1e-10)
    parts = cost_components(end, decision.delta, straight_line(), VEHICLE, CONFIG.cost)
    assert decision.cost == pytest.approx(parts)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_steers_back_towards_the_line(side):
    controller = LaneKeepingController(CONFIG, straight_line())
    decision = controller.step([0.0, side * 0.8, 0.0, 9.5, 0.0, 0.0])
    assert np.sign(decision.delta) == -side


def test_brakes_above_vmax_and_accelerates_below():
    controller = LaneKeepingController(CONFIG, straight_line())
    assert controller.step([0.0, 0.0, 0.0, 14.0, 0.0, 0.0]).beta < -0.5
    controller.reset()
    assert controller.step([0.0, 0.0, 0.0, 5.0, 0.0, 0.0]).beta > 0.5


def test_lm_is_at_least_as_good_as_the_reference_lbfgsb(rng):
    lm = LaneKeepingController(CONFIG, parabolic_line(0.005))
    reference = LaneKeepingController(dataclasses.replace(CONFIG, solver="lbfgsb", max_iterations=200),
                                      parabolic_line(0.005))
    worse = 0
    for state in _random_states(rng, 40):
        lm.reset()
        reference.reset()
        a, b = lm.step(state), reference.step(state)
        if a.cost["total"] > b.cost["total"] * (1 + 1e-3) + 1e-9:
            worse += 1
    assert worse <= 2


@pytest.mark.parametrize("change, words", [
    ({"delta_bounds": (0.1, -0.1)}, "delta_bounds"),
    ({"beta_bounds": (-1.0, 0.5)}, "beta_bounds"),
    ({"dt_max": 0.0}, "dt_max"),
    ({"solver": "newton"}, "solver"),
    ({"max_iterations": 0}, "max_iterations"),
])
def test_bad_configuration_is_rejected(change, words):
    with pytest.raises(ValueError, match=words):
        dataclasses.replace(CONFIG, **change)
