"""The engineering verdict against hand-built traces whose answers are known by construction."""

import math

import numpy as np
import pytest

from lkfmu.control import Decision
from lkfmu.evaluation import evaluate, footprint_corners, format_evaluation, gate_exceedance
from lkfmu.geometry import vehicle_footprint
from lkfmu.params import static_parameters
from lkfmu.protocols import Gate, feasibility, iso3888_gates
from lkfmu.scenario import parse_scenario, resolve_scenario
from lkfmu.simulation import COMPLETED, DOMAIN_ERROR, RunResult, run_closed_loop
from lkfmu.trace import Trace

P = static_parameters()
HALF_WIDTH = P.wt / 2  # 0.815 m


def _scenario(evaluation: str = "", road: str = 'type = "straight"\nlength = 200.0', extra: str = ""):
    return parse_scenario(f"""
name = "hand_built"
[vehicle]
parameters = "static"
[road]
{road}
{extra}
[initial]
vx = 20.0
[controller]
n_divisions = 50
vmax = 20.0
weights = [0.75, 0.45, 0.1, 0.1]
[simulation]
t_end = 2.0
[evaluation]
{evaluation}
""")


def _decision(delta=0.0, beta=0.0, dt=0.02):
    return Decision(delta=delta, beta=beta, dt=dt, cost=dict.fromkeys(("position", "orientation", "speed",
                                                                       "slip", "total"), 0.0),
                    alpha_front=0.0, alpha_rear=0.0, predicted_state=np.zeros(6), iterations=1,
                    evaluations=1, status="converged", wall_time=1e-4)


def _run(scenario, states, times=None, deltas=None, status=COMPLETED):
    """A trace of the given states (one per step), one sample per step."""
    trace = Trace(scenario)
    times = np.arange(len(states)) * 0.02 if times is None else times
    deltas = np.zeros(len(states)) if deltas is None else deltas
    for k, (t, state, delta) in enumerate(zip(times, states, deltas)):
        if k < len(states) - 1:
            trace.record_sample(t, k, _decision(delta, dt=times[k + 1] - t), times[k + 1] - t)
        trace.record_step(t, k, np.asarray(state, dtype=float), delta, 0.0)
    return RunResult(scenario, trace, status, "hand-built", 1.0)


def _straight(y, n=40, x0=0.0, speed=20.0, psi=0.0):
    return [[x0 + speed * 0.02 * k, y, psi, speed, 0.0, 0.0] for k in range(n)]


def _check(evaluation, name):
    return next(c for c in evaluation["verdict"]["checks"] if c["check"] == name)


@pytest.mark.parametrize("over, passes", [(0.31, False), (0.29, True)])
def test_ncap_lss_allows_0_3_m_beyond_the_marking(over, passes):
    scenario = _scenario('criterion = "ncap_lss"')
    y = 1.75 + over - HALF_WIDTH  # the footprint's left edge `over` beyond the left marking
    evaluation = evaluate(_run(scenario, _straight(y)))
    lane = _check(evaluation, "lane")
    assert lane["value"] == pytest.approx(over, abs=1e-9) and lane["limit"] == 0.3
    assert lane["success"] is passes and evaluation["success"] is passes
    # the paper's table judges the CoG, which stays inside the lane: its own flag says Success
    assert evaluation["paper_table_success"] is True
    assert evaluation["verdict"]["max_lane_exceedance"] == pytest.approx(over, abs=1e-9)


def test_the_lane_criterion_takes_its_tolerance():
    states = _straight(1.75 + 0.05 - HALF_WIDTH)
    assert evaluate(_run(_scenario(), states))["success"] is False
    assert evaluate(_run(_scenario("lane_tolerance = 0.06"), states))["success"] is True


def _gates(gates) -> str:
    return 'criterion = "iso3888"\ngates = [' + ", ".join(f"[{', '.join(map(str, g))}]" for g in gates) + "]"


def test_a_touched_gate_fails_iso3888():
    gate1 = iso3888_gates(P.wt)[0]
    inside = _straight(gate1.high - HALF_WIDTH - 0.01, n=60, x0=-5.0)  # the rear 16.13 m: past gate 1's end
    touching = _straight(gate1.high - HALF_WIDTH + 0.02, n=60, x0=-5.0)
    scenario = _scenario(_gates([gate1]), 'type = "straight"\nlane_width = 4.0')
    ok, bad = evaluate(_run(scenario, inside)), evaluate(_run(scenario, touching))
    assert _check(ok, "gates")["value"] == [pytest.approx(-0.01, abs=1e-9)] and ok["success"]
    assert "note" not in _check(ok, "gates")
    assert _check(bad, "gates")["value"] == [pytest.approx(0.02, abs=1e-9)]
    assert not bad["success"] and _check(bad, "gates")["success"] is False


def test_a_run_cut_short_fails_the_gates_it_did_not_drive_through():
    """15.6 m from X = -5 m, inside gate 1's cone lines: the CoG ends at 10.6 m, the footprint
    (2.47 m behind it, 2.33 m ahead) between 8.13 and 12.93 m, still in gate 1 (0-15 m) and short
    of gates 2 (from 45 m) and 3 (from 95 m): none of them driven through, each named."""
    scenario = _scenario('criterion = "iso3888"', 'type = "straight"\nlane_width = 4.0')
    evaluation = evaluate(_run(scenario, _straight(iso3888_gates(P.wt)[0].y, x0=-5.0)))
    gates = _check(evaluation, "gates")
    assert gates["value"][1:] == [None, None] and gates["value"][0] < 0  # within gate 1's lines so far
    assert gates["success"] is False and evaluation["success"] is False
    assert gates["note"] == ("gate 1 not passed, its end at X = 15.000 m; gate 2 not reached, its entry at X = "
                             "45.000 m; gate 3 not reached, its entry at X = 95.000 m; the run ended with the "
                             "footprint between X = 8.130 and 12.930 m")
    assert "Failure (gate 1 not passed" in format_evaluation(evaluation)


def test_a_gate_beyond_the_runs_reach_fails():
    scenario = _scenario(_gates([[0.0, 10.0, 0.0, 3.0], [500.0, 510.0, 0.0, 3.0]]), 'type = "straight"\nlength = 600.0')
    evaluation = evaluate(_run(scenario, _straight(0.0)))
    gates = _check(evaluation, "gates")
    assert gates["value"] == [pytest.approx(-0.685, abs=1e-9), None] and evaluation["success"] is False
    assert gates["note"] == ("gate 2 not reached, its entry at X = 500.000 m; the run ended with the footprint "
                             "between X = 13.130 and 17.930 m")


@pytest.mark.parametrize("rear, passes", [(10.01, True), (9.99, False)])
def test_a_gate_is_driven_through_once_the_footprints_rear_is_past_its_end(rear, passes):
    """Gate 0-10 m: the run ends with the rear 2.47 m behind the CoG just past 10 m, or just short."""
    scenario = _scenario(_gates([[0.0, 10.0, 0.0, 3.0]]), 'type = "straight"\nlength = 600.0')
    evaluation = evaluate(_run(scenario, _straight(0.0, x0=rear + 2.47 - 15.6)))
    assert _check(evaluation, "gates")["success"] is passes and evaluation["success"] is passes
    assert ("note" in _check(evaluation, "gates")) is not passes


def test_a_gate_behind_the_start_was_never_entered():
    scenario = _scenario(_gates([[-50.0, -40.0, 0.0, 3.0]]), 'type = "straight"\nlength = 600.0')
    gates = _check(evaluate(_run(scenario, _straight(0.0))), "gates")
    assert gates["success"] is False and gates["value"] == [None]
    assert gates["note"].startswith("gate 1 never entered, between X = -50.000 and -40.000 m; the run ended")


@pytest.mark.parametrize("name", ["iso3888_10", "iso3888_15", "iso3888_20"])
def test_the_shipped_iso3888_runs_drive_through_every_gate(name):
    evaluation = evaluate(run_closed_loop(resolve_scenario(name)))
    gates = _check(evaluation, "gates")
    assert evaluation["success"] and gates["success"] and "note" not in gates
    assert len(gates["value"]) == 3 and all(-0.12 < v < -0.07 for v in gates["value"])


def test_explicit_gates_are_read_from_the_scenario():
    scenario = _scenario('criterion = "iso3888"\ngates = [[0.0, 10.0, 0.3, 2.0]]', 'type = "straight"\nlane_width = 4.0')
    evaluation = evaluate(_run(scenario, _straight(0.0, x0=-5.0)))
    # the footprint's right edge at -0.815, the gate's right line at 0.3 - 1.0 = -0.7
    assert _check(evaluation, "gates")["value"] == [pytest.approx(0.115, abs=1e-9)]


def test_gate_exceedance_is_exact_for_a_footprint_straddling_the_gate_end():
    """A yawed footprint half inside the strip: its Y range there from a dense sampling of it."""
    box = vehicle_footprint(10.0, 0.2, 0.15, P)
    corners = box.corners()
    gate = Gate(0.0, 10.5, 0.0, 2.0)
    u, v = np.meshgrid(np.linspace(0, 1, 801), np.linspace(0, 1, 801))
    points = (corners[0] + u[..., None] * (corners[1] - corners[0]) + v[..., None] * (corners[3] - corners[0]))
    inside = points[(points[..., 0] >= gate.x_start) & (points[..., 0] <= gate.x_end)]
    expected = max(inside[:, 1].max() - gate.high, gate.low - inside[:, 1].min())
    assert gate_exceedance(corners[None], gate) == pytest.approx(expected, abs=5e-3)
    assert gate_exceedance(corners[None], Gate(20.0, 30.0, 0.0, 2.0)) == -math.inf


def test_footprint_corners_are_the_footprint_at_every_step(rng):
    states = rng.uniform([-50, -5, -math.pi], [50, 5, math.pi], size=(20, 3))
    steps = {"X": states[:, 0], "Y": states[:, 1], "psi": states[:, 2]}
    expected = [vehicle_footprint(x, y, psi, P).corners() for x, y, psi in states]
    assert np.allclose(footprint_corners(steps, P), expected, atol=1e-12)


def test_clearance_to_each_box_is_the_gap_between_the_edges():
    boxes = """
[[obstacles]]
x0 = 28.0
xe = 32.0
epsilon = 0.0
box = { station = 30.0, offset = 2.0, length = 2.0, width = 1.0 }
[[obstacles]]
x0 = 60.0
xe = 64.0
epsilon = 0.0
box = { station = 62.0, offset = -1.0, length = 2.0, width = 0.5 }
"""
    scenario = _scenario(road='type = "straight"\nlength = 200.0\nlane_width = 6.0', extra=boxes)
    evaluation = evaluate(_run(scenario, _straight(0.0, n=200, speed=25.0)))
    # box 1's lower edge at Y = 1.5, the footprint's upper edge at 0.815: 0.685 m apart;
    # box 2 (upper edge at -0.75) overlaps the footprint (lower edge -0.815) by 0.065 m
    assert evaluation["verdict"]["box_clearances"] == [pytest.approx(0.685, abs=1e-9),
                                                       pytest.approx(-0.065, abs=1e-9)]
    assert _check(evaluation, "obstacles")["success"] is False and not evaluation["success"]


def test_deviation_settling_and_the_run_status():
    scenario = _scenario("max_deviation = 0.5\nsettling_time = 0.4\nsettled_deviation = 0.05")
    times = np.arange(40) * 0.02
    decaying = [[20 * t, 0.4 * math.exp(-t / 0.1), 0, 20, 0, 0] for t in times]
    evaluation = evaluate(_run(scenario, decaying, times))
    assert _check(evaluation, "max_deviation")["value"] == pytest.approx(0.4)
    settled = _check(evaluation, "settled after 0.4 s")
    assert settled["value"] == pytest.approx(0.4 * math.exp(-4)) and settled["success"]
    assert evaluation["success"]
    weaving = [[20 * t, 0.1 * math.sin(8 * t), 0, 20, 0, 0] for t in times]
    assert _check(evaluate(_run(scenario, weaving, times)), "settled after 0.4 s")["success"] is False
    cut_short = evaluate(_run(scenario, decaying, times, status=DOMAIN_ERROR))
    assert _check(cut_short, "completed")["success"] is False and not cut_short["success"]


def test_comfort_figures_and_bounds():
    scenario = _scenario("max_lateral_acceleration = 3.9\nmax_steering_rate = 2.0")
    times = np.arange(40) * 0.02
    circling = [[0.0, 0.0, 0.0, 20.0, 0.0, 0.2] for _ in times]  # a_y = vx r = 4 m/s^2
    deltas = np.concatenate([np.zeros(20), np.full(20, 0.03)])  # one 0.03 rad step in 0.02 s
    evaluation = evaluate(_run(scenario, circling, times, deltas))
    comfort = evaluation["verdict"]["comfort"]
    assert comfort["peak_lateral_acceleration"] == pytest.approx(4.0)
    assert comfort["peak_lateral_jerk"] == pytest.approx(0.0, abs=1e-9)
    assert comfort["peak_steering_rate"] == pytest.approx(1.5)
    assert _check(evaluation, "peak_lateral_acceleration")["success"] is False
    assert _check(evaluation, "peak_steering_rate")["success"] is True
    beyond = evaluate(_run(scenario, circling, times, np.where(deltas > 0, 0.07, 0.0)))
    assert _check(beyond, "steering")["success"] is False  # 0.07 rad beyond the 0.06 rad bound


def test_physics_forbidden_figures():
    steep = _scenario(road='type = "parabolic"\nk = 0.0125')
    figures = feasibility(steep.road.ideal_line, P, 0.06, 10.0)
    # y = k x^2 bends most at its vertex: 2k = 0.025 1/m, beyond 0.06 / (lf + lr) = 0.0207 1/m
    assert figures["max_curvature"] == pytest.approx(0.025, rel=1e-3)
    assert figures["curvature_limit"] == pytest.approx(0.06 / 2.9)
    assert figures["forbidden"] == ["curvature"]
    assert figures["lateral_acceleration_needed"] == pytest.approx(100 * 0.025, rel=1e-3)
    fast = feasibility(steep.road.ideal_line, P, 0.06, 25.0)  # 15.6 m/s^2 > mu g
    assert fast["forbidden"] == ["curvature", "friction"]
    assert fast["allowed_speed"] == pytest.approx(math.sqrt(9.81 / 0.025), rel=1e-3)


def test_format_prints_both_the_papers_table_and_the_verdict():
    evaluation = evaluate(_run(_scenario('criterion = "ncap_lss"'), _straight(1.75 + 0.31 - HALF_WIDTH)))
    text = format_evaluation(evaluation)
    assert "The paper's table: Success" in text and "Verdict: Failure (criterion ncap_lss)" in text
    assert "lane" in text and "0.310" in text


def test_a_lane_exceedance_the_start_state_had_and_that_only_shrinks_is_reported_not_failed():
    """18.11: table4's start footprint is 0.095 m over the edge and only comes in: the verdict
    said Failure (criterion lane) for the paper's own start state."""
    edge = 1.75 - HALF_WIDTH  # the footprint's left edge on the left marking
    coming_in = [[0.4 * k, edge + 0.1 - 0.005 * k, 0.0, 20.0, 0.0, 0.0] for k in range(40)]
    evaluation = evaluate(_run(_scenario(), coming_in))
    lane = _check(evaluation, "lane")
    assert lane["value"] == pytest.approx(0.1, abs=1e-9) and lane["success"] is True
    assert "start state" in lane["note"] and evaluation["success"] is True
    assert "reported, not failed" in format_evaluation(evaluation)
    # out again later, though less far than at the start: the controller's exceedance
    out_again = coming_in[:30] + [[0.4 * k, edge + 0.05, 0.0, 20.0, 0.0, 0.0] for k in range(30, 40)]
    lane = _check(evaluate(_run(_scenario(), out_again)), "lane")
    assert lane["success"] is False and "note" not in lane
    # further out than at the start: failed
    going_out = [[0.4 * k, edge + 0.1 + 0.001 * k, 0.0, 20.0, 0.0, 0.0] for k in range(40)]
    assert _check(evaluate(_run(_scenario(), going_out)), "lane")["success"] is False


def test_table4_in_process_passes_its_verdict_with_the_start_state_reported():
    from lkfmu.scenario import resolve_scenario
    from lkfmu.simulation import run_closed_loop

    evaluation = evaluate(run_closed_loop(resolve_scenario("table4")))
    lane = _check(evaluation, "lane")
    assert lane["value"] > 0.09 and lane["success"] is True and "note" in lane
    assert evaluation["success"] is True


def test_the_physics_line_is_information_about_the_ideal_line_not_a_verdict():
    """18.11: "forbidden by curvature" read as a verdict on the paper's own road."""
    evaluation = evaluate(_run(_scenario(road='type = "parabolic"\nk = 0.0125'), _straight(0.0)))
    assert evaluation["verdict"]["physics"]["forbidden"]  # the line bends sharper than steering allows
    line = next(line for line in format_evaluation(evaluation).splitlines() if line.startswith("ideal line"))
    assert "information, not a check" in line and "forbidden" not in line
