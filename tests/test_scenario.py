"""Scenario files: every shipped one loads, every validation error names file, field and range."""

import math

import pytest

from lkfmu.errors import ScenarioError
from lkfmu.scenario import load_scenario, parse_scenario, resolve_scenario, shipped_scenarios

MINIMAL = """
name = "mini"
[road]
type = "straight"
[initial]
vx = 5.0
[controller]
n_divisions = 50
vmax = 5.0
weights = [0.75, 0.45, 0.1, 0.1]
[simulation]
t_end = 1.0
"""


def test_the_shipped_scenarios_are_the_papers():
    names = set(shipped_scenarios())
    assert {"table3", "table3_rough", "table4", "inclined_12", "rough_obstacle",
            "straight_3", "straight_6", "straight_7_6"} <= names
    t3 = resolve_scenario("table3")
    assert list(t3.initial_state) == [0.01, 0.1, 0.0, 18.0, 0.5, 0.0]
    assert t3.controller.dt_max == pytest.approx(2.0 / 250)
    assert t3.controller.cost[:5] == (0.45, 0.45, 0.1, 1.0, 2.5)
    t4 = resolve_scenario("table4")
    assert list(t4.initial_state) == [0.01, -1.0, 0.0, 10.0, 1.0, 0.0]
    assert t4.controller.dt_max == pytest.approx(2.0 / 50)
    assert t4.controller.cost[:5] == (0.75, 0.45, 0.1, 0.1, 9.5)
    assert [o.epsilon for o in t4.road.obstacles] == [0.1] and t4.road.obstacles[0].shape == "smooth"
    rough = resolve_scenario("table3_rough").road.obstacles[0]
    assert (rough.epsilon, rough.shape) == (0.7, "rough")
    inclined = resolve_scenario("inclined_12")
    assert inclined.controller.cost[:4] == (0.5, 0.5, 0.5, 0.5) and inclined.initial_state[3] == 12.0
    assert resolve_scenario("rough_obstacle").road.obstacles[0].epsilon == 0.5
    for name, speed in (("straight_3", 3.0), ("straight_6", 6.0), ("straight_7_6", 7.6)):
        assert resolve_scenario(name).initial_state[3] == speed
    assert t3.controller.delta_bounds == (-0.06, 0.06)
    assert t3.controller.beta_bounds == (-0.99, 0.99)
    assert t3.slip_limit == pytest.approx(2 / math.pi)
    assert t3.controller.cost.slip_limit == pytest.approx(math.radians(4))


def test_default_obstacle_box_is_the_papers_width_by_depth():
    obstacle = resolve_scenario("table4").road.obstacles[0]
    assert obstacle.box.length == pytest.approx(obstacle.xe - obstacle.x0)
    assert obstacle.box.width == pytest.approx(abs(obstacle.epsilon))


def _error(text, tmp_path, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ScenarioError) as caught:
        load_scenario(path)
    return str(caught.value)


@pytest.mark.parametrize("edit, words", [
    (lambda t: t + "colour = 'red'\n", ["colour", "unknown key"]),
    (lambda t: t.replace("[road]\n", "[road]\nwidht = 3\n"), ["road.widht", "unknown key", "lane_width"]),
    (lambda t: t.replace("vx = 5.0", "vx = 'fast'"), ["initial.vx", "a number in [0.1, 100]", "'fast'"]),
    (lambda t: t.replace("vx = 5.0", "vx = -2.0"), ["initial.vx", "out of range", "[0.1, 100]"]),
    (lambda t: t.replace("vx = 5.0", "vx = true"), ["initial.vx", "True"]),
    (lambda t: t.replace("n_divisions = 50", "n_divisions = 2.5"), ["controller.n_divisions", "an integer"]),
    (lambda t: t.replace("n_divisions = 50", "n_divisions = 0"), ["controller.n_divisions", "[1, 1000000]"]),
    (lambda t: t.replace("type = \"straight\"", "type = \"spiral\""), ["road.type", "one of", "parabolic"]),
    (lambda t: t.replace("t_end = 1.0", ""), ["simulation.t_end", "missing"]),
    (lambda t: t.replace("weights = [0.75, 0.45, 0.1, 0.1]", "weights = [1, 2]"),
     ["controller.weights", "list of 4 numbers"]),
    (lambda t: t.replace("weights = [0.75, 0.45, 0.1, 0.1]", "weights = [1, 2, -3, 4]"),
     ["controller.weights[2]", "out of range"]),
    (lambda t: t + "[controller.extra]\n", ["controller.extra", "unknown key"]),
    (lambda t: t + "[mpc]\nhorizn = 2.0\n", ["mpc.horizn", "unknown key", "did you mean 'horizon'?", "keys, see"]),
    (lambda t: t.replace("[controller]\n", "[controller]\nbeta_bounds = [0.5, -0.5]\n"),
     ["controller.beta_bounds", "lower bound"]),
    (lambda t: t.replace("[controller]\n", "[controller]\nbeta_bounds = [-1.0, 0.5]\n"),
     ["controller.beta_bounds[0]", "[-0.999, 0.999]"]),
    (lambda t: t.replace("[controller]\n", "[controller]\nsolver = \"magic\"\n"), ["controller.solver", "lm"]),
    (lambda t: t + "[[obstacles]]\nx0 = 10.0\nxe = 12.0\nepsilon = 1.5\n", ["obstacles[0]", "eq. 15"]),
    (lambda t: t + "[[obstacles]]\nx0 = 10.0\nxe = 12.0\nepsilon = 0.5\nshape = \"spiky\"\n",
     ["obstacles[0].shape", "smooth"]),
    (lambda t: t + "[[obstacles]]\nx0 = 10.0\nxe = 12.0\nepsilon = 0.0\n", ["obstacles[0].box", "explicit box"]),
    (lambda t: t + "[[obstacles]]\nx0 = 10.0\nxe = 12.0\nepsilon = 0.2\nbox = { station = 11.0 }\n",
     ["obstacles[0].box.offset", "missing"]),
    (lambda t: t.replace("[road]\n", "[road]\nlane_width = 0.1\n"), ["road.lane_width", "[0.5, 50]"]),
    (lambda t: t.replace("type = \"straight\"", "type = \"track\""), ["road.track", "CSV"]),
    (lambda t: t.replace("type = \"straight\"", "type = \"track\"\ntrack = \"none.csv\""), ["none.csv", "cannot read"]),
    (lambda t: t + "[vehicle]\nparameters = \"sporty\"\n", ["vehicle.parameters", "paper", "static"]),
    (lambda t: t + "[vehicle]\nmu = 2.0\n", ["vehicle.mu", "[0.05, 1]"]),
    (lambda t: t + "= broken", ["not valid TOML"]),
    (lambda t: t + "[evaluation]\ncriterion = \"iso3888\"\ngates = []\n", ["evaluation.gates", "at least one gate"]),
    (lambda t: t + "[evaluation]\ngates = [" + ", ".join(["[0.0, 1.0, 0.0, 2.0]"] * 65) + "]\n",
     ["evaluation.gates", "65 items", "at most 64"]),
])
def test_every_validation_error_names_the_file_and_field(tmp_path, edit, words):
    message = _error(edit(MINIMAL), tmp_path)
    assert "s.toml" in message
    for word in words:
        assert word in message, message


def test_a_valid_file_fills_defaults_and_overrides(tmp_path):
    path = tmp_path / "ok.toml"
    path.write_text(MINIMAL + "[vehicle]\nparameters = \"static\"\nm = 1500.0\n")
    scenario = load_scenario(path)
    assert scenario.vehicle.m == 1500.0
    assert scenario.road.lane_width == 3.5
    assert scenario.controller.solver == "lm"
    assert scenario.step == 0.001
    assert scenario.data["vehicle"]["parameters"] == "static"


def test_track_files_resolve_relative_to_the_scenario(tmp_path):
    (tmp_path / "tracks").mkdir()
    (tmp_path / "tracks" / "s.csv").write_text("X,Y\n0,0\n20,1\n40,4\n60,9\n")
    path = tmp_path / "track.toml"
    path.write_text(MINIMAL.replace('type = "straight"', 'type = "track"\ntrack = "tracks/s.csv"'))
    scenario = load_scenario(path)
    assert not scenario.road.centre.is_graph
    assert scenario.road.centre.end == pytest.approx(60.0, rel=0.02)


def test_unknown_scenario_names_the_shipped_ones():
    with pytest.raises(ScenarioError, match="table4"):
        resolve_scenario("nonexistent")
    with pytest.raises(ScenarioError, match="cannot read"):
        resolve_scenario("missing/file.toml")
    with pytest.raises(ScenarioError, match="<scenario>"):
        parse_scenario("name = 3")
