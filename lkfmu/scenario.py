"""Scenarios: TOML data files, validated field by field into the library's objects.

A scenario names the vehicle parameter set, the road and its obstacles, the initial state,
the controller's settings (Tables 2-4) and the simulated time. Every error names the file, the
field and what is allowed. Shipped scenarios live in `lkfmu/scenarios/`; `SCHEMA` below is
the reference for the format.
"""

import difflib
import math
import re
import reprlib
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lkfmu.control import CONTROLLER_KINDS
from lkfmu.control.mpc.config import MPC_FIELDS, MpcConfig
from lkfmu.control.paper import SOLVERS, ControllerConfig
from lkfmu.cost import cost_params
from lkfmu.errors import LkfmuError, RoadError, ScenarioError
from lkfmu.params import PARAMETER_SETS, VEHICLE_DOCS, VehicleParams, vehicle_parameters
from lkfmu.files import read_text_file
from lkfmu.offnominal import SENSED, plant_vehicle
from lkfmu.vehicle import STATE_UNITS
from lkfmu.protocols import CRITERIA, check_gates
from lkfmu.road import (MAX_ROAD_LENGTH, OBSTACLE_SHAPES, Box, Obstacle, Road, inclined_line,
                        parabolic_line, read_track_csv, straight_line, waypoint_line)

INF = math.inf
INITIAL_FIELDS = ("x", "y", "psi", "vx", "vy", "r")  # the [initial] table, in the state's order
OPTIONAL = object()  # default of a field that is simply left out when absent
NAME_PATTERN = (r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}",  # a scenario name: also its run folder's
                "letters, digits, '_', '.' and '-', at most 64 characters, not starting with '.' or '-'")
MAX_FILE_BYTES = 1 << 20  # a scenario file; tracks: lkfmu.road.MAX_TRACK_BYTES
MAX_OBSTACLES = 64
MAX_GATES = 64  # evaluation.gates: each is judged against every step of the run
# Bounds on a run's work, so that its cost is bounded (checked in `_check_work`):
MIN_DT_MAX = 1e-3  # s: the longest sample t_end / n_divisions may not be shorter
MAX_SAMPLES = 1_000_000  # samples at the shortest dt: n_divisions / dt_min_fraction
MAX_PLANT_STEPS = 10_000_000  # t_end / simulation.step
MAX_PREDICT_SUBSTEPS = 1000  # RK4 steps per prediction: dt_max / predict_step

_ECHO = reprlib.Repr()
_ECHO.maxlevel, _ECHO.maxlist, _ECHO.maxdict, _ECHO.maxstring, _ECHO.maxother = 2, 6, 4, 40, 40
_ECHO.maxlong = 24


def echo(value) -> str:
    """A value as messages show it: a repr cut to some 60 characters, however large or deep."""
    return _ECHO.repr(value)


@dataclass(frozen=True)
class Field:
    """One scenario field: its type, allowed range or choices, and default (None: required).

    A list field has `items`: the names of its elements (each checked against `low`/`high`);
    the FMUs expose those elements as parameters of their own; a list without `items` holds at
    most `high` entries. A string field has at most `max_length` characters, no NUL, and
    matches `pattern` (a regular expression and its description) where one is given.
    """

    kind: type
    low: float = -INF
    high: float = INF
    default: Any = None
    choices: tuple = ()
    doc: str = ""
    items: tuple = ()
    max_length: int = 4096
    pattern: tuple = ()  # (regular expression, what it allows in words)

    def describe(self) -> str:
        if self.choices:
            return f"one of {list(self.choices)}"
        if self.pattern:
            return self.pattern[1]
        if self.kind is str:
            return f"a string of at most {self.max_length} characters"
        if self.kind is list and not self.items:
            return f"a list of at most {self.high:g} items"
        name = {float: "a number", int: "an integer", bool: "true or false",
                dict: "a table"}.get(self.kind, str(self.kind))
        if self.items:
            name = f"a list of {len(self.items)} numbers"
        if self.low > -INF or self.high < INF:
            return f"{name} in [{self.low}, {self.high}]"
        return name


def _number(low=-INF, high=INF, default=None, doc=""):
    return Field(float, low, high, default, doc=doc)


def _pair(low, high, default, doc, names):
    return Field(list, low, high, default, doc=doc, items=names)


STATION = MAX_ROAD_LENGTH  # m: stations (obstacles, boxes) lie on the road, at most road.length (checked)

MIN_BOX_SIDE = 0.01  # m: a box thinner than this has no usable edges (risk and the MPC divide by them)
BOX = {
    "station": _number(-STATION, STATION, doc="position of the box centre along the road [m]"),
    "offset": _number(-50, 50, doc="lateral offset of the box centre from the centre line, left + [m]"),
    "length": _number(MIN_BOX_SIDE, 1000, doc="box length along the road [m]"),
    "width": _number(MIN_BOX_SIDE, 100, doc="box width across the road [m]"),
}

OBSTACLE = {
    "name": Field(str, default="obstacle", doc="name used in messages"),
    "x0": _number(-STATION, STATION, doc="start of the detour (station, on the road) [m]"),
    "xe": _number(-STATION, STATION, doc="end of the detour (station, on the road, > x0) [m]"),
    "epsilon": _number(-50, 50, doc="detour amplitude, + to the left [m] (eq. 15)"),
    "shape": Field(str, default="smooth", choices=OBSTACLE_SHAPES,
                   doc="smooth: C1 Hermite detour; rough: linear (C0)"),
    "box": Field(dict, default=OPTIONAL,
                 doc="the obstacle's footprint; default: the paper's box, xe - x0 long and "
                     "|epsilon| deep, at the lane edge opposite the detour"),
}

VEHICLE_RANGES = {  # physical ranges of a road car, so that the model stays meaningful
    "m": (100, 1e5), "jz": (10, 1e6), "lf": (0.1, 10), "lr": (0.1, 10), "wt": (0.3, 5),
    "mu": (0.05, 1), "c_alpha": (1e3, 1e7), "fz_front": (100, 1e6), "fz_rear": (100, 1e6),
    "front_overhang": (0, 5), "rear_overhang": (0, 5),
}

SENSOR_NOISE = {"x": 10.0, "y": 10.0, "psi": 1.0, "vx": 10.0, "vy": 10.0, "r": 1.0}  # bounds of noise and bias

SCHEMA = {
    "name": Field(str, doc="scenario name (also the run folder's)", max_length=64, pattern=NAME_PATTERN),
    "description": Field(str, default="", doc="what the scenario is", max_length=10_000),
    "vehicle": {
        "parameters": Field(str, default="paper", choices=tuple(PARAMETER_SETS),
                            doc="parameter set: paper (Table 1 as printed) or static loads"),
        **{name: _number(*VEHICLE_RANGES[name], default=OPTIONAL, doc=f"{doc}; overrides the parameter set")
           for name, doc in VEHICLE_DOCS.items()},
    },
    "plant": {  # the simulated car where it differs from [vehicle], the controller's model (lkfmu/offnominal.py)
        **{name: _number(*VEHICLE_RANGES[name], default=OPTIONAL, doc=f"simulated car: {doc}; default [vehicle]'s")
           for name, doc in VEHICLE_DOCS.items()},
        "patch": Field(list, -STATION, STATION, default=OPTIONAL, items=("patch_start", "patch_end", "patch_mu"),
                       doc="road friction mu between two stations [m, m, -]"),
        "split": Field(list, -STATION, STATION, default=OPTIONAL, items=("split_station", "split_mu"),
                       doc="road friction mu from a station to the road's end [m, -]"),
    },
    "sensors": {  # what the controller sees of the state (lkfmu/offnominal.py)
        "seed": Field(int, 0, 2**63 - 1, default=0, doc="seed of the sensor noise [-]"),
        "delay": _number(0, 1, default=0.0, doc="dead time added to every state's [s]"),
        **{name: {"noise": _number(0, SENSOR_NOISE[name], default=0.0,
                                   doc=f"standard deviation of {name}'s noise [{unit}]"),
                  "bias": _number(-SENSOR_NOISE[name], SENSOR_NOISE[name], default=0.0, doc=f"bias of {name} [{unit}]"),
                  "delay": _number(0, 1, default=0.0, doc=f"dead time of {name} [s]"),
                  "rate": _number(0, 1e4, default=0.0, doc=f"sample rate of {name} [Hz]; 0: continuous")}
           for name, unit in zip(SENSED, STATE_UNITS)},
    },
    "actuators": {  # the car's actuators behind the command it gets (lkfmu/offnominal.py)
        "steering_lag": _number(0, 5, default=0.0, doc="time constant of the steering's first-order lag [s]"),
        "steering_dead_time": _number(0, 1, default=0.0, doc="dead time of the steering [s]"),
        "braking_lag": _number(0, 5, default=0.0, doc="time constant of the braking ratio's first-order lag [s]"),
    },
    "road": {
        "type": Field(str, choices=("straight", "inclined", "parabolic", "track"), doc="centre line"),
        "k": _number(-1, 1, default=0.0, doc="parabola coefficient of y = k x^2 + m [1/m] (eq. 14)"),
        "a": _number(-10, 10, default=0.0, doc="slope of the inclined road y = a x + m [-]"),
        "m": _number(-1e4, 1e4, default=0.0, doc="lateral offset of the road [m]"),
        "length": _number(1, MAX_ROAD_LENGTH, default=100.0, doc="road length [m] (Table 2)"),
        "lane_width": _number(0.5, 50, default=3.5, doc="lane width [m]"),
        "track": Field(str, default="", doc="CSV of X,Y waypoints [m], relative to the scenario file"),
    },
    "obstacles": Field(list, 0, MAX_OBSTACLES, default=[], doc="obstacles"),
    "initial": {
        "x": _number(-1e5, 1e5, default=0.01, doc="initial X of the CoG [m]"),
        "y": _number(-1e5, 1e5, default=0.0, doc="initial Y of the CoG [m]"),
        "psi": _number(-math.pi, math.pi, default=0.0, doc="initial yaw angle [rad]"),
        "vx": _number(0.1, 100, doc="initial longitudinal velocity [m/s] (> 0, Assumption 4)"),
        "vy": _number(-50, 50, default=0.0, doc="initial lateral velocity [m/s]"),
        "r": _number(-10, 10, default=0.0, doc="initial yaw rate [rad/s]"),
    },
    "controller": {
        "kind": Field(str, default="paper", choices=tuple(CONTROLLER_KINDS),
                      doc="which controller: paper (Algorithm 1) or mpc (nonlinear MPC, settings in [mpc])"),
        "n_divisions": Field(int, 1, 1_000_000, default=50,
                             doc="N_d: dt_max = t_end / N_d (Algorithm 1; default Table 4's) [-]"),
        "vmax": _number(0.01, 100, doc="target speed vmax [m/s]"),
        "weights": _pair(0, 1e6, [0.75, 0.45, 0.1, 0.1], "penalty weight [-] (eq. 25; default Table 4's)",
                         ("p1", "p2", "p3", "p4")),
        "slip_limit_deg": _number(0.1, 30, default=4.0, doc="xi_t of the slip barrier [deg]"),
        "kappa": _number(1e-3, 1e5, default=100.0, doc="slip barrier sharpness kappa [1/rad]"),
        "lambda": _number(0, 10, default=2.0, doc="slip barrier level lambda [-] (eq. 24)"),
        "delta_bounds": _pair(-0.5, 0.5, [-0.06, 0.06], "steering bound [rad] (Table 2)",
                              ("delta_min", "delta_max")),
        "beta_bounds": _pair(-0.999, 0.999, [-0.99, 0.99], "braking ratio bound [-] (Sec. II-C)",
                             ("beta_min", "beta_max")),
        "dt_min_fraction": _number(0.001, 1, default=0.05, doc="dt_min / dt_max [-] (Algorithm 1)"),
        "predict_step": _number(1e-4, 1, default=0.01, doc="largest RK4 step of the prediction [s]"),
        "solver": Field(str, default="lm", choices=SOLVERS, doc="lm (default) or lbfgsb (reference)"),
        "max_iterations": Field(int, 1, 10_000, default=30, doc="solver iterations per sample [-]"),
    },
    "mpc": {name: Field(kind, low, high, default, doc=doc)
            for name, (kind, low, high, default, doc) in MPC_FIELDS.items()},
    "simulation": {
        "t_end": _number(0.01, 3600, doc="simulated time t_end [s]"),
        "step": _number(1e-5, 0.1, default=0.001, doc="largest plant integration step [s]"),
    },
    "evaluation": {
        "slip_limit": _number(0, math.pi / 2, default=2 / math.pi,
                              doc="slip range counted a Success [rad] (eq. 10, Table 2)"),
        "paper_success": Field(bool, default=False, doc="the paper reports this scenario a Success"),
        "criterion": Field(str, default="lane", choices=CRITERIA,
                           doc="the pass criterion: lane (footprint within the lane + lane_tolerance), "
                               "iso3888 (footprint inside every gate), ncap_lss (footprint at most "
                               "0.3 m beyond the lane marking); always: run completed, no box touched, "
                               "commands within bounds"),
        "lane_tolerance": _number(0, 10, default=0.0,
                                  doc="criterion lane: footprint allowed beyond the lane edge [m]"),
        "gates": Field(list, high=MAX_GATES, default=OPTIONAL,
                       doc="criterion iso3888: gates [x_start, x_end, y, width] in ground coordinates "
                           "[m], at least one, each driven through; default: ISO 3888-1's for the "
                           "vehicle width w_t, from gate_start"),
        "gate_start": _number(-1e5, 1e5, default=0.0, doc="criterion iso3888: X of gate 1's entry [m]"),
        "max_deviation": _number(0, 100, default=OPTIONAL, doc="largest deviation from the ideal line [m]"),
        "settling_time": _number(0, 3600, default=OPTIONAL,
                                 doc="from this time on the deviation stays within settled_deviation [s]"),
        "settled_deviation": _number(0, 100, default=0.05, doc="deviation bound after settling_time [m]"),
        "max_lateral_acceleration": _number(0, 100, default=OPTIONAL, doc="comfort bound [m/s^2]"),
        "max_lateral_jerk": _number(0, 1e4, default=OPTIONAL, doc="comfort bound (over 0.1 s) [m/s^3]"),
        "max_steering_rate": _number(0, 1e4, default=OPTIONAL, doc="commanded steering rate bound [rad/s]"),
    },
    "risk": {
        "tlc_warning": _number(0, 100, default=1.0, doc="lane-departure warning below this TLC [s]"),
        "ttc_warning": _number(0, 100, default=2.0, doc="collision warning below this TTC [s]"),
    },
}


@dataclass(frozen=True)
class Scenario:
    """A validated scenario, ready to simulate."""

    name: str
    description: str
    source: str
    vehicle: VehicleParams
    road: Road
    initial_state: np.ndarray
    kind: str  # the controller kind (lkfmu.control.CONTROLLER_KINDS)
    controller: ControllerConfig  # Algorithm 1's settings; bounds and cost shared by all kinds
    t_end: float
    step: float
    slip_limit: float
    paper_success: bool
    tlc_warning: float
    ttc_warning: float
    data: dict  # the validated file contents with defaults filled, for records and FMU parameters
    mpc: MpcConfig  # the MPC's settings ([mpc] and the shared [controller] fields)


def check_value(where: str, path: str, spec: Field, value):
    """`value` converted to the field's type, or a ScenarioError naming `where` and `path`."""
    def wrong(problem=None):
        return ScenarioError(f"{where}: {path}: {problem or 'expected'} {spec.describe()}, got {echo(value)}")

    if spec.items:
        if not (isinstance(value, list) and len(value) == len(spec.items)):
            raise wrong()
        item = _number(spec.low, spec.high)
        return [check_value(where, f"{path}[{i}]", item, v) for i, v in enumerate(value)]
    if spec.kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise wrong()
        if isinstance(value, int) and not -1e300 < value < 1e300:  # beyond any float's range
            raise wrong("out of range, expected")
        value = float(value)
        if not math.isfinite(value) or not spec.low <= value <= spec.high:
            raise ScenarioError(f"{where}: {path}: {value} is out of range, expected {spec.describe()}")
        return value
    if spec.kind is int:
        if isinstance(value, bool) or not isinstance(value, int) or not spec.low <= value <= spec.high:
            raise wrong()
        return value
    if not isinstance(value, spec.kind):
        raise wrong()
    if spec.kind is list and len(value) > spec.high:
        raise wrong(f"{len(value)} items, expected")
    if spec.kind is str:
        if len(value) > spec.max_length or "\0" in value:
            raise wrong(f"{len(value)} characters{' with a NUL' if chr(0) in value else ''}, expected")
        if spec.pattern and not re.fullmatch(spec.pattern[0], value):
            raise wrong()
    if spec.choices and value not in spec.choices:
        raise ScenarioError(f"{where}: {path}: {echo(value)} is not {spec.describe()}")
    return value


def _key_list(schema: dict, width: int = 90) -> str:
    """A table's keys for a message, cut to about `width` characters (the SCHEMA has them all)."""
    shown, length = [], 0
    for key in schema:
        if shown and length + len(key) > width:
            return f"{', '.join(shown)}, ... ({len(schema)} keys, see lkfmu/scenario.py SCHEMA)"
        shown.append(key)
        length += len(key) + 2
    return ", ".join(shown)


def _validate_table(where: str, prefix: str, schema: dict, table) -> dict:
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}: [{prefix}] must be a table, got {echo(table)}")
    unknown = sorted(set(table) - set(schema))
    if unknown:
        close = difflib.get_close_matches(str(unknown[0]), list(schema), n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ScenarioError(f"{where}: {prefix + '.' if prefix else ''}{echo(unknown[0])[1:-1]}: unknown key "
                            f"({hint}allowed: {_key_list(schema)})")
    out = {}
    for key, spec in schema.items():
        path = f"{prefix}.{key}" if prefix else key
        if isinstance(spec, dict):
            out[key] = _validate_table(where, path, spec, table.get(key, {}))
        elif key in table:
            out[key] = check_value(where, path, spec, table[key])
        elif spec.default is None:
            raise ScenarioError(f"{where}: {path}: missing (expected {spec.describe()})")
        elif spec.default is not OPTIONAL:
            out[key] = spec.default
    return out


def paper_obstacle_box(x0: float, xe: float, epsilon: float, lane_width: float) -> dict:
    """The paper's obstacle (Sec. II-B): xe - x0 long, |epsilon| deep, standing on the lane edge
    on the side opposite the detour, in road coordinates."""
    depth = abs(epsilon)
    return {"station": 0.5 * (x0 + xe), "offset": -math.copysign(lane_width / 2 - depth / 2, epsilon),
            "length": xe - x0, "width": depth}


def _build_road(where: str, base: Path | None, road: dict, obstacles: list) -> Road:
    kind = road["type"]
    if kind == "track":
        if not road["track"]:
            raise ScenarioError(f"{where}: road.track: a track road needs a CSV file of X,Y waypoints")
        track = Path(road["track"])
        if not track.is_absolute() and base is not None:
            track = base / track
        try:
            centre = waypoint_line(read_track_csv(track))
            if centre.end > MAX_ROAD_LENGTH:
                raise RoadError(f"{centre.end:.6g} m long, at most {MAX_ROAD_LENGTH:.0f} m")
        except RoadError as error:  # the track's own fault: named first
            text = str(error) if str(error).startswith(str(track)) else f"{track}: {error}"
            raise ScenarioError(f"{text} (road.track of {where})") from error
    elif kind == "straight":
        centre = straight_line(road["m"], road["length"])
    elif kind == "inclined":
        centre = inclined_line(road["a"], road["m"], road["length"])
    else:
        centre = parabolic_line(road["k"], road["m"], road["length"])
    on_road = f"on the road: in [{centre.start}, {centre.end:.6g}]"
    built = []
    for index, spec in enumerate(obstacles):
        path = f"obstacles[{index}]"
        for key in ("x0", "xe"):
            if not centre.start <= spec[key] <= centre.end:
                raise ScenarioError(f"{where}: {path}.{key}: {spec[key]} is not {on_road} (road.length)")
        if not spec["xe"] > spec["x0"]:
            raise ScenarioError(f"{where}: {path}.xe: {spec['xe']} must be above x0 = {spec['x0']}")
        if "box" in spec:
            box = spec["box"]
            if not centre.start <= box["station"] <= centre.end:
                raise ScenarioError(f"{where}: {path}.box.station: {box['station']} is not {on_road}")
        elif spec["epsilon"] != 0:
            box = paper_obstacle_box(spec["x0"], spec["xe"], spec["epsilon"], road["lane_width"])
            for key, side, what in (("xe", "length", "xe - x0"), ("epsilon", "width", "|epsilon|")):
                if box[side] < MIN_BOX_SIDE:
                    raise ScenarioError(f"{where}: {path}.{key}: the paper's box is {what} = {box[side]:.3g} m "
                                        f"{'long' if side == 'length' else 'deep'}, below {MIN_BOX_SIDE} m; "
                                        "give a larger one or an explicit box")
        else:
            raise ScenarioError(f"{where}: {path}.box: an obstacle with epsilon = 0 needs an explicit box")
        x, y = centre.position(box["station"])[0]
        heading = centre.heading(box["station"])
        centre_x = x - math.sin(heading) * box["offset"]
        centre_y = y + math.cos(heading) * box["offset"]
        try:
            built.append(Obstacle(spec["x0"], spec["xe"], spec["epsilon"],
                                  Box(centre_x, centre_y, box["length"], box["width"], heading),
                                  spec["shape"], spec["name"]))
        except LkfmuError as error:
            raise ScenarioError(f"{where}: {path}: {error}") from error
    return Road(centre, road["lane_width"], tuple(built))


def _check_work(where: str, ctl: dict, sim: dict) -> None:
    """Bound the work a run takes (samples, RK4 steps of plant and prediction), naming the field."""
    t_end, dt_max = sim["t_end"], sim["t_end"] / ctl["n_divisions"]
    if dt_max < MIN_DT_MAX:
        raise ScenarioError(
            f"{where}: controller.n_divisions: dt_max = t_end / n_divisions = {dt_max:.3g} s, must be >= "
            f"{MIN_DT_MAX} s: n_divisions at most {math.floor(t_end / MIN_DT_MAX)} for t_end = {t_end} s")
    samples = ctl["n_divisions"] / ctl["dt_min_fraction"]
    if samples > MAX_SAMPLES:
        raise ScenarioError(
            f"{where}: controller.n_divisions: up to n_divisions / dt_min_fraction = {samples:.3g} samples, "
            f"at most {MAX_SAMPLES:.0e} allowed")
    steps = t_end / sim["step"]
    if steps > MAX_PLANT_STEPS:
        raise ScenarioError(f"{where}: simulation.step: t_end / step = {steps:.3g} plant steps, at most "
                            f"{MAX_PLANT_STEPS:.0e}: step at least {t_end / MAX_PLANT_STEPS:.3g} s")
    substeps = dt_max / ctl["predict_step"]
    if substeps > MAX_PREDICT_SUBSTEPS:
        raise ScenarioError(
            f"{where}: controller.predict_step: dt_max / predict_step = {substeps:.3g} RK4 steps per "
            f"prediction, at most {MAX_PREDICT_SUBSTEPS}: predict_step at least "
            f"{dt_max / MAX_PREDICT_SUBSTEPS:.3g} s (or more n_divisions)")


def _check_friction(where: str, plant: dict) -> None:
    """The friction zones' mu in (0, 1] and a patch's end above its start."""
    for key, mu in (("patch", 2), ("split", 1)):
        if key in plant and not 0 < plant[key][mu] <= 1:
            raise ScenarioError(f"{where}: plant.{key}[{mu}]: mu {plant[key][mu]} is out of range, expected (0, 1]")
    if "patch" in plant and not plant["patch"][1] > plant["patch"][0]:
        raise ScenarioError(f"{where}: plant.patch: end {plant['patch'][1]} must be above start {plant['patch'][0]}")


def _check_gates(where: str, evaluation: dict) -> None:
    """The scenario's own gates, if it gives any: at least one, each [x_start, x_end, y, width]
    (lkfmu.protocols.check_gates); an empty list would leave the verdict nothing to judge."""
    if "gates" not in evaluation:
        return
    if not evaluation["gates"]:
        raise ScenarioError(f"{where}: evaluation.gates: needs at least one gate [x_start, x_end, y, width] (m), "
                            "got []; leave the key out for ISO 3888-1's gates from gate_start")
    check_gates(where, evaluation["gates"])


def scenario_from_data(raw: dict, where: str = "<scenario>", base: Path | None = None) -> Scenario:
    """Validate a scenario given as data (a parsed TOML file); `base` resolves track paths."""
    data = _validate_table(where, "", SCHEMA, raw)
    data["obstacles"] = [_validate_table(where, f"obstacles[{i}]", OBSTACLE, o)
                         for i, o in enumerate(data["obstacles"])]
    for index, obstacle in enumerate(data["obstacles"]):
        if "box" in obstacle:
            obstacle["box"] = _validate_table(where, f"obstacles[{index}].box", BOX, obstacle["box"])
    ctl = data["controller"]
    for path in ("delta_bounds", "beta_bounds"):
        lo, hi = ctl[path]
        if not lo < hi:
            raise ScenarioError(f"{where}: controller.{path}: lower bound must be below upper, got {[lo, hi]}")
    _check_work(where, ctl, data["simulation"])

    _check_gates(where, data["evaluation"])
    vehicle_table = data["vehicle"]
    params = PARAMETER_SETS[vehicle_table["parameters"]]()._asdict()
    params.update({k: v for k, v in vehicle_table.items() if k != "parameters"})
    data["vehicle"] = {"parameters": vehicle_table["parameters"], **params}
    _check_friction(where, data["plant"])
    data["plant"] = {**params, **data["plant"]}  # the simulated car: [vehicle] where [plant] is silent
    sim = data["simulation"]
    try:
        vehicle = vehicle_parameters(**params)
        vehicle_parameters(**plant_vehicle(data)._asdict())
        road = _build_road(where, base, data["road"], data["obstacles"])
        cost = cost_params(*ctl["weights"], vmax=ctl["vmax"],
                           slip_limit=math.radians(ctl["slip_limit_deg"]), kappa=ctl["kappa"],
                           lam=ctl["lambda"])
        controller = ControllerConfig(
            vehicle=vehicle, cost=cost, dt_max=sim["t_end"] / ctl["n_divisions"],
            delta_bounds=tuple(ctl["delta_bounds"]), beta_bounds=tuple(ctl["beta_bounds"]),
            dt_min_fraction=ctl["dt_min_fraction"], predict_step=ctl["predict_step"],
            solver=ctl["solver"], max_iterations=ctl["max_iterations"])
        mpc = MpcConfig(vehicle=vehicle, vmax=ctl["vmax"], slip_limit=cost.slip_limit,
                        delta_bounds=controller.delta_bounds, beta_bounds=controller.beta_bounds,
                        **data["mpc"])
    except ScenarioError:
        raise
    except (LkfmuError, ValueError) as error:
        raise ScenarioError(f"{where}: {error}") from error
    init = data["initial"]
    return Scenario(
        name=data["name"], description=data["description"], source=where, vehicle=vehicle,
        road=road, initial_state=np.array([init[k] for k in INITIAL_FIELDS]),
        kind=ctl["kind"], controller=controller, t_end=sim["t_end"], step=sim["step"],
        slip_limit=data["evaluation"]["slip_limit"], paper_success=data["evaluation"]["paper_success"],
        tlc_warning=data["risk"]["tlc_warning"], ttc_warning=data["risk"]["ttc_warning"], data=data,
        mpc=mpc)


def scenario_tables(text: str, where: str = "<scenario>") -> dict:
    """The tables of scenario TOML text, not yet validated (ScenarioError: not TOML here)."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        text = str(error) if len(str(error)) <= 160 else f"{str(error)[:80]} ... {str(error)[-60:]}"
        raise ScenarioError(f"{where}: not valid TOML: {text}") from error
    except RecursionError:
        raise ScenarioError(f"{where}: not valid here: arrays or tables nested too deeply") from None


def parse_scenario(text: str, where: str = "<scenario>", base: Path | None = None) -> Scenario:
    """Validate scenario TOML text; `base` resolves relative track paths."""
    return scenario_from_data(scenario_tables(text, where), where, base)


def load_scenario_tables(path) -> dict:
    """The tables of a scenario file, read within the file limits, not yet validated."""
    path = Path(path)
    return scenario_tables(read_text_file(path, MAX_FILE_BYTES, ScenarioError), str(path))


def load_scenario(path) -> Scenario:
    """Load and validate a scenario file."""
    path = Path(path)
    return scenario_from_data(load_scenario_tables(path), str(path), path.parent)


SHIPPED_DIR = Path(__file__).resolve().parent / "scenarios"  # this copy's (an FMU carries its own)


def shipped_scenarios(folder: Path = SHIPPED_DIR) -> dict[str, Path]:
    """Name -> path of the scenarios shipped in `folder` (the package's), sorted by name."""
    return {path.stem: path for path in sorted(Path(folder).glob("*.toml"))}


def resolve_scenario_path(name_or_path: str, shipped_folder: Path = SHIPPED_DIR) -> Path:
    """The file of a shipped scenario (in `shipped_folder`) by name, or the given scenario file."""
    shipped = shipped_scenarios(shipped_folder)
    if name_or_path in shipped:
        return shipped[name_or_path]
    path = Path(name_or_path)
    try:
        if path.suffix == ".toml" or path.exists():
            return path
    except (OSError, ValueError):  # a name too long for a path, or with a NUL
        pass
    raise ScenarioError(f"no shipped scenario named {echo(name_or_path)} and no such file "
                        f"(shipped: {', '.join(shipped)})")


def resolve_scenario(name_or_path: str) -> Scenario:
    """A shipped scenario by name, or a scenario file by path."""
    return load_scenario(resolve_scenario_path(name_or_path))
