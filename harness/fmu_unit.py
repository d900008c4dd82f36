"""One FMU instance in a co-simulation, addressed by variable names (a thin layer over fmpy).

FMI 2.0 and FMI 3.0 co-simulation FMUs alike: the names of the typed calls differ (getReal /
getFloat64, getInteger / getInt32), the rest is the same to the master. FMUs are extracted once
into a cache folder keyed by their content. A foreign FMU's own names can stand for the master's
(`names`), its values converted where it declares a unit and the master states its own (`units`).
"""

import hashlib
import itertools
import os
import re
import shutil
import tempfile
import weakref
from ctypes import byref, c_bool, c_char_p, c_double, c_int, c_int32, c_uint
from pathlib import Path

import fmpy
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, calloc, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, free)
from fmpy.fmi3 import FMU3Slave
from fmpy.logging import addLoggerProxy

from lkfmu.cache import cached
from lkfmu.errors import LkfmuError
from lkfmu.fmu.binding import UNITS

STATUS_NAMES = ("ok", "warning", "discard", "error", "fatal", "pending")
WARNING = 1  # the worst FMI status that is not a failure
# variable type: (FMI function suffix, C type) in FMI 2.0 and in FMI 3.0
TYPED_CALLS = {2: {"Real": ("Real", c_double), "Integer": ("Integer", c_int), "Boolean": ("Boolean", c_int),
                   "String": ("String", c_char_p)},
               3: {"Real": ("Float64", c_double), "Integer": ("Int32", c_int32), "Boolean": ("Boolean", c_bool),
                   "String": ("String", c_char_p)}}


class HarnessError(LkfmuError):
    """The co-simulation cannot be set up or an FMU call failed; the message says which."""


class FmuCallError(FMICallException):
    """An FMI call of `unit` returned a status worse than warning (`unit.last_error()` says why)."""

    def __init__(self, unit: "FmuUnit", function: str, status: int):
        super().__init__(function=function, status=status)
        self.unit = unit


_FMI2_UNITS: "weakref.WeakValueDictionary[int, FmuUnit]" = weakref.WeakValueDictionary()  # by componentEnvironment
_ENVIRONMENTS = itertools.count(1)  # the componentEnvironment of each FMI 2 unit: its key in _FMI2_UNITS


def _route_fmi2_message(environment, instance, status, category, message) -> None:
    """The fmi2CallbackLogger of every FMI 2 unit. fmpy's logger proxy (a C function that formats
    the message's printf arguments) holds one logger for the whole process, the one given to
    it last, so each message is routed here to the unit of its componentEnvironment, or, from an
    FMU that does not pass that on, to the one open unit of its instanceName (else dropped)."""
    unit = _FMI2_UNITS.get(environment)
    if unit is None:
        name = (instance or b"").decode(errors="replace")
        named = [u for u in list(_FMI2_UNITS.values()) if u.name == name]
        unit = named[0] if len(named) == 1 else None
    if unit is not None:
        unit._log(environment, status, category, message)


_FMI2_LOGGER = fmi2CallbackLoggerTYPE(_route_fmi2_message)


def _uri_safe(path: Path) -> bool:
    """Whether the file URI of `path` is the path itself (nothing percent-encoded): pythonfmu's
    FMUs decode only %20 of the resource URI a host passes, so a `+`, `%`, `#` or non-ASCII letter
    in it made fmi2Instantiate import from a folder that does not exist and crash (SIGSEGV)."""
    return path.as_uri() == "file://" + str(path)


def extraction_folder(cache: Path) -> Path:
    """Where FMUs are extracted: `cache`, or where its file URI would be percent-encoded, a
    folder of this user's under the temporary directory (HarnessError if that is no better)."""
    cache = Path(cache).resolve()
    if _uri_safe(cache):
        return cache
    fallback = Path(tempfile.gettempdir()).resolve() / f"lkfmu-fmus-{os.getuid()}"
    if not _uri_safe(fallback):
        raise HarnessError(f"cannot extract FMUs to {cache} or {fallback}: FMUs read their resources from "
                           f"a file URI, and these paths need percent-encoding (set TMPDIR to a path of "
                           f"ASCII letters, digits and -_./)")
    return fallback


def _extract_once(path: Path, cache: Path, digest: str) -> Path:
    """The folder the FMU of content `digest` is extracted into (extracted at the first use into
    a folder of its own, renamed into place whole: no process writes into a folder another
    uses, nor takes a half-extracted one for complete)."""
    stem = re.sub(r"[^A-Za-z0-9._-]", "_", path.stem)  # the FMU file's name may have any letter
    target = extraction_folder(cache) / f"{stem}-{digest}"
    if not (target / "modelDescription.xml").exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        work = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}-"))
        try:
            extract(str(path), str(work))
            if target.exists() and not (target / "modelDescription.xml").exists():
                shutil.rmtree(target, ignore_errors=True)  # half-extracted by lkfmu 9e5d540 or before
            try:
                work.rename(target)
            except OSError:  # another process's extraction came first
                pass
        finally:
            shutil.rmtree(work, ignore_errors=True)
    return target


def _base_unit(unit: str, definitions: dict) -> tuple[dict, float, float]:
    """(SI exponents, factor, offset) of a unit: base = factor * value + offset."""
    if unit in definitions and definitions[unit].baseUnit is not None:
        base = definitions[unit].baseUnit
        exponents = {k: getattr(base, k) for k in ("kg", "m", "s", "A", "K", "mol", "cd", "rad") if getattr(base, k)}
        return exponents, base.factor, base.offset
    if unit in UNITS:
        return UNITS[unit][0], UNITS[unit][1], 0.0
    raise HarnessError(f"unit {unit!r}: neither defined in the FMU's UnitDefinitions nor known to lkfmu")


_DESCRIBED: dict[tuple, tuple] = {}  # (path, size, mtime) -> (digest, model description), this process's


def _described(path: Path) -> tuple:
    """(content digest, fmpy's model description) of an FMU file: parsed once for each content
    and fmpy version (lkfmu/cache.py: 8-10 ms of a run's start), and in a process once for each
    file as it is (a benchmark's or the test suite's next run: 3 ms an FMU of hashing and unpickling)."""
    status = path.stat()
    key = (str(path.resolve()), status.st_size, status.st_mtime_ns)
    if key not in _DESCRIBED:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        try:
            description = cached("fmu-description", f"fmpy {fmpy.__version__}\0{digest}".encode(),
                                 lambda: read_model_description(str(path)))
        except Exception as error:  # fmpy raises plain Exceptions for unreadable files
            lines = [line.strip() for line in str(error).splitlines() if line.strip()]
            first = " ".join(lines[:2]) + (f" (and {len(lines) - 2} more)" if len(lines) > 2 else "")
            raise HarnessError(f"{path}: not a readable FMU: {first}") from error
        _DESCRIBED[key] = digest, description
    return _DESCRIBED[key]


_PROTOTYPES: dict[type, list] = {}  # fmpy class -> (name, argnames, argtypes, restype) of its FMI functions


class _Prototyped:
    """fmpy's slave with its FMI functions' ctypes prototypes made once in a process: fmpy
    derives them for every instance from its methods' signatures (inspect: 2-3 ms an FMU); the
    functions themselves are still looked up in each instance's library."""

    def _loadFunctions(self) -> None:
        kind = type(self)
        if kind not in _PROTOTYPES:
            super()._loadFunctions()
            _PROTOTYPES[kind] = [(name, f.argnames, f.argtypes, f.restype) for name, f in self._functions.items()]
            return
        for name, argnames, argtypes, restype in _PROTOTYPES[kind]:
            function = getattr(self.dll, name)
            function.argnames, function.argtypes, function.restype = argnames, argtypes, restype
            self._functions[name] = function


class FMU2PrototypedSlave(_Prototyped, FMU2Slave):  # fmpy tells the FMI version by the class name's start
    pass


class FMU3PrototypedSlave(_Prototyped, FMU3Slave):
    pass


class FmuUnit:
    """An instantiated co-simulation FMU; `messages` collects what it logged. `names` maps the
    master's variable names to the FMU's (the rest are the same), `units` the master's names to
    its units (a Real the FMU declares in another unit of the same dimension is converted)."""

    def __init__(self, path, instance_name: str, cache: Path, names: dict | None = None, units: dict | None = None):
        path = Path(path)
        if not path.is_file():
            raise HarnessError(f"no FMU at {path}")
        digest, self.description = _described(path)
        if self.description.coSimulation is None:
            raise HarnessError(f"{path}: not a co-simulation FMU")
        self.path = path
        self.name = instance_name
        self.variables = {v.name: v for v in self.description.modelVariables}
        self.names = dict(names or {})
        self.units = dict(units or {})
        self._scales: dict[str, tuple[float, float]] = {}
        self._refs: dict[tuple, list] = {}
        self._calls: dict[tuple, tuple] = {}  # prepared FMI calls (`_call`), made after instantiation
        self.messages: list[tuple[str, str]] = []
        self.fmi3 = self.description.fmiVersion.startswith("3.")
        arguments = dict(guid=self.description.guid, unzipDirectory=str(_extract_once(path, Path(cache), digest)),
                         modelIdentifier=self.description.coSimulation.modelIdentifier,
                         instanceName=instance_name)
        if self.fmi3:
            self.fmu = FMU3PrototypedSlave(**arguments)
        else:
            self._environment = next(_ENVIRONMENTS)
            self._callbacks = fmi2CallbackFunctions()
            self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
            self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
            self._callbacks.componentEnvironment = self._environment
            self.fmu = FMU2PrototypedSlave(**arguments)
        self.instantiated = False

    def _log(self, environment, status, category, message):
        """fmi3LogMessageCallback (fmpy makes one for each instance), and where
        `_route_fmi2_message` hands this unit's FMI 2 messages."""
        self.messages.append((STATUS_NAMES[status] if 0 <= status < len(STATUS_NAMES) else str(status),
                              (message or b"").decode(errors="replace")))

    def their(self, name: str) -> str:
        """The FMU's name for the master's `name`."""
        return self.names.get(name, name)

    def has(self, name: str, causality: str | None = None) -> bool:
        """The FMU has the master's `name` (of that causality, if given)."""
        variable = self.variables.get(self.their(name))
        return variable is not None and causality in (None, variable.causality)

    def missing(self, inputs=(), outputs=()) -> list[str]:
        """The named inputs and outputs the FMU lacks, as "input delta (steering_angle)"."""
        def label(kind, n):
            return f"{kind} {n}" + (f" ({self.their(n)})" if self.their(n) != n else "")
        return ([label("input", n) for n in inputs if not self.has(n, "input")]
                + [label("output", n) for n in outputs if not self.has(n, "output")])

    def require(self, inputs=(), outputs=()) -> None:
        """Raise HarnessError listing every named input or output the FMU lacks."""
        missing = self.missing(inputs, outputs)
        if missing:
            raise HarnessError(f"{self.path.name} lacks what the harness connects: {', '.join(missing)}")

    def scale(self, name: str) -> tuple[float, float]:
        """(a, b) with the master's value = a * the FMU's + b: (1, 0) unless both state units."""
        if name not in self._scales:
            variable = self.variables[self.their(name)]
            theirs = variable.unit or (variable.declaredType.unit if variable.declaredType is not None else None)
            ours = self.units.get(name)
            if not theirs or not ours or theirs == ours:
                self._scales[name] = (1.0, 0.0)
            else:
                definitions = {u.name: u for u in self.description.unitDefinitions}
                (their_base, tf, to), (our_base, of, oo) = _base_unit(theirs, definitions), _base_unit(ours, {})
                if their_base != our_base:
                    raise HarnessError(f"{self.path.name}: {variable.name} is in {theirs}, which cannot be "
                                       f"converted to {name}'s {ours}")
                self._scales[name] = (tf / of, (to - oo) / of)
        return self._scales[name]

    def start(self, start_time: float, stop_time: float, parameters: dict) -> None:
        """Instantiate, set the parameters it has, and initialise (HarnessError on failure)."""
        try:
            self.instantiate()
            if self.fmi3:
                self.fmu.enterInitializationMode(startTime=start_time, stopTime=stop_time)
            else:
                self.fmu.setupExperiment(startTime=start_time, stopTime=stop_time)
                self.fmu.enterInitializationMode()
            self.set({name: value for name, value in parameters.items() if self.has(name)})
            self.fmu.exitInitializationMode()
        except Exception as error:  # fmpy raises FMICallException or plain Exception
            raise HarnessError(f"{self.path.name} failed to initialise: {self.last_error()} ({error})") from error

    def instantiate(self) -> None:
        self._calls.clear()
        if self.fmi3:
            self.fmu.instantiate(loggingOn=True, logMessage=self._log)
        else:
            _FMI2_UNITS[self._environment] = self
            self._callbacks.logger = _FMI2_LOGGER
            addLoggerProxy(byref(self._callbacks))  # the proxy's logger is ours again, whoever set it since
            self.fmu.instantiate(callbacks=self._callbacks, loggingOn=True)
        self.instantiated = True

    def set(self, values: dict) -> None:
        """Set variables of any type by the master's names (each converted to the FMU's unit;
        FmuCallError on a status worse than warning)."""
        try:
            for name, value in values.items():
                variable = self.variables[self.their(name)]
                vr = [variable.valueReference]
                if variable.type in ("Real", "Float64"):
                    a, b = self.scale(name)
                    value = float(value) if (a, b) == (1.0, 0.0) else (float(value) - b) / a
                    (self.fmu.setFloat64 if self.fmi3 else self.fmu.setReal)(vr, [value])
                elif variable.type in ("Integer", "Enumeration", "Int32"):
                    (self.fmu.setInt32 if self.fmi3 else self.fmu.setInteger)(vr, [int(value)])
                elif variable.type == "Boolean":
                    self.fmu.setBoolean(vr, [bool(value)])
                else:
                    self.fmu.setString(vr, [str(value)])
        except FMICallException as error:  # fmpy's, which knows no unit
            raise FmuCallError(self, error.function, error.status) from error

    def _references(self, names) -> list:
        """The value references of the master's `names`, and (index, a, b) of each to convert."""
        key = tuple(names)
        if key not in self._refs:
            refs = [self.variables[self.their(n)].valueReference for n in key]
            real = [k for k, n in enumerate(key) if self.variables[self.their(n)].type in ("Real", "Float64")]
            self._refs[key] = refs, [(k, *self.scale(key[k])) for k in real if self.scale(key[k]) != (1.0, 0.0)]
        return self._refs[key]

    def _call(self, direction: str, kind: str, names) -> tuple:
        """(FMI function, its arguments, the values array, name, conversions) of getting or setting
        `names` of one type: the value-reference and value arrays are made once and reused."""
        key = (direction, kind, names)
        if key not in self._calls:
            refs, conversions = self._references(names)
            suffix, ctype = TYPED_CALLS[3 if self.fmi3 else 2][kind]
            name = f"fmi{3 if self.fmi3 else 2}{direction}{suffix}"
            values = (ctype * len(refs))()
            arguments = (self.fmu.component, (c_uint * len(refs))(*refs), len(refs), values)
            self._calls[key] = (self.fmu._functions[name], arguments + ((len(refs),) if self.fmi3 else ()),
                                values, name, conversions)
        return self._calls[key]

    def _get(self, kind: str, names) -> list:
        function, arguments, values, name, conversions = self._call("Get", kind, names)
        status = function(*arguments)
        if status > WARNING:
            raise FmuCallError(self, name, status)
        values = values[:]
        for k, a, b in conversions:  # none where the units agree: the values pass as they are
            values[k] = a * values[k] + b
        return values

    def get_reals(self, names) -> list[float]:
        return self._get("Real", tuple(names))

    def get_integers(self, names) -> list[int]:
        return self._get("Integer", tuple(names))

    def get_booleans(self, names) -> list:
        return self._get("Boolean", tuple(names))

    def get_strings(self, names) -> list[bytes]:
        """Strings as the FMU's bytes (copied before the next call may free them)."""
        return self._get("String", tuple(names))

    def set_reals(self, names: tuple, values) -> None:
        """Set Reals by the master's names (as `set`, through one prepared call)."""
        function, arguments, array, name, conversions = self._call("Set", "Real", names)
        array[:] = values
        for k, a, b in conversions:
            array[k] = (array[k] - b) / a
        status = function(*arguments)
        if status > WARNING:
            raise FmuCallError(self, name, status)

    def do_step(self, time: float, step: float) -> None:
        """doStep from `time` over `step` (FmuCallError on a status worse than warning); FMI
        3.0's event, termination and early-return flags are not read (the harness's FMUs and
        the master do not use them)."""
        if ("doStep",) not in self._calls:
            name = "fmi3DoStep" if self.fmi3 else "fmi2DoStep"
            flags = (c_bool(True), *(byref(flag) for flag in (c_bool(), c_bool(), c_bool(), c_double())))
            self._calls[("doStep",)] = (self.fmu._functions[name], self.fmu.component,
                                        flags if self.fmi3 else (1,), name)
        function, component, flags, name = self._calls[("doStep",)]
        status = function(component, time, step, *flags)
        if status > WARNING:
            raise FmuCallError(self, name, status)

    def last_error(self) -> str:
        """Why the FMU failed: its last error-level message (the model's own words), else its
        last fatal one (pythonfmu's report of the exception), else its last message."""
        for level in ("error", "fatal"):
            for status, message in reversed(self.messages):
                if status == level:
                    return message
        return self.messages[-1][1] if self.messages else "no message logged"

    @property
    def fatal(self) -> bool:
        """The FMU reported fmi2Fatal: FMI 2 allows no further call on the instance."""
        return any(status == "fatal" for status, _ in self.messages)

    def close(self) -> None:
        """Terminate and free the instance (not after fmi2Fatal). The shared library stays
        loaded: pythonfmu's binary crashes when reloaded after a fatal error."""
        if self.instantiated and not self.fatal:
            try:
                self.fmu.terminate()
            except Exception:  # an FMU in an error state may refuse; it is freed all the same
                pass
            self.fmu.freeInstance()
        self.instantiated = False
        if not self.fmi3:
            _FMI2_UNITS.pop(self._environment, None)
