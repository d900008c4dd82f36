"""What both FMU models share: variables, parameters taken from the scenario schema, errors.

Parameters: every scenario field of the tables a model exposes becomes an FMU parameter of the
same dotted name (list items by their own names: `controller.p1` ... `controller.p4`); up to
`OBSTACLE_SLOTS` obstacles appear as `obstacle[i].x0` and so on. The String parameter `scenario`
names a base scenario (a shipped name or a .toml path); the parameters a host sets override it.
A value outside its range is logged as an error naming the variable and rejected (pythonfmu
returns fmi2Fatal for it); so is a scenario that does not validate, at fmi2ExitInitializationMode.
"""

import copy
import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from lkfmu.errors import LkfmuError, ScenarioError, clip
from lkfmu.files import read_text_file
from lkfmu.scenario import (BOX, MAX_FILE_BYTES, OBSTACLE, SCHEMA, SHIPPED_DIR, Field, Scenario,
                            check_value, echo,
                            resolve_scenario_path, scenario_from_data)

DEFAULT_SCENARIO = "table4"
OBSTACLE_SLOTS = 4
NO_OBSTACLE = "none"

ERROR, WARNING = "error", "warning"


@dataclass
class Variable:
    """One FMI scalar variable as the model declares it (pythonfmu builds it in `build.py`)."""

    name: str
    kind: str  # "Real", "Integer", "Boolean" or "String"
    causality: str  # "parameter", "input" or "output"
    description: str
    getter: Callable[[], Any]
    setter: Callable[[Any], None] | None = None

    @property
    def variability(self) -> str:
        if self.causality == "parameter":
            return "fixed"
        return "continuous" if self.kind == "Real" else "discrete"


@dataclass(frozen=True)
class Parameter:
    """An FMU parameter and where it lands in a scenario's data."""

    name: str
    path: tuple  # keys (and list or obstacle indices) into the scenario data
    spec: Field

    @property
    def kind(self) -> str:
        kind = self.spec.kind
        return {float: "Real", list: "Real", int: "Integer", bool: "Boolean", str: "String"}[kind]


def schema_parameters(tables) -> list[Parameter]:
    """The parameters of the given scenario tables, list fields expanded into their items,
    tables within them (`sensors.y`) into their fields (`sensors.y.noise`)."""
    found = []

    def add(prefix: tuple, schema: dict) -> None:
        for key, spec in schema.items():
            path, name = prefix + (key,), ".".join(prefix + (key,))
            if isinstance(spec, dict):
                add(path, spec)
            elif spec.items:
                item = Field(float, spec.low, spec.high, doc=spec.doc)
                found.extend(Parameter(".".join(prefix + (item_name,)), path + (i,), item)
                             for i, item_name in enumerate(spec.items))
            else:
                found.append(Parameter(name, path, spec))

    for table in tables:
        add((table,), SCHEMA[table])
    return found


def obstacle_parameters() -> list[Parameter]:
    """Obstacle slots: obstacle[1].shape ("none" leaves the slot empty), .x0, ..., .box_width."""
    shape = Field(str, choices=OBSTACLE["shape"].choices + (NO_OBSTACLE,),
                  doc=f"{OBSTACLE['shape'].doc}; {NO_OBSTACLE}: no obstacle in this slot")
    found = []
    for slot in range(OBSTACLE_SLOTS):
        prefix = f"obstacle[{slot + 1}]"
        found.append(Parameter(f"{prefix}.shape", ("obstacles", slot, "shape"), shape))
        found += [Parameter(f"{prefix}.{key}", ("obstacles", slot, key), OBSTACLE[key])
                  for key in ("x0", "xe", "epsilon")]
        found += [Parameter(f"{prefix}.box_{key}", ("obstacles", slot, "box", key),
                            Field(float, spec.low, spec.high,
                                  doc=f"{spec.doc}; all box fields 0: the paper's box"))
                  for key, spec in BOX.items()]
    return found


def _lookup(data: dict, path: tuple):
    value = data
    for key in path:
        if isinstance(value, list):
            if key >= len(value):
                return None
        elif key not in value:
            return None
        value = value[key]
    return value


def _fmu_names(message: str) -> str:
    """Rewrite scenario paths in a message into FMU variable names."""
    for table, fields in SCHEMA.items():
        if isinstance(fields, dict):
            for key, spec in fields.items():
                for i, item in enumerate(() if isinstance(spec, dict) else spec.items):
                    message = message.replace(f"{table}.{key}[{i}]", f"{table}.{item}")
    for slot in range(OBSTACLE_SLOTS):
        message = message.replace(f"obstacles[{slot}].box.", f"obstacle[{slot + 1}].box_")
        message = message.replace(f"obstacles[{slot}]", f"obstacle[{slot + 1}]")
    return message


_BUILT: dict[tuple, Scenario] = {}  # this process's scenarios of base files and values (`_built`)
BUILT_KEPT = 64  # the most kept: the oldest goes first


def _built(key: tuple | None, where: str, build: Callable[[], Scenario]) -> Scenario:
    """`build()`, or the scenario it gave before for the same `key` (a base file as it is and
    the values over it; None: do not keep), as from `where`. Each FMU instance builds its
    scenario four times (the default base, its values, the host's base, the host's values),
    both FMUs of a run the same ones, and a benchmark's or the test suite's next run them all again."""
    if key is None:
        return build()
    if key not in _BUILT:
        scenario = build()
        if len(_BUILT) >= BUILT_KEPT:
            del _BUILT[next(iter(_BUILT))]
        _BUILT[key] = scenario
    return dataclasses.replace(_BUILT[key], source=where)


class ParameterStore:
    """Parameter values: a base scenario plus the values a host set explicitly."""

    def __init__(self, owner: str, parameters: list[Parameter], shipped_folder: Path = SHIPPED_DIR):
        self.owner = owner
        self.parameters = {p.name: p for p in parameters}
        self.shipped_folder = shipped_folder
        self.scenario_name = ""
        self.explicit: dict[str, Any] = {}
        self._validated: Scenario | None = None  # scenario() of the values as they are, once valid
        self._base_raw, self._base_dir, self._base_key = self._load_base("")
        self._base = self._built_base(owner)

    def _load_base(self, name: str):
        """(the file's tables, its folder, its key for `_built`: None for a road read from a
        track file, which may change without the scenario file)."""
        path = resolve_scenario_path(name or DEFAULT_SCENARIO, self.shipped_folder)
        raw = tomllib.loads(read_text_file(path, MAX_FILE_BYTES, ScenarioError))
        road = raw.get("road")
        if isinstance(road, dict) and road.get("type", "") == "track":
            return raw, path.parent, None
        status = path.stat()
        return raw, path.parent, (str(path.resolve()), status.st_size, status.st_mtime_ns)

    def _built_base(self, where: str) -> Scenario:
        return _built(self._base_key and (self._base_key,), where,
                      lambda: scenario_from_data(copy.deepcopy(self._base_raw), where, self._base_dir))

    def value(self, name: str):
        """The current value: set explicitly, else the base scenario's."""
        if name in self.explicit:
            return self.explicit[name]
        parameter = self.parameters[name]
        value = _lookup(self._base.data, parameter.path)
        if value is not None:
            return value
        if parameter.path[-1] == "shape":
            return NO_OBSTACLE  # an empty obstacle slot
        return "" if parameter.kind == "String" else 0  # a field the base leaves out

    def defined(self, name: str) -> bool:
        """True when the value is set explicitly or the base scenario has it (not a placeholder:
        an empty obstacle slot, a box left to the paper's, a field the base leaves out)."""
        return name in self.explicit or _lookup(self._base.data, self.parameters[name].path) is not None

    def set(self, name: str, value) -> None:
        """Check and keep a host's value (ScenarioError naming the variable if it is invalid)."""
        parameter = self.parameters[name]
        if parameter.kind == "Integer" and isinstance(value, float) and value.is_integer():
            value = int(value)
        self.explicit[name] = check_value(self.owner, name, parameter.spec, value)
        self._validated = None

    def set_scenario(self, name: str) -> None:
        """Choose the base scenario (a shipped name or a .toml path; "" for the default)."""
        try:
            self._base_raw, self._base_dir, self._base_key = self._load_base(name)
        except (tomllib.TOMLDecodeError, RecursionError, ScenarioError) as error:
            reason = "not valid TOML" if not isinstance(error, ScenarioError) else clip(str(error))
            raise ScenarioError(f"{self.owner}: scenario: cannot load {echo(name)}: {reason}") from error
        self._base = self._built_base(f"{self.owner}: scenario {echo(name)}")
        self.scenario_name = name
        self._validated = None

    def scenario(self) -> Scenario:
        """The scenario these values describe, validated as a whole (once for each set of values:
        the vehicle's tire outputs ask for it at every read in initialisation mode)."""
        if self._validated is None:
            key = self._base_key and (self._base_key, tuple((n, type(v), v) for n, v in self.explicit.items()))
            self._validated = _built(key, f"{self.owner} parameters", self._validate)
        return self._validated

    def _validate(self) -> Scenario:
        raw = copy.deepcopy(self._base_raw)
        obstacles = raw.setdefault("obstacles", [])
        for name, value in self.explicit.items():
            path = self.parameters[name].path
            if path[0] == "obstacles":
                slot = path[1]
                while len(obstacles) <= slot:
                    obstacles.append({"shape": NO_OBSTACLE})
                target = obstacles[slot]
                for key in path[2:-1]:
                    target = target.setdefault(key, {})
                target[path[-1]] = value
            elif isinstance(path[-1], int):  # a list item
                table = raw
                for key in path[:-2]:
                    table = table.setdefault(key, {})
                size = sum(p.path[:-1] == path[:-1] for p in self.parameters.values())
                default = _lookup(self._base.data, path[:-1]) or [0.0] * size
                table.setdefault(path[-2], list(default))[path[-1]] = value
            else:
                table = raw
                for key in path[:-1]:
                    table = table.setdefault(key, {})
                table[path[-1]] = value
        kept = []
        for obstacle in obstacles:
            if obstacle.get("shape") == NO_OBSTACLE:
                continue
            if "box" in obstacle and not any(obstacle["box"].values()):
                del obstacle["box"]
            elif "box" in obstacle:
                obstacle["box"] = {**{k: 0.0 for k in BOX}, **obstacle["box"]}
            kept.append(obstacle)
        raw["obstacles"] = kept
        try:
            return scenario_from_data(raw, f"{self.owner} parameters", self._base_dir)
        except ScenarioError as error:
            raise ScenarioError(_fmu_names(str(error))) from error


class FmuModel:
    """Base of the two FMU models: parameters, variables, logging and saved state."""

    model_name = ""
    description = ""
    parameter_tables: tuple = ()
    with_obstacles = False

    def __init__(self, log: Callable[[str, str], None], resources: str | None = None):
        """`resources`: the FMU's resources folder, whose copy of the shipped scenarios serves
        (the lkfmu package the host process imported may come from elsewhere)."""
        self.log = log
        parameters = schema_parameters(self.parameter_tables)
        if self.with_obstacles:
            parameters += obstacle_parameters()
        own = Path(resources, "lkfmu", "scenarios") if resources else None
        self.store = ParameterStore(self.model_name, parameters,
                                    own if own is not None and own.is_dir() else SHIPPED_DIR)
        self.scenario: Scenario = self.store.scenario()  # replaced at fmi2ExitInitializationMode
        self.time = 0.0
        self.failure = ""
        self.initializing = False  # between fmi2EnterInitializationMode and fmi2ExitInitializationMode

    # -- declarations -------------------------------------------------------------------
    def variables(self) -> list[Variable]:
        """All variables: `scenario`, the parameters, then the model's inputs and outputs."""
        declared = [Variable("scenario", "String", "parameter",
                             f"base scenario: a shipped name or a .toml file; '' = {DEFAULT_SCENARIO}",
                             lambda: self.store.scenario_name, self._guard(self.store.set_scenario))]
        for name, parameter in self.store.parameters.items():
            declared.append(Variable(name, parameter.kind, "parameter", parameter.spec.doc,
                                     lambda n=name: self.store.value(n),
                                     self._guard(lambda value, n=name: self.store.set(n, value))))
        return declared + self.signals()

    def signals(self) -> list[Variable]:
        raise NotImplementedError

    def _guard(self, setter):
        def guarded(value):
            try:
                setter(value)
            except LkfmuError as error:
                self.log(str(error), ERROR)
                raise
        return guarded

    # -- life cycle ---------------------------------------------------------------------
    def setup_experiment(self, start_time: float) -> None:
        self.time = float(start_time)

    def enter_initialization_mode(self) -> None:
        self.initializing = True

    def exit_initialization_mode(self) -> None:
        self.initializing = False
        try:
            self.scenario = self.store.scenario()
        except LkfmuError as error:
            self.log(str(error), ERROR)
            raise
        self.start()
        self.load_kernels()

    def start(self) -> None:
        """Set up the model from `self.scenario` at `self.time`."""
        raise NotImplementedError

    def load_kernels(self) -> None:
        """Run the model's compiled kernels once on throwaway objects, so that numba loads (or
        compiles) them here, in initialisation, and not in a real-time host's first doStep."""
        raise NotImplementedError

    def fail(self, message: str) -> bool:
        """Log an error and remember it: every later doStep is refused (fmi2Discard)."""
        self.failure = message
        self.log(message, ERROR)
        return False

    # -- saved state (fmi2GetFMUstate / fmi2SetFMUstate, JSON-serialisable) ---------------
    def get_state(self) -> dict:
        return {"time": self.time, "failure": self.failure, **self.dynamic_state()}

    def set_state(self, state: dict) -> None:
        self.time = state["time"]
        self.failure = state["failure"]
        self.restore_dynamic_state(state)

    def dynamic_state(self) -> dict:
        raise NotImplementedError

    def restore_dynamic_state(self, state: dict) -> None:
        raise NotImplementedError


def finite_or_large(value: float, large: float = 1e9) -> float:
    """inf as a large finite number, for outputs read by hosts that choke on inf."""
    return value if math.isfinite(value) else math.copysign(large, value)
