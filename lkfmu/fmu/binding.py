"""Declares an FMU model's variables to a pythonfmu (FMI 2.0) or pythonfmu3 (FMI 3.0) slave,
with the attributes fmpy validates.

pythonfmu's defaults fail `fmpy validate`: here every parameter is fixed with initial="exact",
every output has initial="exact" and a start value (so ModelStructure needs no
InitialUnknowns), Integer and Boolean signals are discrete, Real signals continuous. FMI 3.0
also declares the independent variable `time` and each Float64's unit (from the "[unit]" its
description states), with the unit definitions, and angles in rad show in deg.
"""

import ctypes
import math
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

from lkfmu import __version__
from lkfmu.fmu.model import ERROR, WARNING, FmuModel

# unit: (SI base unit exponents, factor to them); FMI 3.0 UnitDefinitions
UNITS = {
    "m": ({"m": 1}, 1.0), "s": ({"s": 1}, 1.0), "rad": ({"rad": 1}, 1.0), "kg": ({"kg": 1}, 1.0),
    "m/s": ({"m": 1, "s": -1}, 1.0), "rad/s": ({"rad": 1, "s": -1}, 1.0), "1/m": ({"m": -1}, 1.0),
    "1/rad": ({"rad": -1}, 1.0), "N": ({"kg": 1, "m": 1, "s": -2}, 1.0),
    "N/rad": ({"kg": 1, "m": 1, "s": -2, "rad": -1}, 1.0), "kg m^2": ({"kg": 1, "m": 2}, 1.0),
    "deg": ({"rad": 1}, math.pi / 180), "deg/s": ({"rad": 1, "s": -1}, math.pi / 180),
    "km/h": ({"m": 1, "s": -1}, 1 / 3.6),
}
DISPLAY_UNITS = {"rad": ("deg", 180 / math.pi)}  # unit: (display unit, factor from the unit)
_UNIT = re.compile(r"\[([^\]]+)\]")


def unit_of(description: str) -> str | None:
    """The unit a description states in its first "[...]", if it is one of UNITS."""
    found = _UNIT.search(description)
    return found.group(1) if found and found.group(1) in UNITS else None


def bind(slave, model_class: type[FmuModel]) -> FmuModel:
    """Create the model for a pythonfmu or pythonfmu3 slave and register its variables."""
    fmi3 = hasattr(slave, "register_units")  # pythonfmu3's Fmi3Slave
    if fmi3:
        import pythonfmu3 as api
        from pythonfmu3 import Fmi3Status as status
    else:
        import pythonfmu as api
        from pythonfmu.enums import Fmi2Status as status
    levels = {ERROR: status.error, WARNING: status.warning}
    model = model_class(lambda message, level: slave.log(message, levels[level]), slave.resources)
    slave.modelName = model.model_name
    slave.description = model.description
    slave.author = "lkfmu"
    slave.version = __version__
    slave.license = "MIT"
    slave.default_experiment = api.DefaultExperiment(start_time=0.0, stop_time=model.scenario.t_end,
                                                     step_size=model.scenario.step)
    (_register_fmi3 if fmi3 else _register_fmi2)(slave, model, api)
    if fmi3 and slave.resources:
        _mend_exit_order(Path(slave.resources).parent / "binaries" / "x86_64-linux" / f"{model.model_name}.so")
    return model


_MENDED: set[str] = set()


def _mend_exit_order(binary: Path) -> None:
    """pythonfmu3's binary, like pythonfmu's, resets at exit a static that exit() has destroyed
    before (the heap is corrupted, the host aborts); a handler registered after the library was
    loaded runs first and resets it in time through the library's finalizePythonInterpreter().
    The C-host shim (pyhost_shim.c) does this itself; an FMU built without it registers it here."""
    if not sys.platform.startswith("linux") or str(binary) in _MENDED or not binary.is_file():
        return
    library = ctypes.CDLL(str(binary))  # the host has loaded it: the same handle
    finalize = getattr(library, "finalizePythonInterpreter", None)  # None: the C-host shim mends it
    if finalize is not None:
        ctypes.CDLL(None).__cxa_atexit(ctypes.cast(finalize, ctypes.c_void_p), None, None)
    _MENDED.add(str(binary))


def _register_fmi2(slave, model: FmuModel, api) -> None:
    kinds = {"Real": api.Real, "Integer": api.Integer, "Boolean": api.Boolean, "String": api.String}
    for variable in model.variables():
        causality = api.Fmi2Causality[variable.causality]
        initial = None if causality is api.Fmi2Causality.input else api.Fmi2Initial.exact
        slave.register_variable(kinds[variable.kind](
            variable.name, causality=causality, variability=api.Fmi2Variability[variable.variability],
            initial=initial, description=variable.description, getter=variable.getter,
            setter=variable.setter))


def _register_fmi3(slave, model: FmuModel, api) -> None:
    class Unit(api.Unit):
        """pythonfmu3's Unit with a factor to its base unit and a DisplayUnit."""

        def __init__(self, name):
            exponents, factor = UNITS[name]
            super().__init__(name, factor=factor, **exponents)

        def to_xml(self):
            element = super().to_xml()
            if self.name in DISPLAY_UNITS:
                display, factor = DISPLAY_UNITS[self.name]
                ET.SubElement(element, "DisplayUnit", name=display, factor=repr(factor))
            return element

    class Float64(api.Float64):
        """pythonfmu3's Float64 with the display unit of its unit."""

        def to_xml(self):
            element = super().to_xml()
            if self.unit in DISPLAY_UNITS:
                element.set("displayUnit", DISPLAY_UNITS[self.unit][0])
            return element

    kinds = {"Real": Float64, "Integer": api.Int32, "Boolean": api.Boolean, "String": api.String}
    slave.register_variable(api.Float64("time", causality=api.Fmi3Causality.independent,
                                        variability=api.Fmi3Variability.continuous, unit="s",
                                        description="simulation time [s]", getter=lambda: model.time))
    used = set()
    for variable in model.variables():
        causality = api.Fmi3Causality[variable.causality]
        extra = {}
        if variable.kind == "Real" and unit_of(variable.description):
            extra["unit"] = unit_of(variable.description)
            used.add(extra["unit"])
        slave.register_variable(kinds[variable.kind](
            variable.name, causality=causality, variability=api.Fmi3Variability[variable.variability],
            initial=None if causality is api.Fmi3Causality.input else api.Fmi3Initial.exact,
            description=variable.description, getter=variable.getter, setter=variable.setter, **extra))
    slave.register_units([Unit(name) for name in sorted(used | {"s"})])
