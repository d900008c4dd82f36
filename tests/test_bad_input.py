"""Bad scenario files (issue 9): each defect an attacker or a careless user found, reproduced.

Every one must end as a ScenarioError naming the file, the field and what is allowed, short;
from the CLI, exit status 2 and no run directory.
"""

import math

import numpy as np
import pytest

from harness.cli import main
from lkfmu.control.paper import LaneKeepingController
from lkfmu.errors import ScenarioError
from lkfmu.scenario import load_scenario, parse_scenario
from test_scenario import MINIMAL as BASE

MAX_MESSAGE = 300  # characters: an error is a line, not a dump


def _message(path) -> str:
    with pytest.raises(ScenarioError) as caught:
        load_scenario(path)
    message = str(caught.value)
    assert len(message) < MAX_MESSAGE, message
    return message


def _write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return path


@pytest.mark.parametrize("edit, words", [
    (lambda t: t.replace("vx = 5.0", "vx = 1" + "0" * 400), ["initial.vx", "[0.1, 100]"]),
    (lambda t: t.replace("n_divisions = 50", "n_divisions = 1" + "0" * 400), ["controller.n_divisions"]),
    (lambda t: t.replace("vx = 5.0", "vx = 1e400"), ["initial.vx", "[0.1, 100]"]),
    (lambda t: t.replace("vx = 5.0", "vx = " + "[" * 5000), ["nested too deeply"]),
    (lambda t: t.replace("vx = 5.0", "vx = " + "{a=" * 3000 + "1" + "}" * 3000), ["nested too deeply"]),
    (lambda t: t + "[[obstacles]]\nx0 = 10.0\nxe = 1e7\nepsilon = 0.5\n", ["obstacles[0].xe"]),
    (lambda t: t + "[[obstacles]]\nx0 = 10.0\nxe = 1000\nepsilon = 0.5\n", ["obstacles[0].xe", "[0.0, 100]"]),
    (lambda t: t + "[[obstacles]]\nx0 = 10.0\nxe = 1e300\nepsilon = 0.5\n", ["obstacles[0].xe"]),
    (lambda t: t + f"[[obstacles]]\nx0 = 10.0\nxe = {2**63 - 1}\nepsilon = 0.5\n", ["obstacles[0].xe"]),
    (lambda t: t + "[[obstacles]]\nx0 = -1e6\nxe = 10\nepsilon = 0.5\n", ["obstacles[0].x0"]),
    (lambda t: t + "[[obstacles]]\nx0 = 20.0\nxe = 10.0\nepsilon = 0.5\n", ["obstacles[0].xe", "above x0"]),
    (lambda t: t + "[[obstacles]]\nx0 = 10\nxe = 20\nepsilon = 0.5\nbox = {station = 1e9, offset = 0, "
                   "length = 1, width = 1}\n", ["obstacles[0].box.station"]),
    (lambda t: t + "[[obstacles]]\nx0 = 10\nxe = 20\nepsilon = 2.2250738585072014e-308\n",  # found by the fuzz
     ["obstacles[0].epsilon", "0.01 m"]),
    (lambda t: t + "[[obstacles]]\nx0 = 10\nxe = 10.001\nepsilon = 0.5\n", ["obstacles[0].xe", "0.01 m"]),
    (lambda t: t + "[vehicle]\nmu = 1e-300\n", ["vehicle.mu", "[0.05, 1"]),
    (lambda t: t + "[vehicle]\nm = 1e-300\n", ["vehicle.m", "[100"]),
    (lambda t: t + "[vehicle]\nc_alpha = 1e-300\n", ["vehicle.c_alpha"]),
    (lambda t: t.replace('name = "mini"', 'name = "../../x"'), ["name", "letters"]),
    (lambda t: t.replace('name = "mini"', 'name = "/tmp/abs"'), ["name", "letters"]),
    (lambda t: t.replace('name = "mini"', 'name = "a\\u0000b"'), ["name"]),
    (lambda t: t.replace('name = "mini"', f'name = "{"n" * 300}"'), ["name", "64"]),
    (lambda t: t.replace('name = "mini"', 'name = ".."'), ["name"]),
    (lambda t: t.replace("n_divisions = 50", "n_divisions = 1000000").replace("t_end = 1.0", "t_end = 0.01"),
     ["controller.n_divisions", "dt_max", "0.001"]),
    (lambda t: t.replace("t_end = 1.0", "t_end = 3600.0\nstep = 1e-5"), ["simulation.step", "plant steps"]),
    (lambda t: t.replace("n_divisions = 50", "n_divisions = 1").replace("t_end = 1.0", "t_end = 3600.0"),
     ["controller.predict_step", "RK4 steps"]),
    (lambda t: t.replace("n_divisions = 50", "n_divisions = 400000").replace("t_end = 1.0", "t_end = 3600.0"),
     ["controller.n_divisions", "samples"]),
    (lambda t: "obstacles = [" + ", ".join(["1"] * 100_000) + "]\n" + t, ["obstacles", "at most"]),
    (lambda t: t.replace("weights = [0.75, 0.45, 0.1, 0.1]", "weights = [" + ", ".join(["1"] * 100_000) + "]"),
     ["controller.weights", "list of 4 numbers"]),
    (lambda t: t.replace('name = "mini"', 'name = "mini"\ndescription = "' + "d" * 20_000 + '"'),
     ["description", "characters"]),
])
def test_each_bad_file_is_a_short_error_naming_the_field(tmp_path, edit, words):
    message = _message(_write(tmp_path, edit(BASE)))
    assert "s.toml" in message
    for word in words:
        assert word in message, message


def test_a_file_that_is_not_utf8_is_named_as_such(tmp_path):
    message = _message(_write(tmp_path, BASE.encode().replace(b'"mini"', b'"mi\xffni"')))
    assert "s.toml" in message and "UTF-8" in message


def test_a_track_that_is_not_utf8_is_blamed_on_the_track(tmp_path):
    (tmp_path / "t.csv").write_bytes(b"X,Y\n0,0\n10,\xff1\n20,0\n")
    message = _message(_write(tmp_path, BASE.replace('type = "straight"', 'type = "track"\ntrack = "t.csv"')))
    assert message.startswith(str(tmp_path / "t.csv")), message
    assert "UTF-8" in message and "road.track" in message


@pytest.mark.parametrize("rows, words", [
    ("0,0\n1e400,1\n", ["t.csv:2", "[-100000"]),
    ("0,0\n" + "\n".join(f"{i},0" for i in range(1, 200_002)), ["t.csv", "at most"]),
    ("0,0\n1,2,3\n", ["t.csv:2", "two numbers"]),
], ids=["infinite", "too_many_rows", "three_columns"])
def test_bad_track_rows_name_the_track_and_row(tmp_path, rows, words):
    (tmp_path / "t.csv").write_text(rows)
    message = _message(_write(tmp_path, BASE.replace('type = "straight"', 'type = "track"\ntrack = "t.csv"')))
    for word in words:
        assert word in message, message


def test_a_long_road_with_a_far_obstacle_is_built_in_bounded_time(tmp_path):
    """The largest road and obstacle range the schema allows still builds (no hang)."""
    text = BASE.replace('type = "straight"', 'type = "straight"\nlength = 100000.0')
    text += "[[obstacles]]\nx0 = 10.0\nxe = 99990.0\nepsilon = 0.5\n"
    scenario = load_scenario(_write(tmp_path, text))
    assert scenario.road.ideal_line.end == 100_000.0


def test_without_a_feasible_point_the_cost_is_deterministic():
    """A state from which every prediction leaves the domain (vy r = -400 m/s^2 takes vx below 0
    within dt_min whatever the command): a fixed stand-in cost, the same on every call."""
    scenario = parse_scenario(BASE)
    controller = LaneKeepingController(scenario.controller, scenario.road.ideal_line)
    state = np.array([0.0, 0.0, 0.0, 0.02, 20.0, -20.0])
    decisions = [controller.step(state) for _ in range(3)]
    for decision in decisions:
        assert decision.status == "no_feasible_point"
        assert decision.cost == decisions[0].cost
        assert all(math.isfinite(v) for v in decision.cost.values())
    assert decisions[0].cost["total"] == 1e6


@pytest.mark.parametrize("command", ["simulate", "run"])
def test_cli_bad_file_exits_2_with_a_short_message_and_no_run_directory(tmp_path, capsys, command):
    path = _write(tmp_path, BASE.replace("vx = 5.0", "vx = 1" + "0" * 400))
    out = tmp_path / "run"
    assert main([command, str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "initial.vx" in err and len(err) < MAX_MESSAGE
    assert not out.exists()


def test_cli_invalid_fault_exits_2_before_any_run_directory(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "table4", "--fault", "explode:rate=2", "--out", str(out)]) == 2
    assert "fault" in capsys.readouterr().err
    assert not out.exists()


def test_run_directories_stay_under_the_root(tmp_path):
    from harness.rundir import new_run_directory
    from lkfmu.errors import LkfmuError

    for name in ("../../x", "/abs", "a\0b", "n" * 300, ".."):
        with pytest.raises(LkfmuError, match="run name"):
            new_run_directory(tmp_path / "runs", name)
    assert new_run_directory(tmp_path / "runs", "ok_name-1.2").parent == tmp_path / "runs"


def test_a_reader_that_goes_away_ends_a_listing_quietly():
    """`lkfmu scenarios | head`: the pipe closed before the listing ended is no error (exit 0, no
    traceback), as for any shell tool."""
    import subprocess
    import sys
    from pathlib import Path

    done = subprocess.run(["bash", "-c", f"{sys.executable} -m harness.cli scenarios | (exec 0<&-; sleep 0.2); "
                                         "exit ${PIPESTATUS[0]}"], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr
