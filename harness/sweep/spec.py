"""Sweep SPECs: a base scenario, the fields to vary and the design, validated into cases.

A SPEC is TOML:

    name = "table4_obstacle"
    scenario = "table4"            # a shipped scenario or a .toml file (relative to the SPEC)
    design = "grid"                # grid: every combination; random: `samples` draws with `seed`
    [fixed]                        # overrides applied to every case
    "simulation.t_end" = 2.0
    [linked]                       # fields that take a varied field's value in every case
    "controller.vmax" = "initial.vx"
    [vary]                         # dotted scenario paths; obstacle and list indices count from 1
    "initial.vx" = [6.0, 8.0, 10.0]                              # a list
    "obstacles.1.epsilon" = { start = 0.1, stop = 0.9, step = 0.2 }  # a range, stop included
    "vehicle.mu" = { uniform = [0.3, 1.0], samples = 4, seed = 1 }   # random samples

Paths are the scenario file's keys (`lkfmu/scenario.py`, SCHEMA): `obstacles.1.epsilon` is the
first obstacle's epsilon, as the FMUs' `obstacle[1].epsilon`; `controller.weights.2` is p2.
In a random design every case draws each field anew: uniformly in a `uniform` interval, or one
of a list's or range's values. Every case is validated as a scenario before any runs.
"""

import copy
import hashlib
import itertools
import json
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lkfmu.errors import ScenarioError
from lkfmu.files import read_text_file
from lkfmu.scenario import (BOX, MAX_FILE_BYTES, OBSTACLE, SCHEMA, Field, load_scenario_tables, resolve_scenario_path,
                            scenario_from_data)

DESIGNS = ("grid", "random")
TOP_KEYS = ("name", "description", "scenario", "design", "samples", "seed", "fixed", "vary", "linked")
RANGE_KEYS = {"start", "stop", "step"}
UNIFORM_KEYS = {"uniform", "samples", "seed"}
MAX_CASES = 100_000  # the client holds every case and its future


class SpecError(ScenarioError):
    """A sweep SPEC is invalid; the message names the file and the field."""


@dataclass(frozen=True)
class Case:
    """One run of a sweep: the varied values and the scenario data they give."""

    case_id: str  # stable: a hash of `values`
    values: dict  # dotted path -> value, in the SPEC's order
    data: dict  # the base scenario's data with the fixed and varied overrides


@dataclass(frozen=True)
class Sweep:
    """A validated SPEC and its cases."""

    name: str
    description: str
    source: str  # the SPEC file
    text: str  # the SPEC file's contents
    scenario_path: Path  # the base scenario file
    fields: tuple  # the varied dotted paths, in the SPEC's order
    design: str
    cases: tuple  # of Case
    context: str  # hash of the base scenario and the fixed overrides: what every case shares


def case_id(values: dict) -> str:
    """A stable id of a case: the first 16 hex digits of the SHA-256 of its values as JSON."""
    text = json.dumps(values, sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _schema_field(where: str, path: str, base: dict) -> tuple[Field, Field | None]:
    """The schema Field a dotted path names and, for a list item, the list's Field; a SpecError
    naming the path when there is no such field (or no such obstacle in the base scenario)."""
    parts = path.split(".")
    node, obstacles, parent = SCHEMA, base.get("obstacles", []), None
    for depth, part in enumerate(parts):
        so_far = ".".join(parts[:depth + 1])
        if node is SCHEMA["obstacles"]:
            if not (part.isdigit() and 1 <= int(part) <= len(obstacles)):
                raise SpecError(f"{where}: {path}: {so_far}: the base scenario's obstacles are numbered "
                                f"1..{len(obstacles)} (from 1, as the FMUs' obstacle[1])")
            node = OBSTACLE
        elif isinstance(node, dict) or node is OBSTACLE["box"]:
            table = BOX if node is OBSTACLE["box"] else node
            if part not in table:
                raise SpecError(f"{where}: {path}: no scenario field {so_far} (allowed here: {', '.join(table)})")
            node = table[part]
        elif node.items:
            if not (part.isdigit() and 1 <= int(part) <= len(node.items)):
                raise SpecError(f"{where}: {path}: {so_far}: items are numbered 1..{len(node.items)} "
                                f"({', '.join(node.items)})")
            node, parent = Field(float, node.low, node.high), node
        else:
            raise SpecError(f"{where}: {path}: {'.'.join(parts[:depth])} has no fields")
    if isinstance(node, dict) or node is SCHEMA["obstacles"] or node is OBSTACLE["box"]:
        raise SpecError(f"{where}: {path}: names a table, not a field")
    return node, parent


def apply_override(data: dict, path: str, value) -> None:
    """Set a dotted path in scenario data (numeric parts index lists from 1), in place."""
    parts = path.split(".")
    target = data
    for part, following in zip(parts[:-1], parts[1:]):
        if isinstance(target, list):
            target = target[int(part) - 1]
        else:
            target = target.setdefault(part, [] if following.isdigit() else {})
    last = parts[-1]
    if isinstance(target, list):
        target[int(last) - 1] = value
    else:
        target[last] = value


def one_based_paths(message: str) -> str:
    """Scenario messages name obstacles and list items from 0 (`obstacles[0].x0`); SPECs from 1."""
    message = re.sub(r"obstacles\[(\d+)\]", lambda m: f"obstacles.{int(m.group(1)) + 1}", message)
    return re.sub(r"\[(\d+)\]", lambda m: f".{int(m.group(1)) + 1}", message)


def _clean(value: float) -> float:
    """Range points without float noise (0.1 + 2 * 0.1 -> 0.3), so that ids are readable."""
    return float(f"{value:.12g}")


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _scalar(where: str, value):
    if isinstance(value, (bool, int, float, str)) and not (isinstance(value, float) and not math.isfinite(value)):
        return value
    raise SpecError(f"{where}: expected numbers, strings or booleans, got {value!r}")


def _field_values(where: str, spec, design: str, default_seed: int):
    """A field's values (a list) or, in a random design, ('uniform', lo, hi) to draw from."""
    if isinstance(spec, list):
        if not spec:
            raise SpecError(f"{where}: an empty list")
        values = [_scalar(where, v) for v in spec]
        kinds = {"number" if isinstance(v, (int, float)) and not isinstance(v, bool) else type(v).__name__
                 for v in values}
        if len(kinds) > 1:
            raise SpecError(f"{where}: values of one kind only (numbers, strings or booleans), got {spec!r}")
        repeated = [v for v in values if values.count(v) > 1]
        if repeated:
            raise SpecError(f"{where}: {repeated[0]!r} is listed twice")
        return values
    if not isinstance(spec, dict):
        raise SpecError(f"{where}: expected a list, {{start, stop, step}} or {{uniform = [lo, hi], ...}}, "
                        f"got {spec!r}")
    if "uniform" in spec:
        unknown = sorted(set(spec) - UNIFORM_KEYS)
        bounds = spec["uniform"]
        if unknown:
            raise SpecError(f"{where}.{unknown[0]}: unknown key (allowed: {', '.join(sorted(UNIFORM_KEYS))})")
        if not (isinstance(bounds, list) and len(bounds) == 2 and all(_is_number(b) for b in bounds)
                and bounds[0] < bounds[1] and math.isfinite(bounds[1] - bounds[0])):
            raise SpecError(f"{where}.uniform: expected [low, high] with low < high (and high - low a finite "
                            f"number), got {bounds!r}")
        if design == "random":
            if "samples" in spec:
                raise SpecError(f"{where}.samples: in a random design the SPEC's `samples` counts the cases")
            return ("uniform", float(bounds[0]), float(bounds[1]))
        samples, seed = spec.get("samples"), _integer(f"{where}.seed", spec.get("seed", default_seed), 0)
        if not (isinstance(samples, int) and not isinstance(samples, bool) and 1 <= samples <= MAX_CASES):
            raise SpecError(f"{where}.samples: a grid design needs the number of random samples "
                            f"(1..{MAX_CASES}), got {samples!r}")
        return [float(v) for v in np.random.default_rng(seed).uniform(bounds[0], bounds[1], samples)]
    if set(spec) != RANGE_KEYS:
        raise SpecError(f"{where}: a range needs exactly start, stop and step, got {sorted(spec)}")
    start, stop, step = (spec[k] for k in ("start", "stop", "step"))
    if not all(_is_number(v) for v in (start, stop, step)):
        raise SpecError(f"{where}: start, stop and step must be numbers, got {spec!r}")
    if not (step > 0 and stop >= start):
        raise SpecError(f"{where}: expected step > 0 and stop >= start, got {spec!r}")
    ratio = (stop - start) / step  # inf where the span overflows or the step is tiny
    count = math.floor(ratio + 1e-9) + 1 if ratio <= MAX_CASES else math.inf
    if count > MAX_CASES:
        raise SpecError(f"{where}: more than {MAX_CASES} values, got {spec!r}")
    if all(isinstance(v, int) for v in (start, stop, step)):
        return [start + i * step for i in range(count)]
    return [_clean(start + i * step) for i in range(count)]


def _flatten(table: dict, prefix: str = "") -> dict:
    """`[vary] initial.vx = [...]` (nested tables) and `"initial.vx" = [...]` (quoted) alike."""
    flat = {}
    for key, value in table.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and not ({"start", "uniform"} & set(value)):
            flat.update(_flatten(value, path + "."))
        else:
            flat[path] = value
    return flat


def _integer(where: str, value, low: int):
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= low):
        raise SpecError(f"{where}: expected an integer >= {low}, got {value!r}")
    return value


def _cases(where: str, design: str, fields: dict, samples, seed: int) -> list[dict]:
    """The varied values of every case, in design order."""
    if design == "grid":
        count = math.prod(len(v) for v in fields.values())
        if count > MAX_CASES:
            raise SpecError(f"{where}: vary: {count} cases, more than {MAX_CASES}")
        return [dict(zip(fields, combination)) for combination in itertools.product(*fields.values())]
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(samples):
        case = {}
        for path, values in fields.items():
            if isinstance(values, tuple):
                case[path] = float(rng.uniform(values[1], values[2]))
            else:
                case[path] = values[int(rng.integers(len(values)))]
        cases.append(case)
    return cases


def parse_spec(text: str, where: str, base: Path | None = None) -> Sweep:
    """Validate SPEC text and every case it makes; `base` resolves the scenario path."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise SpecError(f"{where}: not valid TOML: {error}") from error
    unknown = sorted(set(raw) - set(TOP_KEYS))
    if unknown:
        raise SpecError(f"{where}: {unknown[0]}: unknown key (allowed: {', '.join(TOP_KEYS)})")
    for key in ("name", "scenario"):
        if not isinstance(raw.get(key), str) or not raw[key]:
            raise SpecError(f"{where}: {key}: missing (expected a string)")
    design = raw.get("design", "grid")
    if design not in DESIGNS:
        raise SpecError(f"{where}: design: {design!r} is not one of {list(DESIGNS)}")
    seed = _integer(f"{where}: seed", raw.get("seed", 0), 0)  # numpy's seeds are >= 0
    samples = None
    if design == "random":
        samples = _integer(f"{where}: samples", raw.get("samples"), 1)
        if samples > MAX_CASES:
            raise SpecError(f"{where}: samples: {samples} cases, more than {MAX_CASES}")
    elif "samples" in raw:
        raise SpecError(f"{where}: samples: only a random design has it (this one is {design})")
    scenario_path = _scenario_path(where, raw["scenario"], base)
    try:
        base_raw = load_scenario_tables(scenario_path)
    except ScenarioError as error:
        raise SpecError(f"{where}: scenario: cannot load {scenario_path}: {error}") from error
    for section in ("fixed", "vary", "linked"):
        if not isinstance(raw.get(section, {}), dict):
            raise SpecError(f"{where}: [{section}] must be a table")
    fixed = _flatten(raw.get("fixed", {}))
    vary = _flatten(raw.get("vary", {}))
    linked = _flatten(raw.get("linked", {}))
    if not vary:
        raise SpecError(f"{where}: vary: no field to vary")
    for target, source in linked.items():
        if source not in vary:
            raise SpecError(f"{where}: linked.{target}: {source!r} is not a varied field "
                            f"(varied: {', '.join(vary)})")
    both = sorted((fixed.keys() & vary.keys()) | (linked.keys() & (fixed.keys() | vary.keys())))
    if both:
        raise SpecError(f"{where}: {both[0]}: set twice (fixed, varied or linked)")
    shared = copy.deepcopy(base_raw)
    for path in [*fixed, *vary, *linked]:
        _, list_field = _schema_field(where, path, base_raw)
        if list_field is not None:  # an item of a list the base leaves at its default
            table = shared
            for part in path.split(".")[:-2]:
                table = table[int(part) - 1] if isinstance(table, list) else table.setdefault(part, {})
            table.setdefault(path.split(".")[-2], list(list_field.default or []))
    for path, value in fixed.items():
        apply_override(shared, path, value)
    fields = {path: _field_values(f"{where}: vary.{path}", spec, design, seed) for path, spec in vary.items()}
    cases, seen = [], set()
    for values in _cases(where, design, fields, samples, seed):
        identifier = case_id(values)
        if identifier in seen:  # a random design may draw a case twice: run it once
            continue
        seen.add(identifier)
        data = copy.deepcopy(shared)
        for path, value in values.items():
            apply_override(data, path, value)
        for target, source in linked.items():
            apply_override(data, target, values[source])
        case_where = f"{where}: case {identifier} ({_describe(values)})"
        try:
            scenario_from_data(copy.deepcopy(data), case_where, scenario_path.parent)
        except ScenarioError as error:
            raise SpecError(one_based_paths(str(error))) from error
        cases.append(Case(identifier, values, data))
    context = hashlib.sha256(json.dumps([shared, linked], sort_keys=True, default=str).encode()).hexdigest()[:16]
    return Sweep(name=raw["name"], description=raw.get("description", ""), source=where, text=text,
                 scenario_path=scenario_path, fields=tuple(vary), design=design, cases=tuple(cases),
                 context=context)


def _describe(values: dict) -> str:
    return ", ".join(f"{path} = {value!r}" for path, value in values.items())


def _scenario_path(where: str, name: str, base: Path | None) -> Path:
    path = Path(name)
    if base is not None and path.suffix == ".toml" and not path.is_absolute():
        path = base / path
    try:
        found = resolve_scenario_path(str(path))
    except ScenarioError as error:
        raise SpecError(f"{where}: scenario: {error}") from error
    if not found.is_file():
        raise SpecError(f"{where}: scenario: no such file {found}")
    return found


def shipped_specs() -> dict[str, Path]:
    """Name -> path of the SPECs shipped with the package (`lkfmu/sweeps/`)."""
    from importlib import resources

    folder = resources.files("lkfmu") / "sweeps"
    return {Path(str(p)).stem: Path(str(p)) for p in sorted(folder.iterdir(), key=lambda p: p.name)
            if p.name.endswith(".toml")}


def load_spec(name_or_path: str) -> Sweep:
    """A shipped SPEC by name, or a SPEC file, validated with all its cases."""
    path = shipped_specs().get(name_or_path, Path(name_or_path))
    if not path.is_file():
        raise SpecError(f"{path}: no such SPEC file (shipped SPECs: {', '.join(shipped_specs())})")
    return parse_spec(read_text_file(path, MAX_FILE_BYTES, SpecError), str(path), path.parent)
