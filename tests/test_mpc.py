"""The nonlinear MPC (controller.kind = "mpc"): its prediction against the plant, its
linearisation against finite differences, symmetry, bounds, fallback, determinism, and the
closed loop on straight roads at urban and highway speeds and on the paper's scenarios."""

from pathlib import Path

import numpy as np
import pytest

from harness.compare import scenario_as
from lkfmu.control import make_controller
from lkfmu.control.mpc import MpcController
from lkfmu.control.mpc.frenet import (frenet_to_global, global_to_frenet, ideal_errors, ideal_errors_jacobian,
                                      linearise_intervals, rk4_steps, rollout)
from lkfmu.control.mpc import rti
from lkfmu.control.mpc.qp import INFINITE, feedback_qp, feedback_rows, predicted_solution, solve_condensed
from lkfmu.control.mpc.speed_profile import SpeedProfile
from lkfmu.errors import ModelDomainError, ScenarioError
from lkfmu.params import GRAVITY
from lkfmu.protocols import line_curvature
from lkfmu.scenario import load_scenario, resolve_scenario, scenario_from_data, shipped_scenarios
from lkfmu.simulation import COMPLETED, run_closed_loop
from lkfmu.vehicle import at_rest, simulate_hold

DATA = Path(__file__).parent / "data"


def _straight(speed, kind="mpc", t_end=8.0, mpc=None, offset=-1.0):
    """A straight road at `speed`, starting `offset` m off the centre line (static loads)."""
    raw = {"name": f"straight_{speed}", "vehicle": {"parameters": "static"},
           "road": {"type": "straight", "length": 400.0}, "initial": {"y": offset, "vx": speed},
           "controller": {"kind": kind, "vmax": speed, "n_divisions": int(round(t_end / 0.04))},
           "simulation": {"t_end": t_end}}
    if mpc:
        raw["mpc"] = mpc
    return scenario_from_data(raw)


@pytest.fixture(scope="module")
def table4():
    return load_scenario(DATA / "mpc_table4.toml")


def test_the_prediction_is_the_plants_integration_mapped_to_the_road(table4, rng):
    """Held commands integrated in Frenet coordinates equal lkfmu.vehicle.simulate_hold in the
    global frame: to rounding with the plant's step, to 2 mm over the horizon with the default."""
    controller = MpcController(table4.mpc, table4.road)
    centre = table4.road.centre.arrays
    state = table4.initial_state.copy()
    commands = np.column_stack([rng.uniform(-0.06, 0.06, 20), rng.uniform(-0.3, 0.3, 20)])
    for step, tolerance in ((1e-3, 1e-10), (table4.mpc.predict_step, 2e-3)):
        steps = rk4_steps(controller.lengths, np.full(20, state[3]), step, table4.vehicle)
        x = global_to_frenet(state, centre, 0.0)
        plant = state.copy()
        for k, (delta, beta) in enumerate(commands):
            status, x = rollout(x, delta, beta, controller.lengths[k], int(steps[k]), centre, table4.vehicle)
            plant = simulate_hold(plant, delta, beta, controller.lengths[k], table4.vehicle, 1e-3)
            assert status == 0
            assert np.max(np.abs(frenet_to_global(x, centre) - plant)) <= tolerance, (step, k)


def test_the_linearisation_matches_central_differences(table4, params, rng):
    """Both vehicle sets, on Table 4's curved road; the last intervals with the tires saturated
    (static loads) and hard braking."""
    centre = table4.road.centre.arrays
    n = 6
    xs = np.array([[12.0 + 3 * k, -0.4 + 0.1 * k, 0.03, 9.5, 0.2 + 0.5 * k, 0.05] for k in range(n + 1)])
    us = np.column_stack([rng.uniform(-0.05, 0.05, n), rng.uniform(-0.5, 0.5, n)])
    us[-1, 1] = -0.95
    lengths = np.full(n, 0.08)
    steps = np.full(n, 2, dtype=np.int64)
    ends, a, b = np.empty((n, 6)), np.empty((n, 6, 6)), np.empty((n, 6, 2))
    assert linearise_intervals(xs, us, lengths, steps, centre, params, ends, a, b) == 0
    h = 1e-5
    for k in range(n):
        def end(x, u):
            return rollout(x, u[0], u[1], lengths[k], 2, centre, params)[1]
        assert np.array_equal(ends[k], end(xs[k], us[k]))
        for j in range(6):
            e = np.eye(6)[j] * h
            column = (end(xs[k] + e, us[k]) - end(xs[k] - e, us[k])) / (2 * h)
            assert np.allclose(a[k][:, j], column, rtol=1e-4, atol=1e-6), (k, j)
        for j in range(2):
            e = np.eye(2)[j] * h
            column = (end(xs[k], us[k] + e) - end(xs[k], us[k] - e)) / (2 * h)
            assert np.allclose(b[k][:, j], column, rtol=1e-4, atol=1e-6), (k, j)


def test_the_errors_to_the_ideal_line_and_their_gradient(table4):
    """On Table 4's detour the deviation is the closest-point offset to the ideal line (checked
    against a dense sampling of it) and the gradient matches central differences."""
    centre, ideal = table4.road.centre.arrays, table4.road.ideal_line.arrays
    x = np.array([16.0, 0.3, 0.02, 9.5, 0.0, 0.0])
    deviation, _, _ = ideal_errors(x, centre, ideal, 16.0)
    point = frenet_to_global(x, centre)[:2]
    _, samples = table4.road.ideal_line.sample(0.001)
    assert abs(deviation) == pytest.approx(np.min(np.linalg.norm(samples - point, axis=1)), abs=1e-6)
    _, _, _, jac = ideal_errors_jacobian(x, centre, ideal, 16.0)
    h = 1e-6
    for j in range(3):
        e = np.eye(6)[j] * h
        plus, minus = ideal_errors(x + e, centre, ideal, 16.0), ideal_errors(x - e, centre, ideal, 16.0)
        assert jac[:, j] == pytest.approx([(plus[i] - minus[i]) / (2 * h) for i in range(2)], abs=1e-5)


@pytest.mark.parametrize("road", [{"type": "straight"}, {"type": "parabolic", "k": 0.004}])
def test_a_mirrored_road_and_state_give_the_mirrored_command(road):
    def controller(sign):
        raw = {"name": "mirror", "road": {**road, "k": sign * road.get("k", 0.0)},
               "initial": {"vx": 15.0}, "controller": {"kind": "mpc", "vmax": 15.0},
               "simulation": {"t_end": 1.0}}
        return make_controller(scenario_from_data(raw))

    left, right = controller(1.0), controller(-1.0)
    state = np.array([0.01, -0.7, 0.02, 15.0, 0.3, -0.05])
    mirror = np.array([1, -1, -1, 1, -1, -1])
    for _ in range(5):
        a, b = left.step(state), right.step(state * mirror)
        assert b.delta == pytest.approx(-a.delta, abs=1e-7)
        assert b.beta == pytest.approx(a.beta, abs=1e-7)
        assert b.predicted_state * mirror == pytest.approx(a.predicted_state, abs=1e-7)
        state = simulate_hold(state, a.delta, a.beta, a.dt, left.config.vehicle)


def test_the_bounds_hold_in_every_sample():
    """|delta| <= 0.06, beta in the bounds and the steering rate limit between samples, on a run
    that needs them (a slew limit of 0.5 rad/s, 1 m off the line at 10 m/s, braking to 5 m/s)."""
    scenario = _straight(10.0, t_end=3.0, mpc={"steering_rate_limit": 0.5})
    raw = dict(scenario.data, controller=dict(scenario.data["controller"], vmax=5.0))
    scenario = scenario_from_data(raw)
    result = run_closed_loop(scenario)
    delta, beta = result.trace.column("delta", "samples"), result.trace.column("beta", "samples")
    assert result.status == COMPLETED
    assert np.all(np.abs(delta) <= 0.06) and np.all((beta >= -0.99) & (beta <= 0.99))
    rates = np.abs(np.diff(np.concatenate([[0.0], delta]))) / scenario.mpc.period
    assert np.max(rates) <= 0.5 + 1e-9
    assert np.max(rates) >= 0.5 - 1e-6  # the limit binds: the test checks something
    assert np.min(beta) < -0.1  # it brakes to reach vmax


def test_a_failed_qp_falls_back_to_the_shifted_plan_and_says_so(table4, monkeypatch):
    controller = MpcController(table4.mpc, table4.road)
    state = table4.initial_state.copy()
    first = controller.step(state)
    assert first.status in ("converged", "max_iterations")
    plan = controller._us.copy()
    upper = controller._arrays["upper"]
    condense = controller._condense

    def infeasible(*args):  # a box that is empty: the QP has no solution
        status = condense(*args)
        upper[0] = controller._arrays["lower"][0] - 1.0
        return status
    monkeypatch.setattr(controller, "_condense", infeasible)
    state = simulate_hold(state, first.delta, first.beta, first.dt, table4.vehicle)
    failed = controller.step(state)
    assert failed.status == "fallback"
    # the plan's input for t = one period (interval 0 was the period; interval 1 follows it)
    assert (failed.delta, failed.beta) == (plan[1, 0], plan[1, 1])
    assert failed.cost == first.cost  # the cost of the plan it follows: finite, for the bus
    monkeypatch.undo()
    assert controller.step(state).status in ("converged", "max_iterations")


def test_non_finite_qp_data_fall_back_and_a_nan_state_is_refused(table4, monkeypatch):
    controller = MpcController(table4.mpc, table4.road)
    state = table4.initial_state.copy()
    controller.step(state)
    controller._speed_profile.speed[:] = np.nan  # in place: the kernels' arguments are the controller's arrays
    assert controller.step(state).status == "fallback"  # the speed errors, so the gradient, are NaN
    with pytest.raises(ModelDomainError, match="vy"):
        controller.step(np.array([0.01, -1.0, 0.0, 10.0, np.nan, 0.0]))


def test_two_runs_are_identical_and_the_warm_start_round_trips(table4):
    a, b = run_closed_loop(table4), run_closed_loop(table4)
    keys = ("delta", "beta", "cost", "iterations", "evaluations", "status")
    assert [[row[k] for k in keys] for row in a.trace.samples] == [[row[k] for k in keys] for row in b.trace.samples]
    first, second = MpcController(table4.mpc, table4.road), MpcController(table4.mpc, table4.road)
    state = table4.initial_state.copy()
    decision = first.step(state)
    second.restore_warm_start(first.warm_start())
    state = simulate_hold(state, decision.delta, decision.beta, decision.dt, table4.vehicle)
    assert first.step(state).delta == second.step(state).delta


def test_preparing_between_samples_changes_nothing_but_when_the_work_is_done(table4):
    """`prepare` as the ECU calls it while it waits (the first time around the expected initial
    state), and a warm start restored after it, give the commands of a controller that prepares
    inside `step`; gusts make the measurement differ from the state the preparation assumed."""
    inline, prepared = MpcController(table4.mpc, table4.road), MpcController(table4.mpc, table4.road)
    state = table4.initial_state.copy()
    prepared.prepare(state)
    for k in range(30):
        a, b = inline.step(state), prepared.step(state)
        assert (a.delta, a.beta, a.cost, a.status) == (b.delta, b.beta, b.cost, b.status)
        prepared.prepare()
        if k == 15:
            memory, prepared = prepared.warm_start(), MpcController(table4.mpc, table4.road)
            prepared.restore_warm_start(memory)
        state = simulate_hold(state, a.delta, a.beta, a.dt, table4.vehicle)
        state[4] += 0.05 if k % 7 == 3 else 0.0  # a lateral gust [m/s]
    memory = inline.warm_start()
    del memory["predicted"]  # a state saved before the split: the next sample is prepared at its measurement
    older = MpcController(table4.mpc, table4.road)
    older.restore_warm_start(memory)
    a, b = inline.step(state), older.step(state)
    assert b.status == a.status and abs(a.delta - b.delta) < 1e-4


def test_a_first_state_far_from_the_expected_one_is_prepared_anew(table4):
    """Prepared around the scenario's initial state, a first measurement 1 m aside is decided as
    without the preparation; one within the tolerance only solves the moved QP."""
    aside = table4.initial_state + np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    near = table4.initial_state + np.array([0.0, 0.01, 0.0, 0.0, 0.0, 0.0])
    for state, same in ((aside, True), (near, False)):
        inline, prepared = MpcController(table4.mpc, table4.road), MpcController(table4.mpc, table4.road)
        prepared.prepare(table4.initial_state)
        a, b = inline.step(state), prepared.step(state)
        assert (a.delta == b.delta and a.cost == b.cost) is same
        assert abs(a.delta - b.delta) < 1e-3


def test_the_feedback_moves_the_prepared_qp_to_the_measurement_to_second_order(table4):
    """`feedback_qp` (the Jacobians in dx_0 through Phi_k = A_k-1 ... A_0): the residuals and
    row bounds of the QP prepared at the predicted state, moved to a measurement dx0 away, are
    those of the QP condensed at the measurement up to O(|dx0|^2); unmoved they are off by
    O(|dx0|). The gradient, moved by its own Jacobian, is the prepared 2 R' times the moved
    residuals (R is the prepared one: the real-time iteration's)."""
    controller = MpcController(table4.mpc, table4.road)
    controller.step(table4.initial_state)
    xs, us = controller._shifted_plan(controller._predicted)
    arrays = controller._arrays
    direction = np.array([0.3, 0.2, 0.01, 0.2, 0.05, 0.02])  # u, ey, epsi, vx, vy, r

    def data():
        rhs = arrays["rhs"]
        return np.concatenate([arrays["r0"], rhs[rhs < INFINITE]])
    moved, unmoved = {}, {}
    for size in (1e-3, 1e-4):
        measured = xs.copy()
        measured[0] += size * direction
        controller._condensed(measured, us)
        exact = data()
        controller._condensed(xs, us)
        unmoved[size] = np.max(np.abs(data() - exact))
        feedback_qp(measured[0], xs[0], controller._geometry, controller._lane_bound, controller._obstacles.any,
                    arrays["rj"], arrays["r0"], arrays["r_dx0"], arrays["c_dx0"], arrays["g_dx0"], arrays["g"],
                    arrays["rhs"], np.empty(6))
        moved[size] = np.max(np.abs(data() - exact))
        n_u = arrays["rj"].shape[1]  # the gradient moved by its Jacobian: the prepared R' times the moved residuals
        assert arrays["g"][:n_u] == pytest.approx(2 * arrays["rj"].T @ arrays["r0"], rel=1e-12, abs=1e-12)
    assert 5 < unmoved[1e-3] / unmoved[1e-4] < 20  # first order
    assert 30 < moved[1e-3] / moved[1e-4] < 300  # second order
    assert moved[1e-3] < 0.05 * unmoved[1e-3]


@pytest.mark.parametrize("name", ["curve_r80_26", "table4_mpc"])
def test_the_feedback_takes_the_prepared_solution_where_it_is_the_qps(name):
    """The preparation solves its QP at the predicted state (`qp.predict_solution`); the
    feedback moves that solution with the measurement and takes it where it is the moved QP's
    (`qp.predicted_solution`): then it is the minimiser the active-set solve finds from
    scratch (on a copy of the sample's arrays), to 1e-9, with its steps. In a bend at the grip
    limit (slip rows active) and beside boxes (obstacle and lane rows), nearly every sample."""
    scenario = resolve_scenario(name)
    controller = MpcController.from_scenario(scenario)
    state, taken, samples = scenario.initial_state.copy(), 0, 0
    for _ in range(80):
        controller.prepare()
        arrays = {key: value.copy() for key, value in controller._arrays.items()}
        fin = arrays["feedback_in"]
        prepared = controller._prepared is not None and controller._prepared.decision is not None  # `command_in`'s
        decision = controller.step(state)
        samples += 1
        if not prepared or fin[rti.IN_ACTIVE] < 0:
            state = simulate_hold(state, decision.delta, decision.beta, decision.dt, scenario.vehicle)
            continue
        x0 = controller._arrays["x0"]
        shifts = feedback_rows(x0, fin[rti.IN_NODE:rti.IN_NODE + 6].copy(), arrays["geometry"], fin[rti.IN_LANE],
                               fin[rti.IN_OBSTACLES] != 0.0, arrays["c_dx0"], arrays["g_dx0"], arrays["g"],
                               arrays["rhs"], arrays["dx0"])
        qp_data = [arrays[key] for key in ("c", "rhs", "lower", "upper")]
        z = np.empty_like(arrays["z"])
        if predicted_solution(int(fin[rti.IN_ACTIVE]), arrays["dx0"], np.array(shifts), arrays["sens_x"],
                              arrays["sens_u"], *qp_data, z, np.empty_like(arrays["lam"])):
            taken += 1
            solved, steps = solve_condensed(False, arrays["h"], arrays["linv"], arrays["g"], *qp_data, 2000,
                                            arrays["work"], arrays["lam"], arrays["z"])
            assert solved and np.max(np.abs(controller._arrays["z"] - arrays["z"])) <= 1e-9
            assert np.array_equal(controller._arrays["z"], z) and decision.evaluations == fin[rti.IN_PREDICTED_STEPS]
            assert steps == decision.evaluations  # here the same active set, added in the same order
        state = simulate_hold(state, decision.delta, decision.beta, decision.dt, scenario.vehicle)
    assert taken >= 0.9 * samples


def test_where_the_prepared_solution_is_refused_the_feedback_solves_as_from_scratch():
    """A measurement kicked away from the predicted state (lateral speed and yaw rate, as a gust
    or a bump gives) moves the QP so far that the prepared active set no longer holds: the
    feedback refuses the prepared solution (`qp.predicted_solution`, on a copy) and solves by
    the active-set method after the refused check wrote into its scratch (z, the slacks); its
    solution is the from-scratch solve's on a copy of the sample's arrays, to the bit."""
    scenario = resolve_scenario("curve_r80_26")
    controller = MpcController.from_scenario(scenario)
    state, refused = scenario.initial_state.copy(), 0
    for sample in range(60):
        controller.prepare()
        arrays = {key: value.copy() for key, value in controller._arrays.items()}
        fin = arrays["feedback_in"]
        measured = state.copy()
        if sample >= 5 and sample % 3 == 0:
            measured[4:6] += (1.5, 0.3) if sample % 2 else (-1.5, -0.3)  # vy [m/s], r [rad/s]
        decision = controller.step(measured)
        if fin[rti.IN_ACTIVE] >= 0 and decision.status != "fallback":
            shifts = feedback_rows(controller._arrays["x0"], fin[rti.IN_NODE:rti.IN_NODE + 6].copy(),
                                   arrays["geometry"], fin[rti.IN_LANE], fin[rti.IN_OBSTACLES] != 0.0, arrays["c_dx0"],
                                   arrays["g_dx0"], arrays["g"], arrays["rhs"], arrays["dx0"])
            qp_data = [arrays[key] for key in ("c", "rhs", "lower", "upper")]
            if not predicted_solution(int(fin[rti.IN_ACTIVE]), arrays["dx0"], np.array(shifts), arrays["sens_x"],
                                      arrays["sens_u"], *qp_data, np.empty_like(arrays["z"]),
                                      np.empty_like(arrays["lam"])):
                refused += 1
                solved, steps = solve_condensed(False, arrays["h"], arrays["linv"], arrays["g"], *qp_data,
                                                int(fin[rti.IN_STEPS]), arrays["work"], arrays["lam"], arrays["z"],
                                                False)
                assert solved and np.array_equal(controller._arrays["z"], arrays["z"])
                assert steps == decision.evaluations
        state = simulate_hold(state, decision.delta, decision.beta, decision.dt, scenario.vehicle)
    assert refused >= 5


def test_the_condensed_states_follow_the_linearised_shooting_recursion(table4, rng):
    """build_qp's G, Phi and c (dx_k = G_k du + Phi_k dx_0 + c_k) against the recursion they
    condense, dx_k+1 = A_k dx_k + B_k du_k + F(x_k, u_k) - x_k+1, run with numpy."""
    controller = MpcController(table4.mpc, table4.road)
    controller.step(table4.initial_state)
    xs, us = controller._shifted_plan(controller._predicted)
    xs[1:] += rng.normal(scale=[0.1, 0.05, 0.01, 0.1, 0.05, 0.01], size=xs[1:].shape)  # shooting gaps
    controller._condensed(xs, us)
    arrays = controller._arrays
    for _ in range(5):
        du, dx = rng.normal(scale=0.01, size=us.shape), rng.normal(scale=0.1, size=6)
        dx0 = dx.copy()
        for k in range(len(us)):
            dx = arrays["a"][k] @ dx + arrays["b"][k] @ du[k] + arrays["ends"][k] - xs[k + 1]
            condensed_dx = (arrays["gm"][k + 1, :, :2 * k + 2] @ du.ravel()[:2 * k + 2] + arrays["phi"][k + 1] @ dx0
                            + arrays["cm"][k + 1])
            assert np.allclose(condensed_dx, dx, rtol=1e-12, atol=1e-12), k


@pytest.mark.parametrize("name", [n for n in shipped_scenarios() if resolve_scenario(n).kind == "mpc"])
def test_the_commands_equal_those_of_the_reference_solver(name):
    """The MPC's QP solver (H factorised in the preparation, bounds as bounds) and the reference
    (H factorised in the feedback, every bound a dense row) decide the same commands, to 1e-6,
    in every sample of each shipped MPC scenario (the plant driven by the reference's)."""
    scenario = resolve_scenario(name)
    reference = MpcController(scenario.mpc, scenario.road, reference=True)
    controller = MpcController(scenario.mpc, scenario.road)
    state, t, worst, samples = scenario.initial_state.copy(), 0.0, 0.0, 0
    while t < scenario.t_end - 1e-9 and not at_rest(state):
        a, b = reference.step(state), controller.step(state)
        assert a.status == b.status
        worst = max(worst, abs(a.delta - b.delta), abs(a.beta - b.beta))
        state = simulate_hold(state, a.delta, a.beta, a.dt, scenario.vehicle, scenario.step)
        t, samples = t + a.dt, samples + 1
    assert samples >= 100 and worst <= 1e-6


def _peaks(values):
    """Local maxima of |values| between sign changes."""
    signs = np.sign(values)
    cuts = np.flatnonzero(np.diff(signs) != 0) + 1
    return [float(np.max(np.abs(part))) for part in np.split(values, cuts) if len(part)]


def _decays_without_weave(result, settle=3.0, band=0.05):
    """The error settles below `band` m by `settle` s and stays; its peaks shrink after the first overshoot."""
    t, dev = result.trace.column("time"), result.trace.column("lateral_deviation")
    peaks = [p for p in _peaks(dev) if p > 1e-4]
    shrinking = all(later <= earlier + 1e-6 for earlier, later in zip(peaks[1:], peaks[2:]))
    return result.status == COMPLETED and np.max(np.abs(dev[t >= settle])) < band and shrinking


@pytest.mark.parametrize("speed", [10.0, 15.0, 20.0, 25.0, 33.0])
def test_on_a_straight_road_the_error_decays_without_weave(speed):
    result = run_closed_loop(_straight(speed))
    assert _decays_without_weave(result)
    assert abs(result.trace.column("vx")[-1] - speed) < 0.05
    assert set(result.trace.column("status", "samples")) <= {"converged", "max_iterations"}


def test_algorithm_1_fails_the_same_check_at_20_m_s():
    """The check above is not trivial: the paper's one-step search weaves and grows at 20 m/s."""
    assert not _decays_without_weave(run_closed_loop(_straight(20.0, kind="paper")))


@pytest.mark.parametrize("name", [n for n in shipped_scenarios() if resolve_scenario(n).kind == "paper"])
def test_the_papers_scenarios_with_the_mpc_touch_no_box(name):
    result = run_closed_loop(scenario_as(name, "mpc"))
    assert result.status == COMPLETED
    assert np.min(result.trace.column("obstacle_clearance")) > 0.0
    assert np.max(np.abs(result.trace.column("delta"))) <= 0.06


def test_mpc_settings_are_checked_naming_the_field():
    with pytest.raises(ScenarioError, match="mpc.intervals"):
        _straight(10.0, mpc={"intervals": 1})
    with pytest.raises(ScenarioError, match="mpc.horizon"):
        _straight(10.0, mpc={"horizon": 0.05, "period": 0.1})
    with pytest.raises(ScenarioError, match="mpc.horizn: unknown key"):
        _straight(10.0, mpc={"horizn": 1.0})
    with pytest.raises(ScenarioError, match="mpc.lateral_acceleration_fraction"):
        _straight(10.0, mpc={"lateral_acceleration_fraction": 0.0})


def test_the_speed_reference_keeps_bends_within_the_grip_and_brakes_before_them():
    """On the 80 m arc after a 60 m straight: in the arc v^2 / R is the set fraction of mu g; the
    lateral acceleration v^2 |kappa| (kappa measured from the line's sampled heading, not the
    spline's derivatives) never exceeds it; from every station the next ones are reachable
    braking at the set fraction of mu g; the straight starts at vmax."""
    line = resolve_scenario("curve_r80_30").road.centre
    mu, lateral, braking = 1.0, 0.85, 0.3
    profile = SpeedProfile(line.arrays, 30.0, mu, lateral, braking)
    arc = profile.at(np.linspace(100.0, 250.0, 31))
    assert arc == pytest.approx(np.sqrt(lateral * mu * GRAVITY * 80.0), rel=2e-3)
    stations, kappa = line_curvature(line)
    assert np.max(profile.at(stations) ** 2 * np.abs(kappa)) <= lateral * mu * GRAVITY * 1.01
    v, s = profile.speed, profile.u
    later = s[None, :] > s[:, None]
    reachable = v[None, :] ** 2 + 2 * braking * mu * GRAVITY * (s[None, :] - s[:, None]) >= v[:, None] ** 2 * 0.999
    assert np.all(reachable | ~later)
    assert profile.at(0.0) == 30.0 and profile.at(60.0) < 25.83
    straight = _straight(33.0).road.centre
    assert np.all(SpeedProfile(straight.arrays, 33.0, mu, lateral, braking).speed == 33.0)



def _infeasible_from(controller, sample):
    """Make the QP condensed for `sample` and later empty (its first box row), through `_condense`."""
    condense, calls = controller._condense, []

    def condensed(*args):
        status = condense(*args)
        calls.append(None)
        if len(calls) >= sample:
            controller._arrays["upper"][0] = controller._arrays["lower"][0] - 1.0
        return status
    controller._condense = condensed


@pytest.mark.parametrize("road", ["straight", "table4"])
def test_the_one_kernel_feedback_decides_as_the_phases_do(road, table4):
    """`rti.command_in` and `complete_in` (the feedback phase in two calls, its outputs allocated
    with the preparation, the kernels called past numba's dispatch) against the phase-by-phase
    path on the same states: equal decisions, to the bit, on a road without boxes (`finish` in
    the kernel) and with one,
    through a QP that fails (the shifted plan in the kernel) and samples prepared apart or not."""
    scenario = _straight(20.0, t_end=3.0) if road == "straight" else table4
    one, phases = MpcController.from_scenario(scenario), MpcController.from_scenario(scenario)
    phases._one_call = False
    for controller in (one, phases):
        _infeasible_from(controller, 30)
    state, decisions = scenario.initial_state.copy(), []
    for k in range(40):
        if k % 3 == 0:
            one.prepare()  # as the ECU: prepared between samples; the others prepared by `step`
            phases.prepare()
        a, b = one.step(state), phases.step(state)
        for field in ("delta", "beta", "cost", "alpha_front", "alpha_rear", "iterations", "evaluations", "status",
                      "events"):
            assert getattr(a, field) == getattr(b, field), (k, field)
        assert np.array_equal(a.predicted_state, b.predicted_state)
        decisions.append((a, a.predicted_state.copy()))
        state = simulate_hold(state, a.delta, a.beta, a.dt, scenario.vehicle)
    statuses = {d.status for d, _ in decisions}
    assert "fallback" in statuses and statuses & {"converged", "max_iterations"}  # both branches ran
    # a decision's arrays stay its own while the controller runs on
    assert all(np.array_equal(d.predicted_state, kept) for d, kept in decisions)
    assert one.warm_start() == phases.warm_start()


def test_on_a_road_with_boxes_the_command_leaves_before_the_plan_unless_a_brake_is_due():
    """With boxes, a sample at which no stop is under way or due (`NoPassageBrake.clear`) returns
    its command before the new plan is made, as on a road without (the brake decided nothing
    from the plan); the others decide the brake from the new plan first. Against the
    phase-by-phase path over the whole rough-obstacle run, which brakes: equal decisions, to the
    bit, and both kinds of sample."""
    from lkfmu.control.mpc.controller import _Commanded

    scenario = resolve_scenario("rough_obstacle_mpc")
    one, phases = MpcController.from_scenario(scenario), MpcController.from_scenario(scenario)
    phases._one_call = False
    state, early = scenario.initial_state.copy(), []
    for _ in range(int(scenario.t_end / scenario.mpc.period)):
        a, b = one.step(state), phases.step(state)
        early.append(type(a) is _Commanded)
        for field in ("delta", "beta", "cost", "alpha_front", "alpha_rear", "status", "events"):
            assert getattr(a, field) == getattr(b, field), field
        assert np.array_equal(a.predicted_state, b.predicted_state)
        one.prepare()
        state = simulate_hold(state, a.delta, a.beta, a.dt, scenario.vehicle)
        if at_rest(state):
            break
    assert any(early) and not all(early)
    assert one.warm_start() == phases.warm_start()


def test_a_decision_read_late_is_the_one_read_at_once():
    """The feedback phase returns the Decision once its command is known, before its cost, slip
    angles and predicted state are computed (at their first read or the controller's next
    call): read at once, after the next preparation or at the end, pickled or copied, they are
    the same."""
    import copy
    import pickle
    from dataclasses import fields

    from lkfmu.control.base import Decision

    scenario = _straight(20.0, t_end=2.0)
    now, late = MpcController.from_scenario(scenario), MpcController.from_scenario(scenario)
    state, kept = scenario.initial_state.copy(), []
    for k in range(30):
        for controller in (now, late):
            controller.prepare()
        a, b = now.step(state), late.step(state)
        assert k == 0 or "cost" not in vars(b)  # prepared: the command out first
        kept.append(((a.delta, a.beta, a.cost, a.alpha_front, a.alpha_rear, a.predicted_state.copy(), a.status), b))
        state = simulate_hold(state, a.delta, a.beta, a.dt, scenario.vehicle)
    late.prepare()
    for read, b in kept[:-1]:  # made whole by the controller's next call
        assert (b.delta, b.beta, b.cost, b.alpha_front, b.alpha_rear) == read[:5]
        assert np.array_equal(b.predicted_state, read[5]) and b.status == read[6]
    last = kept[-1][1]
    for made in (pickle.loads(pickle.dumps(last)), copy.deepcopy(last), copy.copy(last)):
        assert type(made) is Decision
        for field in fields(Decision):
            assert np.array_equal(getattr(made, field.name), getattr(last, field.name)), field.name
    assert last.cost == kept[-1][0][2] and now.warm_start() == late.warm_start()


def test_without_numba_the_mpc_gives_the_same_commands(table4):
    """The FMUs may run where numba is missing: the kernels as plain Python decide the same."""
    import json
    import os
    import subprocess
    import sys

    script = ("import json, sys; from lkfmu.scenario import load_scenario; from lkfmu.control import make_controller\n"
              "s = load_scenario(sys.argv[1]); c = make_controller(s)\n"
              "print(json.dumps([[d.delta, d.beta] for d in (c.step(s.initial_state) for _ in range(2))]))")
    done = subprocess.run([sys.executable, "-c", script, str(DATA / "mpc_table4.toml")], capture_output=True,
                          text=True, check=True, env={**os.environ, "NUMBA_DISABLE_JIT": "1"})
    controller = make_controller(table4)
    compiled = [[d.delta, d.beta] for d in (controller.step(table4.initial_state) for _ in range(2))]
    assert np.allclose(json.loads(done.stdout), compiled, rtol=0, atol=1e-9)


@pytest.mark.parametrize("mpc", [None, {"horizon": 1.0, "intervals": 7, "period": 0.03}])
def test_the_shifted_plan_interpolates_as_np_interp_to_the_bit(mpc, rng):
    controller = make_controller(_straight(10.0, mpc=mpc))
    times, period, shift = controller.times, controller.config.period, controller._shift
    for _ in range(50):
        xs = rng.normal(size=(len(times), 6)) * rng.uniform(0.1, 100.0)
        expected = np.column_stack([np.interp(times + period, times, xs[:, i]) for i in range(6)])
        assert np.array_equal(shift.states(xs), expected)
    midpoints = 0.5 * (times[1:] + times[:-1]) + period  # each new interval's input: the one in force there
    assert all(times[k] <= m < times[k + 1] or (k == len(times) - 2 and m >= times[k])
               for k, m in zip(shift.inputs, midpoints))
