"""Standstill (issue 9): a vehicle braked to rest comes to rest and stays there, and a run that
stops ends as `stopped`, not as an error: in the plant, the closed loop, the vehicle FMU and
the co-simulation over CAN (the actuator's fallback brakes the car to a halt)."""

import numpy as np
import pytest

from harness.can.loop import CanOptions
from lkfmu.control import make_controller
from lkfmu.control.base import MIN_SPEED
from lkfmu.errors import ModelDomainError
from harness.cosim import CosimOptions, cosimulate
from lkfmu.evaluation import evaluate
from lkfmu.fmu.vehicle import VehicleModel
from lkfmu.scenario import load_scenario, resolve_scenario
from lkfmu.simulation import STOPPED, run_closed_loop
from lkfmu.vehicle import V_STOP, VX, X, at_rest, plant_step
from test_scenario import MINIMAL


def _braking_deceleration(p, beta):
    """|beta| mu times the four wheel loads over the mass (eq. 6, 1 and 4-5 with delta = 0)."""
    return abs(beta) * p.mu * 2 * (p.fz_front + p.fz_rear) / p.m


def test_hard_braking_from_5_m_s_comes_to_rest_where_physics_says(params):
    state, h, beta = np.array([0.0, 0.0, 0.0, 5.0, 0.0, 0.0]), 1e-3, -0.99
    speeds = []
    for _ in range(2000):
        state = plant_step(state, 0.0, beta, h, params)
        speeds.append(state[VX])
    assert min(speeds) >= 0.0 and at_rest(state)
    a = _braking_deceleration(params, beta)
    # it rests once vx < V_STOP: between the full stopping distance and that less the last bit
    assert (5.0**2 - V_STOP**2) / (2 * a) - 0.01 <= state[X] <= 5.0**2 / (2 * a) + 0.01
    held = plant_step(state, 0.05, 0.5, h, params)  # at rest whatever the command
    assert np.array_equal(held, state)


def test_a_closed_loop_run_braked_to_rest_ends_stopped(tmp_path):
    path = tmp_path / "stop.toml"
    path.write_text(MINIMAL.replace("vmax = 5.0", "vmax = 0.01").replace("t_end = 1.0", "t_end = 3.0"))
    result = run_closed_loop(load_scenario(path))
    assert result.status == STOPPED and "came to rest" in result.message
    vx = result.trace.column("vx")
    assert vx.min() >= 0.0 and vx[-1] == 0.0
    assert result.trace.column("time")[-1] < 3.0  # it ended where it stopped
    evaluation = evaluate(result)
    assert evaluation["status"] == STOPPED and "came to rest" in evaluation["message"]
    assert any("came to rest" in text for _, _, text in result.trace.events)


def test_the_vehicle_fmu_model_stays_at_rest_without_discarding():
    logged = []
    model = VehicleModel(lambda message, level: logged.append(message))
    variables = {v.name: v for v in model.variables()}
    variables["initial.vx"].setter(5.0)
    variables["initial.vy"].setter(0.0)
    model.exit_initialization_mode()
    variables["beta"].setter(-0.99)
    speeds = []
    for k in range(1000):
        assert model.do_step(k * 1e-3, 1e-3)
        speeds.append(variables["vx"].getter())
    assert min(speeds) >= 0.0 and speeds[-1] == 0.0 and not logged
    assert variables["fx_front"].getter() == 0.0 and variables["alpha_front"].getter() == 0.0


@pytest.fixture(scope="module")
def fmus(fmi2_fmus, tmp_path_factory):
    return fmi2_fmus, tmp_path_factory.mktemp("cache")


def test_the_can_fallback_brakes_a_cosimulation_to_a_stop_not_an_error(fmus, tmp_path):
    """Every command dropped from 0.3 s: the actuator falls back to beta = -0.2 and brakes the
    car from about 10 m/s to rest within Table 4's 2 s (9.4 m/s^2 with the paper's loads)."""
    (paths, cache) = fmus
    scenario = resolve_scenario("table4")
    options = CosimOptions(controller_fmu=paths["LaneKeepingController"], vehicle_fmu=paths["VehicleDynamics"],
                           cache=cache, can=CanOptions(faults=("drop:start=0.3",)), log_directory=tmp_path)
    result = cosimulate(scenario, options)
    assert result.status == STOPPED, result.message
    assert result.extra["can"]["fallbacks"] >= 1
    vx = result.trace.column("vx")
    assert vx.min() >= 0.0 and vx[-1] == 0.0
    stop_time = result.trace.column("time")[-1]
    assert stop_time < scenario.t_end


@pytest.mark.parametrize("name", ["table4", "table4_mpc"])
def test_controllers_refuse_a_car_slower_than_their_floor_and_steer_one_just_above(name):
    scenario = resolve_scenario(name)
    for vx in (0.9 * MIN_SPEED, 1e-8, 9.3e-265, 5e-324):  # the fuzz found 9.3e-265: a division by zero
        state = scenario.initial_state.copy()
        state[VX] = vx
        with pytest.raises(ModelDomainError, match="vx="):
            make_controller(scenario).step(state)
    state = scenario.initial_state.copy()
    state[VX] = 2 * MIN_SPEED
    decision = make_controller(scenario).step(state)
    assert np.isfinite([decision.delta, decision.beta, decision.cost["total"]]).all()
