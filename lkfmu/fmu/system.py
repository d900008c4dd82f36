"""The closed loop as system files: an SSP (SSP 1.0) and an OSP system structure (libcosim).

Both connect the vehicle's state outputs to the controller's inputs and the controller's command
to the vehicle's inputs, and carry the values of every parameter of both FMUs for one scenario
(its file's values, defaults filled). `LaneKeeping.ssp` holds the two FMUs, `SystemStructure.ssd`
and a parameter set per component (`resources/<component>.ssv`, bound to the component);
`OspSystemStructure.xml` names the FMUs beside it and gives the values as initial values.
"""

import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

from lkfmu.fmu.controller import ControllerModel
from lkfmu.fmu.vehicle import VehicleModel
from lkfmu.scenario import SHIPPED_DIR, resolve_scenario_path, shipped_scenarios
from lkfmu.vehicle import STATE_NAMES, STATE_UNITS

SSP_FILE = "LaneKeeping.ssp"
OSP_FILE = "OspSystemStructure.xml"
COMPONENTS = {"controller": ("LaneKeepingController", ControllerModel),
              "vehicle": ("VehicleDynamics", VehicleModel)}
COMMAND = ("delta", "beta")
UNITS = {**dict(zip(STATE_NAMES, STATE_UNITS)), "delta": "rad"}  # of the connected signals (beta: none)
BASE_UNITS = {"m": {"m": "1"}, "rad": {"rad": "1"}, "m/s": {"m": "1", "s": "-1"},
              "rad/s": {"rad": "1", "s": "-1"}}
# (from component, variable, to component): the vehicle's state to the controller, the command back
CONNECTIONS = ([("vehicle", name, "controller") for name in STATE_NAMES]
               + [("controller", name, "vehicle") for name in COMMAND])
SSD = "http://ssp-standard.org/SSP1/SystemStructureDescription"
SSC = "http://ssp-standard.org/SSP1/SystemStructureCommon"
SSV = "http://ssp-standard.org/SSP1/SystemStructureParameterValues"
OSP = "http://opensimulationplatform.com/MSMI/OSPSystemStructure"


def _ignore(message: str, level: str) -> None:
    """Models built here only to read parameter values: a message would be of no one's concern."""


def parameter_values(scenario: str) -> dict[str, list[tuple[str, str, object]]]:
    """Per component, (name, FMI type, value) of every parameter the scenario (a shipped name or
    a .toml path) defines, `scenario` first; ScenarioError if it does not load or validate."""
    values = {}
    for component, (_, model_class) in COMPONENTS.items():
        model = model_class(_ignore)
        model.store.set_scenario(scenario)
        model.store.scenario()  # validates the whole scenario
        values[component] = [("scenario", "String", scenario)] + [
            (name, parameter.kind, model.store.value(name)) for name, parameter in model.store.parameters.items()
            if model.store.defined(name)]
    return values


def _text(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value) if isinstance(value, float) else str(value)


def _portable(scenario: str) -> str:
    """A shipped scenario by its name (the FMUs carry it), any other by its absolute path."""
    path = resolve_scenario_path(scenario)
    return path.stem if path.parent == SHIPPED_DIR and path.stem in shipped_scenarios() else str(path.resolve())


def _ssd(values, stop_time: float) -> bytes:
    ET.register_namespace("ssd", SSD)
    ET.register_namespace("ssc", SSC)
    ET.register_namespace("ssv", SSV)
    root = ET.Element(f"{{{SSD}}}SystemStructureDescription", version="1.0", name="LaneKeeping")
    system = ET.SubElement(root, f"{{{SSD}}}System", name="LaneKeeping")
    elements = ET.SubElement(system, f"{{{SSD}}}Elements")
    for component, (fmu, _) in COMPONENTS.items():
        element = ET.SubElement(elements, f"{{{SSD}}}Component", name=component,
                                type="application/x-fmu-sharedlibrary", source=f"resources/{fmu}.fmu")
        connectors = ET.SubElement(element, f"{{{SSD}}}Connectors")
        signals = ([(n, "input") for _, n, to in CONNECTIONS if to == component]
                   + [(n, "output") for start, n, _ in CONNECTIONS if start == component])
        for name, kind in signals:
            connector = ET.SubElement(connectors, f"{{{SSD}}}Connector", name=name, kind=kind)
            ET.SubElement(connector, f"{{{SSC}}}Real", **({"unit": UNITS[name]} if name in UNITS else {}))
        for name, kind, _ in values[component]:
            connector = ET.SubElement(connectors, f"{{{SSD}}}Connector", name=name, kind="parameter")
            ET.SubElement(connector, f"{{{SSC}}}{kind}")
        bindings = ET.SubElement(element, f"{{{SSD}}}ParameterBindings")
        ET.SubElement(bindings, f"{{{SSD}}}ParameterBinding", source=f"resources/{component}.ssv")
    connections = ET.SubElement(system, f"{{{SSD}}}Connections")
    for start, name, end in CONNECTIONS:
        ET.SubElement(connections, f"{{{SSD}}}Connection", startElement=start, startConnector=name,
                      endElement=end, endConnector=name)
    unit_list = ET.SubElement(root, f"{{{SSD}}}Units")
    for unit in sorted(set(UNITS.values())):
        element = ET.SubElement(unit_list, f"{{{SSC}}}Unit", name=unit)
        ET.SubElement(element, f"{{{SSC}}}BaseUnit", **BASE_UNITS[unit])
    ET.SubElement(root, f"{{{SSD}}}DefaultExperiment", startTime="0.0", stopTime=_text(stop_time))
    return ET.tostring(root, xml_declaration=True, encoding="UTF-8")


def _ssv(name: str, values) -> bytes:
    root = ET.Element(f"{{{SSV}}}ParameterSet", version="1.0", name=name)
    parameters = ET.SubElement(root, f"{{{SSV}}}Parameters")
    for variable, kind, value in values:
        parameter = ET.SubElement(parameters, f"{{{SSV}}}Parameter", name=variable)
        ET.SubElement(parameter, f"{{{SSV}}}{kind}", value=_text(value))
    return ET.tostring(root, xml_declaration=True, encoding="UTF-8")


def write_ssp(directory: Path, fmus: dict[str, Path], scenario: str, values=None) -> Path:
    """`LaneKeeping.ssp` in `directory`, with both FMUs and the scenario's parameter values
    (`values`: its parameter_values, when the caller has them)."""
    scenario = _portable(scenario)
    values = values or parameter_values(scenario)
    stop_time = dict((n, v) for n, _, v in values["vehicle"])["simulation.t_end"]
    target = Path(directory) / SSP_FILE
    with zipfile.ZipFile(target, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("SystemStructure.ssd", _ssd(values, stop_time))
        for component, (fmu, _) in COMPONENTS.items():
            archive.write(fmus[fmu], f"resources/{fmu}.fmu")
            archive.writestr(f"resources/{component}.ssv", _ssv(f"{Path(scenario).stem} {component}",
                                                                values[component]))
    return target


def write_osp(directory: Path, scenario: str, values=None) -> Path:
    """`OspSystemStructure.xml` in `directory` (beside the FMUs), fixed step simulation.step
    (`values`: the scenario's parameter_values, when the caller has them)."""
    values = values or parameter_values(_portable(scenario))
    step = dict((n, v) for n, _, v in values["vehicle"])["simulation.step"]
    ET.register_namespace("", OSP)
    root = ET.Element(f"{{{OSP}}}OspSystemStructure", version="0.1")
    ET.SubElement(root, f"{{{OSP}}}StartTime").text = "0.0"
    ET.SubElement(root, f"{{{OSP}}}BaseStepSize").text = _text(step)
    ET.SubElement(root, f"{{{OSP}}}Algorithm").text = "fixedStep"
    simulators = ET.SubElement(root, f"{{{OSP}}}Simulators")
    for component, (fmu, _) in COMPONENTS.items():
        simulator = ET.SubElement(simulators, f"{{{OSP}}}Simulator", name=component, source=f"{fmu}.fmu",
                                  stepSize=_text(step))
        initial = ET.SubElement(simulator, f"{{{OSP}}}InitialValues")
        for variable, kind, value in values[component]:
            element = ET.SubElement(initial, f"{{{OSP}}}InitialValue", variable=variable)
            ET.SubElement(element, f"{{{OSP}}}{kind}", value=_text(value))
    connections = ET.SubElement(root, f"{{{OSP}}}Connections")
    for start, name, end in CONNECTIONS:
        connection = ET.SubElement(connections, f"{{{OSP}}}VariableConnection")
        ET.SubElement(connection, f"{{{OSP}}}Variable", simulator=start, name=name)
        ET.SubElement(connection, f"{{{OSP}}}Variable", simulator=end, name=name)
    target = Path(directory) / OSP_FILE
    ET.ElementTree(root).write(target, xml_declaration=True, encoding="UTF-8")
    return target


def write_system_files(directory: Path, fmus: dict[str, Path], scenario: str) -> dict[str, Path]:
    """Both system files for the scenario, beside the FMI 2.0 FMUs (the scenario validated once)."""
    values = parameter_values(_portable(scenario))
    return {"SSP": write_ssp(directory, fmus, scenario, values),
            "OSP system structure": write_osp(directory, scenario, values)}
