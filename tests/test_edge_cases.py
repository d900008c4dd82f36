"""The reproductions of issue 18, one named test each: paths, short runs, vehicles at rest,
messages, verdicts. Each failed before its fix."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from foreign_fmu import build_vehicle_fmu
from harness.cosim import CosimOptions, cosimulate
from lkfmu.errors import ScenarioError, clip
from lkfmu.evaluation import evaluate, write_evaluation
from lkfmu.scenario import resolve_scenario
from lkfmu.simulation import COMPLETED, STOPPED
from lkfmu.fmu.vehicle import VehicleModel
from lkfmu.scenario import shipped_scenarios


def _balanced(text: str) -> bool:
    depth = 0
    for char in text:
        depth += {"(": 1, ")": -1}.get(char, 0)
        if depth < 0:
            return False
    return depth == 0


def test_an_fmu_error_about_an_unknown_scenario_keeps_its_start_and_cuts_the_list():
    """18.8: `scenario=nosuch` logged the last 120 characters, an unbalanced tail of the list."""
    logged = []
    model = VehicleModel(lambda message, level: logged.append(message))
    setter = next(v.setter for v in model.variables() if v.name == "scenario")
    with pytest.raises(ScenarioError):
        setter("nosuch")
    message = logged[-1]
    assert message.startswith("VehicleDynamics: scenario: cannot load 'nosuch': no shipped scenario named 'nosuch'")
    assert _balanced(message) and len(message) < 300
    shipped = list(shipped_scenarios())
    assert shipped[0] in message  # the list's start, not its end
    assert message.endswith(", ...)") or shipped[-1] in message


@pytest.mark.parametrize("text", ["a (b, c, d [e, f, g], h, i)" * 20, "x" * 500, "short (a, b)"])
def test_clip_keeps_the_start_and_closes_what_it_opened(text):
    clipped = clip(text, 100)
    assert len(clipped) <= 110 and _balanced(clipped.replace("[", "(").replace("]", ")"))
    assert text.startswith(clipped.split("...")[0].rstrip(", ")) if "..." in clipped else clipped == text


# every letter a path may have that a file URI percent-encodes, and those a shell or a URI treats apart
AWKWARD = "d+ %#éß"


def _cosimulate(fmus, tmp_path, name="table4", vehicle=None, stop_time=None):
    options = CosimOptions(controller_fmu=fmus["LaneKeepingController"],
                           vehicle_fmu=vehicle or fmus["VehicleDynamics"], cache=tmp_path / "cache",
                           stop_time=stop_time)
    result = cosimulate(resolve_scenario(name), options)
    evaluation = evaluate(result)
    write_evaluation(evaluation, tmp_path / "evaluation.json")
    return result, json.loads((tmp_path / "evaluation.json").read_text())


def test_paths_with_plus_space_percent_hash_and_non_ascii_letters_run(fmi2_fmus, tmp_path):
    """18.1: a `+` in --fmu-dir or --vehicle-fmu killed the process (SIGSEGV in fmi2Instantiate:
    pythonfmu decodes only %20 of the resource URI fmpy passes)."""
    folder = tmp_path / AWKWARD
    fmu_dir = folder / "fmu"
    fmu_dir.mkdir(parents=True)
    for path in fmi2_fmus.values():
        shutil.copy(path, fmu_dir / path.name)
    vehicle = shutil.copy(fmi2_fmus["VehicleDynamics"], folder / "mass+20 %41#é.fmu")
    out = folder / "run +%#é"
    scenario = shutil.copy(resolve_scenario("table4").source, folder / "table4 +%#é.toml")
    done = subprocess.run([sys.executable, "-m", "harness.cli", "run", str(scenario), "--fmu-dir", str(fmu_dir),
                           "--vehicle-fmu", str(vehicle), "--out", str(out), "--stop-time", "0.05",
                           "--can", "none", "--quiet"], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "TMPDIR": str(tmp_path)})
    assert done.returncode == 0, done.stderr
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert evaluation["status"] == COMPLETED and evaluation["metrics"]["simulated_time"] == pytest.approx(0.05)
    assert (out / "run.rrd").stat().st_size > 0


@pytest.mark.parametrize("stop_time", [0.05, 0.1, 0.105])
def test_any_stop_time_the_cli_accepts_gives_a_run(fmi2_fmus, tmp_path, stop_time):
    """18.2: `--stop-time 0.1` raised a zero-size reduction in the jerk (a run exactly one window long)."""
    result, evaluation = _cosimulate(fmi2_fmus, tmp_path, "table4_mpc", stop_time=stop_time)
    assert result.status == COMPLETED
    assert evaluation["metrics"]["simulated_time"] == pytest.approx(stop_time)
    jerk = evaluation["verdict"]["comfort"]["peak_lateral_jerk"]
    assert (jerk is None) == (stop_time < 0.1)  # defined from one 0.1 s window on



def test_a_stop_time_too_short_for_the_scenario_is_named_as_the_cause(tmp_path, capsys):
    """A stop time below what the scenario's n_divisions allow (dt_max = t_end / N_d under the
    base step) is refused before any run directory, the message naming the stop time first: the
    user changed that, not the file."""
    from harness.cli import main

    out = tmp_path / "run"
    assert main(["run", "iso3888_15", "--stop-time", "0.05", "--out", str(out), "--quiet"]) == 2
    message = capsys.readouterr().err
    assert message.startswith("lkfmu: error: with stop time 0.05 s: ") and "n_divisions" in message
    assert len(message.strip().splitlines()) == 1 and not out.exists()

def test_a_vehicle_fmu_that_starts_at_rest_gives_valid_json_and_true_words(fmi2_fmus, tmp_path):
    """18.3: NaN in evaluation.json (a traceback, a truncated file) and "braked below 0.3 m/s"
    in events.log, though nothing braked."""
    vehicle = build_vehicle_fmu(tmp_path / "foreign", "AtRest", vx=0.0)
    result, evaluation = _cosimulate(fmi2_fmus, tmp_path, vehicle=vehicle)
    assert result.status == STOPPED and evaluation["status"] == STOPPED
    words = " ".join(text for _, _, text in result.trace.events)
    assert "starts at rest" in words and "braked" not in words
    assert result.trace.n_samples == 0 and evaluation["success"] is False


def test_a_delay_fault_from_the_first_frame_leaves_the_start_state_to_the_controller(fmi2_fmus, tmp_path):
    """18.4: the first VehicleMotion delayed 20 ms, the controller's first set lacked vx (KeyError)."""
    from harness.can.loop import CanOptions

    options = CosimOptions(controller_fmu=fmi2_fmus["LaneKeepingController"], vehicle_fmu=fmi2_fmus["VehicleDynamics"],
                           cache=tmp_path / "cache", stop_time=0.2, log_directory=tmp_path,
                           can=CanOptions(state_over_can=True, faults=("delay:message=VehicleMotion,delay=0.02",)))
    scenario = resolve_scenario("table4_mpc")
    result = cosimulate(scenario, options)
    assert result.status == COMPLETED
    assert result.trace.n_samples > 1 and result.trace.column("time", "steps")[-1] == pytest.approx(0.2)
    write_evaluation(evaluate(result), tmp_path / "evaluation.json")
    assert json.loads((tmp_path / "evaluation.json").read_text())["status"] == COMPLETED
