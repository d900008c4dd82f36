"""The FMI 3.0 variants (pythonfmu3): validation, units, and the same co-simulation as FMI 2.0."""

import math
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
from fmpy.validation import validate_fmu

from harness.cosim import CosimOptions, cosimulate
from harness.fmu_unit import FmuUnit, HarnessError
from lkfmu.scenario import resolve_scenario
from lkfmu.simulation import COMPLETED
from lkfmu.vehicle import STATE_NAMES

NAMES = ("LaneKeepingController", "VehicleDynamics")
BASE_UNITS = {"m": {"m": "1"}, "s": {"s": "1"}, "rad": {"rad": "1"}, "m/s": {"m": "1", "s": "-1"},
              "rad/s": {"rad": "1", "s": "-1"}, "N": {"kg": "1", "m": "1", "s": "-2"}}


def _description(path):
    with zipfile.ZipFile(path) as archive:
        return ET.fromstring(archive.read("modelDescription.xml"))


@pytest.mark.parametrize("name", NAMES)
def test_the_fmi3_fmus_validate_and_declare_their_units(fmi3_fmus, name):
    assert validate_fmu(str(fmi3_fmus[name])) == []
    root = _description(fmi3_fmus[name])
    assert root.get("fmiVersion") == "3.0"
    cs = root.find("CoSimulation")
    assert cs.get("canHandleVariableCommunicationStepSize") == "true" and cs.get("needsExecutionTool") == "false"
    units = {u.get("name"): u for u in root.iter("Unit")}
    for unit, exponents in BASE_UNITS.items():
        if unit in units:
            assert units[unit].find("BaseUnit").attrib == exponents, unit
    display = units["rad"].find("DisplayUnit")
    assert display.get("name") == "deg" and float(display.get("factor")) == pytest.approx(180 / math.pi)
    floats = {v.get("name"): v for v in root.find("ModelVariables") if v.tag == "Float64"}
    assert floats["time"].get("causality") == "independent"
    expected = {"X": "m", "Y": "m", "psi": "rad", "vx": "m/s", "vy": "m/s", "r": "rad/s",
                "simulation.step": "s", "vehicle.m": "kg"}
    expected |= ({"delta": "rad", "dt": "s", "tlc": "s", "controller.delta_max": "rad", "road.k": "1/m",
                  "controller.slip_limit_deg": "deg"} if name == "LaneKeepingController"
                 else {"fy_front": "N", "fx_rear": "N", "alpha_front": "rad", "initial.psi": "rad"})
    for variable, unit in expected.items():
        assert floats[variable].get("unit") == unit, variable
    assert floats["psi"].get("displayUnit") == "deg"
    assert set(expected.values()) <= set(units)
    # every variable whose description states a declared unit carries it
    for variable in floats.values():
        stated = variable.get("description", "").split("[")[1].split("]")[0] if "[" in variable.get("description", "") else ""
        if stated in units:
            assert variable.get("unit") == stated, variable.get("name")


@pytest.mark.parametrize("scenario", ["table4", "rough_obstacle"])
def test_the_fmi3_pair_cosimulates_as_the_fmi2_pair(fmi2_fmus, fmi3_fmus, tmp_path, scenario):
    runs = []
    for fmus in (fmi2_fmus, fmi3_fmus):
        options = CosimOptions(fmus["LaneKeepingController"], fmus["VehicleDynamics"], tmp_path / "cache",
                               stop_time=0.5)
        runs.append(cosimulate(resolve_scenario(scenario), options))
    assert [run.status for run in runs] == [COMPLETED, COMPLETED]
    two, three = (np.array([[row[k] for k in STATE_NAMES] for row in run.trace.steps]) for run in runs)
    assert two.shape == three.shape and len(two) > 100
    assert np.max(np.abs(two - three)) <= 1e-9
    assert [s["dt"] for s in runs[0].trace.samples] == [s["dt"] for s in runs[1].trace.samples]


def test_a_bad_fmi3_parameter_is_an_error_naming_it(fmi3_fmus, tmp_path):
    unit = FmuUnit(fmi3_fmus["LaneKeepingController"], "bad", tmp_path)
    try:
        with pytest.raises(HarnessError, match="controller.vmax"):
            unit.start(0.0, 2.0, {"controller.vmax": math.nan})
        assert any(level == "error" and "controller.vmax" in message for level, message in unit.messages)
    finally:
        unit.close()
