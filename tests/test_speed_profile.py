"""The MPC's speed reference (lkfmu/control/mpc/speed_profile.py) against its equations, computed
here station by station in plain Python: the stations SPACING m of arc apart (the next one
SPACING / g further in u, g = |c'(u)|), v_bend = min(vmax, sqrt(f_lat mu g / |kappa|)) with kappa
= (X' Y'' - Y' X'') / g^3, and the backward pass of the braking at f_brake mu g over the
trapezoid rule's arcs; bit for bit on every shipped MPC scenario and on random roads, and within
rounding of v_ref's definition as a minimum over the stations ahead."""

import math

import numpy as np
import pytest

from lkfmu.control.mpc.speed_profile import SPACING, SpeedProfile
from lkfmu.params import GRAVITY
from lkfmu.road import line_values, waypoint_line
from lkfmu.scenario import resolve_scenario, shipped_scenarios


def _metric(line, u: float) -> tuple[float, float]:
    """g = |c'(u)| and |kappa| at u, from the line's derivatives."""
    _, (dx, dy), (ddx, ddy) = (values[0] for values in line_values(line, np.array([u])))
    g = math.sqrt(dx * dx + dy * dy)
    return g, abs((dx * ddy - dy * ddx) / (g * g * g))


def _reference(line, vmax: float, mu: float, lateral_fraction: float, braking_fraction: float):
    """The stations, their arc lengths from the start, and v_ref at them, by the equations."""
    end = float(line.breaks[-1])
    stations, metrics = [float(line.breaks[0])], []
    while True:
        metrics.append(_metric(line, stations[-1]))
        if stations[-1] >= end:
            break
        stations.append(min(end, stations[-1] + SPACING / metrics[-1][0]))
    arcs = [(stations[i + 1] - stations[i]) * 0.5 * (metrics[i + 1][0] + metrics[i][0])
            for i in range(len(stations) - 1)]
    lateral, braking = lateral_fraction * mu * GRAVITY, 2.0 * braking_fraction * mu * GRAVITY
    v = [vmax if kappa == 0.0 else min(vmax, math.sqrt(lateral / kappa)) for _, kappa in metrics]
    bend = list(v)
    for i in reversed(range(len(v) - 1)):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + braking * arcs[i]))
    return np.array(stations), np.concatenate([[0.0], np.cumsum(arcs)]), np.array(bend), np.array(v), braking


def _check(profile: SpeedProfile, line, *settings) -> None:
    stations, s, bend, v, braking = _reference(line, *settings)
    assert profile.u.tobytes() == stations.tobytes() and profile.speed.tobytes() == v.tobytes()
    gap = s[None, :] - s[:, None]  # v_ref's definition: the least over the stations ahead
    ahead = np.where(gap >= 0.0, np.sqrt(bend[None, :] ** 2 + braking * np.abs(gap)), np.inf)
    assert v == pytest.approx(np.min(ahead, axis=1), rel=1e-12)


def test_the_profile_of_every_shipped_mpc_scenario_is_its_equations_bit_for_bit():
    checked = 0
    for name in shipped_scenarios():
        scenario = resolve_scenario(name)
        if scenario.kind != "mpc":
            continue
        config, line = scenario.mpc, scenario.road.centre.arrays  # as the controller makes its profile
        settings = (config.vmax, config.vehicle.mu, config.lateral_acceleration_fraction, config.braking_fraction)
        _check(SpeedProfile(line, *settings), line, *settings)
        checked += 1
    assert checked >= 10


def test_the_profile_of_random_roads_is_its_equations_bit_for_bit():
    """Splines through random waypoints (bends of all curvatures, in both directions), random
    grip and fractions; straight stretches (kappa = 0: v_bend = vmax) in between."""
    rng = np.random.default_rng(21)
    for _ in range(40):
        count = int(rng.integers(3, 10))
        x = np.cumsum(rng.uniform(5.0, 60.0, count))
        y = np.cumsum(rng.normal(0.0, rng.uniform(0.1, 20.0), count))
        line = waypoint_line(np.column_stack([x, y])).arrays
        settings = (float(rng.uniform(5.0, 40.0)), float(rng.uniform(0.2, 1.2)), float(rng.uniform(0.2, 1.0)),
                    float(rng.uniform(0.05, 0.6)))
        _check(SpeedProfile(line, *settings), line, *settings)
    straight = resolve_scenario("straight_highway_33").road.centre.arrays
    _check(SpeedProfile(straight, 33.0, 1.0, 0.85, 0.3), straight, 33.0, 1.0, 0.85, 0.3)
