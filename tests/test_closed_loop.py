"""Every shipped scenario in closed loop, and the run directory the CLI leaves."""

import json
import math

import numpy as np
import pytest

from csvfiles import read_rows
from harness.cli import main
from lkfmu.evaluation import evaluate
from lkfmu.scenario import resolve_scenario, shipped_scenarios
from lkfmu.simulation import COMPLETED, STOPPED, run_closed_loop


PAPER_KIND = [name for name in shipped_scenarios() if resolve_scenario(name).kind == "paper"]


@pytest.fixture(scope="module")
def runs():
    return {name: run_closed_loop(resolve_scenario(name)) for name in PAPER_KIND}


@pytest.mark.parametrize("name", PAPER_KIND)
def test_every_shipped_scenario_runs_to_the_end(runs, name):
    result = runs[name]
    assert result.status == COMPLETED, result.message
    assert result.trace.steps[-1]["time"] == pytest.approx(result.scenario.t_end)
    times = result.trace.column("time")
    assert np.all(np.diff(times) > 0)
    dts = result.trace.column("dt_applied", "samples")
    assert dts.sum() == pytest.approx(result.scenario.t_end)


@pytest.mark.parametrize("name", [n for n in PAPER_KIND if resolve_scenario(n).paper_success])
def test_paper_successes_stay_in_lane_without_collision(runs, name):
    result = runs[name]
    evaluation = evaluate(result)
    half = result.scenario.road.lane_width / 2
    assert np.all(np.abs(result.trace.column("cog_offset")) < half)
    clearance = evaluation["metrics"]["min_obstacle_clearance"]
    assert clearance is None or clearance > 0
    lo, hi = result.scenario.controller.delta_bounds
    delta = result.trace.column("delta")
    assert np.all((delta >= lo) & (delta <= hi))
    assert [row["success"] for row in evaluation["paper_table"]] == [True] * 5
    # the transient dies out: the run ends close to the ideal line
    assert abs(evaluation["metrics"]["final_lateral_deviation"]) < 0.6


def test_lane_keeping_converges_on_straight_roads(runs):
    for name in ("straight_3", "straight_6", "straight_7_6"):
        deviation = runs[name].trace.column("lateral_deviation")
        assert abs(deviation[0]) == pytest.approx(0.5)
        assert abs(deviation[-1]) < 0.05, name
        speed = runs[name].trace.column("speed")
        assert speed[-1] == pytest.approx(runs[name].scenario.controller.cost.vmax, abs=0.05)


def test_table3_brakes_to_vmax(runs):
    speed = runs["table3"].trace.column("speed")
    assert speed[0] > 18 and speed[-1] == pytest.approx(2.5, abs=0.05)


def test_a_run_forced_to_brake_ends_stopped_with_its_trace():
    """Braking forced (beta <= -0.98) from 1 m/s: the car comes to rest, the run ends there
    (it used to leave the model's domain at vx = 0)."""
    from lkfmu.scenario import parse_scenario

    forced_stop = parse_scenario("""
name = "forced_stop"
[road]
type = "straight"
[initial]
vx = 1.0
[controller]
n_divisions = 50
vmax = 1.0
weights = [0.75, 0.45, 0.1, 0.1]
beta_bounds = [-0.99, -0.98]
[simulation]
t_end = 2.0
""")
    result = run_closed_loop(forced_stop)
    assert result.status == STOPPED and "came to rest" in result.message
    assert len(result.trace.steps) > 1
    assert result.trace.steps[-1]["vx"] == 0.0 and result.trace.column("vx").min() >= 0.0
    assert evaluate(result)["status"] == STOPPED


def test_simulate_writes_a_run_directory_that_reads_back(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "table4", "--out", str(out)]) == 0
    assert "Vehicle Motion" in capsys.readouterr().out
    evaluation = json.loads((out / "evaluation.json").read_text())
    steps, samples = read_rows(out / "timeseries.csv"), read_rows(out / "samples.csv")
    deviation = np.array([float(row["lateral_deviation"]) for row in steps])
    times = np.array([float(row["time"]) for row in steps])
    squares = 0.5 * (deviation[1:] ** 2 + deviation[:-1] ** 2) * np.diff(times)
    assert evaluation["metrics"]["rms_lateral_deviation"] == pytest.approx(math.sqrt(squares.sum() / times[-1]))
    assert evaluation["metrics"]["samples"] == len(samples)
    delta = [float(row["delta"]) for row in steps[1:]]
    assert evaluation["paper_table"][1]["value"] == pytest.approx([min(delta), max(delta)])
    assert float(steps[-1]["time"]) == pytest.approx(2.0)
    assert {"cost_position", "cost_orientation", "cost_speed", "cost_slip"} <= set(samples[0])
    assert {"tlc", "ttc", "obstacle_clearance", "lane_departure_warning"} <= set(steps[0])
    assert (out / "scenario.toml").read_text().startswith('name = "table4"')
    assert "ended: completed" in (out / "events.log").read_text()


def test_cli_errors_exit_non_zero(tmp_path, capsys):
    assert main(["simulate", "no_such_scenario", "--out", str(tmp_path / "x")]) == 2
    assert "no shipped scenario" in capsys.readouterr().err
    assert main(["scenarios"]) == 0
    assert "table4" in capsys.readouterr().out
