"""The shipped test protocols against their public definitions, and the NMPC passing them."""

import math
import tomllib

import numpy as np
import pytest

from lkfmu.evaluation import evaluate, gate_exceedance
from lkfmu.geometry import vehicle_footprint
from lkfmu.params import static_parameters
from lkfmu.protocols import (FALCONE_TANH, NCAP_LSS_SPEED, falcone_tanh, feasibility, iso3888_gates,
                             iso3888_path, shipped_tracks)
from lkfmu.road import read_track_csv
from lkfmu.scenario import resolve_scenario, resolve_scenario_path, scenario_from_data, shipped_scenarios
from lkfmu.simulation import COMPLETED, run_closed_loop

P = static_parameters()
PROTOCOLS = [name for name in shipped_scenarios() if resolve_scenario(name).kind == "mpc"]


def test_iso3888_gates_are_the_standards():
    b = 1.8
    g1, g2, g3 = iso3888_gates(b, start=5.0)
    assert [g.width for g in (g1, g2, g3)] == pytest.approx([1.1 * b + 0.25, 1.2 * b + 0.25, 1.3 * b + 0.25])
    # sections 15 m gate, 30 m free, 25 m gate, 25 m free, 15 m gate
    assert [(g.x_start, g.x_end) for g in (g1, g2, g3)] == [(5.0, 20.0), (50.0, 75.0), (100.0, 115.0)]
    assert g2.low - g1.low == pytest.approx(3.5)  # right-hand cone lines 3.5 m apart
    assert g3.low == pytest.approx(g1.low) and g1.y == 0.0


def test_the_iso_ideal_path_clears_every_gate_with_the_footprint_on_it():
    """A car driven exactly on the path (heading along it) touches no cone line: 9 cm to spare,
    and the path bends at most 0.0127 1/m, 62 % of what the 0.06 rad bound reaches."""
    x = np.arange(-10.0, 130.0, 0.05)
    y = iso3888_path(x, P.wt)
    psi = np.arctan(np.gradient(y, x))
    corners = np.array([vehicle_footprint(a, b, c, P).corners() for a, b, c in zip(x, y, psi)])
    margins = [gate_exceedance(corners, gate) for gate in iso3888_gates(P.wt)]
    assert max(margins) < -0.09
    scenario = resolve_scenario("iso3888_20")
    figures = feasibility(scenario.road.ideal_line, P, 0.06, 20.0)
    assert figures["max_curvature"] == pytest.approx(0.0127, abs=2e-4) and not figures["forbidden"]


def test_shipped_tracks_are_the_protocol_definitions():
    folder = resolve_scenario_path("iso3888_10").parent / "tracks"
    for name, points in shipped_tracks().items():
        assert np.allclose(read_track_csv(folder / name), points, atol=1e-6), name


def test_the_tanh_lane_change_is_falcones():
    assert (FALCONE_TANH["dy1"], FALCONE_TANH["dy2"]) == (4.05, 5.7)
    x = np.linspace(-200.0, 400.0, 60001)
    y = falcone_tanh(x)
    assert y[0] == pytest.approx(0.0, abs=1e-9) and y[-1] == pytest.approx(4.05 - 5.7, abs=1e-9)
    # the first change reaches dy1 (the tanh's full rise), the second comes down by dy2: their
    # slopes integrate to them separately
    z1 = 2.4 / 25 * (x - 27.19) - 1.2
    rise = np.trapezoid(4.05 / 2 * 2.4 / 25 / np.cosh(z1) ** 2, x)
    assert rise == pytest.approx(4.05, rel=1e-6)
    # curvature from the analytic derivatives of eq. 20, against the scenario's figure
    z2 = 2.4 / 21.95 * (x - 56.46) - 1.2
    d1 = 4.05 / 2 * (2.4 / 25) / np.cosh(z1) ** 2 - 5.7 / 2 * (2.4 / 21.95) / np.cosh(z2) ** 2
    d2 = (-4.05 * (2.4 / 25) ** 2 * np.tanh(z1) / np.cosh(z1) ** 2
          + 5.7 * (2.4 / 21.95) ** 2 * np.tanh(z2) / np.cosh(z2) ** 2)
    kappa = np.abs(d2) / (1 + d1**2) ** 1.5
    for name in ("tanh_lane_change_10", "tanh_lane_change_17"):
        scenario = resolve_scenario(name)
        figures = feasibility(scenario.road.ideal_line, P, 0.06, scenario.initial_state[3])
        assert figures["max_curvature"] == pytest.approx(kappa.max(), rel=0.01)
        assert figures["forbidden"] == ["curvature"]  # beyond 0.06 / 2.9 m: cut within 0.5 m
        assert f"{kappa.max():.4f} 1/m" in scenario.description
        assert scenario.data["evaluation"]["max_deviation"] == 0.5 and scenario.vehicle.mu == 1.0


@pytest.mark.parametrize("side", ["left", "right"])
@pytest.mark.parametrize("lateral", ["0_2", "0_5"])
def test_the_ncap_drift_is_72_kmh_at_its_lateral_speed(side, lateral):
    scenario = resolve_scenario(f"ncap_lss_{side}_{lateral}")
    x, y, psi, vx, vy, r = scenario.initial_state
    assert NCAP_LSS_SPEED == pytest.approx(20.0) and math.hypot(vx, vy) == pytest.approx(NCAP_LSS_SPEED)
    sign = 1 if side == "left" else -1
    assert vx * math.sin(psi) + vy * math.cos(psi) == pytest.approx(sign * float(lateral.replace("_", ".")))
    assert sign * y > 0 and scenario.data["evaluation"]["criterion"] == "ncap_lss"


def test_the_curve_beyond_the_friction_limit_says_so():
    for name, forbidden in (("curve_r80_26", []), ("curve_r80_30", ["friction"])):
        scenario = resolve_scenario(name)
        speed = scenario.initial_state[3]
        figures = feasibility(scenario.road.ideal_line, P, 0.06, speed)
        assert figures["max_curvature"] == pytest.approx(1 / 80, rel=1e-3)
        assert figures["forbidden"] == forbidden
        assert f"{speed**2 / 80:.2f} m/s^2" in scenario.description


def test_every_protocol_states_its_pass_criterion():
    assert len(PROTOCOLS) >= 15
    for name in PROTOCOLS:
        assert "Pass:" in resolve_scenario(name).description, name


def _with(name, **sections):
    """A shipped scenario with some fields replaced: _with(name, initial={"vx": 12.0})."""
    path = resolve_scenario_path(name)
    raw = tomllib.loads(path.read_text())
    for section, fields in sections.items():
        raw[section].update(fields)
    return scenario_from_data(raw, str(path), path.parent)


# the representative cases of each protocol (the whole grid: `lkfmu compare`, README)
MPC_CASES = {
    "iso3888_20": lambda: resolve_scenario("iso3888_20"),
    "ncap_lss_right_0_5": lambda: resolve_scenario("ncap_lss_right_0_5"),
    "ncap_lss_left_0_3": lambda: _with("ncap_lss_left_0_2", initial={"psi": math.asin(0.3 / 20)}),
    "tanh_lane_change_17": lambda: resolve_scenario("tanh_lane_change_17"),
    "straight_highway_33": lambda: resolve_scenario("straight_highway_33"),
    "curve_r80_26": lambda: resolve_scenario("curve_r80_26"),
    "table4_mpc": lambda: resolve_scenario("table4_mpc"),
    "rough_obstacle_mpc": lambda: resolve_scenario("rough_obstacle_mpc"),
}


@pytest.mark.parametrize("case", list(MPC_CASES))
def test_the_mpc_passes_the_protocol(case):
    scenario = MPC_CASES[case]()
    evaluation = evaluate(run_closed_loop(scenario))
    failed = [c for c in evaluation["verdict"]["checks"] if not c["success"]]
    assert evaluation["status"] == COMPLETED and evaluation["success"], failed


@pytest.mark.parametrize("case", ["dry", "wet"])
def test_the_mpc_degrades_gracefully_beyond_the_friction_limit(case):
    """curve_r80_30 asks 115 % of mu g (and on a wet road, mu 0.5 at 22 m/s, 123 %): the NMPC
    brakes on the straight, before the bend (braking in it would cost lateral grip, eq. 13), to
    below the speed the bend allows at mu g, and keeps the footprint in the lane."""
    scenario = (resolve_scenario("curve_r80_30") if case == "dry" else
                _with("curve_r80_30", vehicle={"mu": 0.5}, initial={"vx": 22.0}, controller={"vmax": 22.0}))
    allowed = math.sqrt(scenario.vehicle.mu * 9.81 * 80.0)
    assert feasibility(scenario.road.ideal_line, scenario.vehicle, 0.06, scenario.initial_state[3])["forbidden"] == [
        "friction"]
    result = run_closed_loop(scenario)
    evaluation = evaluate(result)
    assert evaluation["status"] == COMPLETED and evaluation["success"], evaluation["verdict"]["checks"]
    x, speed = result.trace.column("X"), result.trace.column("speed")
    assert speed[np.argmax(x >= 60.0)] < allowed  # at the bend's entry
