"""Scenarios: TOML data files, validated field by field into the library's objects.

A scenario names the vehicle parameter set, the road and its obstacles, the initial state,
the controller's settings (Tables 2-4) and the simulated time. Every error names the file, the
field and what is allowed. Shipped scenarios live in `lkfmu/scenarios/`; `SCHEMA` below is
the reference for the format.
"""

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from lkfmu.control import CONTROLLER_KINDS
from lkfmu.control.mpc.config import MPC_FIELDS, MpcConfig
from lkfmu.control.paper import SOLVERS, ControllerConfig
from lkfmu.cost import cost_params
from lkfmu.errors import LkfmuError, ScenarioError
from lkfmu.params import PARAMETER_SETS, VEHICLE_DOCS, VehicleParams, vehicle_parameters
from lkfmu.road import (OBSTACLE_SHAPES, Box, Obstacle, Road, inclined_line, parabolic_line,
                        read_track_csv, straight_line, waypoint_line)

INF = math.inf
OPTIONAL = object()  # default of a field that is simply left out when absent


@dataclass(frozen=True)
class Field:
    """One scenario field: its type, allowed range or choices, and default (None: required).

    A list field has `items`: the names of its elements (each checked against `low`/`high`);
    the FMUs expose those elements as parameters of their own.
    """

    kind: type
    low: float = -INF
    high: float = INF
    default: Any = None
    choices: tuple = ()
    doc: str = ""
    items: tuple = ()

    def describe(self) -> str:
        if self.choices:
            return f"one of {list(self.choices)}"
        name = {float: "a number", int: "an integer", str: "a string", bool: "true or false",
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


BOX = {
    "station": _number(doc="position of the box centre along the road [m]"),
    "offset": _number(-50, 50, doc="lateral offset of the box centre from the centre line, left + [m]"),
    "length": _number(0.01, 1000, doc="box length along the road [m]"),
    "width": _number(0.01, 100, doc="box width across the road [m]"),
}

OBSTACLE = {
    "name": Field(str, default="obstacle", doc="name used in messages"),
    "x0": _number(doc="start of the detour (station) [m]"),
    "xe": _number(doc="end of the detour (station) [m]"),
    "epsilon": _number(-50, 50, doc="detour amplitude, + to the left [m] (eq. 15)"),
    "shape": Field(str, default="smooth", choices=OBSTACLE_SHAPES,
                   doc="smooth: C1 Hermite detour; rough: linear (C0)"),
    "box": Field(dict, default=OPTIONAL,
                 doc="the obstacle's footprint; default: the paper's box, xe - x0 long and "
                     "|epsilon| deep, at the lane edge opposite the detour"),
}

SCHEMA = {
    "name": Field(str, doc="scenario name"),
    "description": Field(str, default="", doc="what the scenario is"),
    "vehicle": {
        "parameters": Field(str, default="paper", choices=tuple(PARAMETER_SETS),
                            doc="parameter set: paper (Table 1 as printed) or static loads"),
        **{name: _number(0, 1e7, default=OPTIONAL, doc=f"{doc}; overrides the parameter set")
           for name, doc in VEHICLE_DOCS.items()},
    },
    "road": {
        "type": Field(str, choices=("straight", "inclined", "parabolic", "track"), doc="centre line"),
        "k": _number(-1, 1, default=0.0, doc="parabola coefficient of y = k x^2 + m [1/m] (eq. 14)"),
        "a": _number(-10, 10, default=0.0, doc="slope of the inclined road y = a x + m [-]"),
        "m": _number(-1e4, 1e4, default=0.0, doc="lateral offset of the road [m]"),
        "length": _number(1, 1e5, default=100.0, doc="road length [m] (Table 2)"),
        "lane_width": _number(0.5, 50, default=3.5, doc="lane width [m]"),
        "track": Field(str, default="", doc="CSV of X,Y waypoints [m], relative to the scenario file"),
    },
    "obstacles": Field(list, default=[], doc="obstacles"),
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
    if spec.items:
        if not (isinstance(value, list) and len(value) == len(spec.items)):
            raise ScenarioError(f"{where}: {path}: expected {spec.describe()}, got {value!r}")
        item = _number(spec.low, spec.high)
        return [check_value(where, f"{path}[{i}]", item, v) for i, v in enumerate(value)]
    if spec.kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ScenarioError(f"{where}: {path}: expected {spec.describe()}, got {value!r}")
        value = float(value)
        if not math.isfinite(value) or not spec.low <= value <= spec.high:
            raise ScenarioError(f"{where}: {path}: {value} is out of range, expected {spec.describe()}")
        return value
    if spec.kind is int:
        if isinstance(value, bool) or not isinstance(value, int) or not spec.low <= value <= spec.high:
            raise ScenarioError(f"{where}: {path}: expected {spec.describe()}, got {value!r}")
        return value
    if not isinstance(value, spec.kind):
        raise ScenarioError(f"{where}: {path}: expected {spec.describe()}, got {value!r}")
    if spec.choices and value not in spec.choices:
        raise ScenarioError(f"{where}: {path}: {value!r} is not {spec.describe()}")
    return value


def _validate_table(where: str, prefix: str, schema: dict, table) -> dict:
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}: [{prefix}] must be a table, got {table!r}")
    unknown = sorted(set(table) - set(schema))
    if unknown:
        raise ScenarioError(f"{where}: {prefix + '.' if prefix else ''}{unknown[0]}: unknown key "
                            f"(allowed: {', '.join(schema)})")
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
        centre = waypoint_line(read_track_csv(track))
    elif kind == "straight":
        centre = straight_line(road["m"], road["length"])
    elif kind == "inclined":
        centre = inclined_line(road["a"], road["m"], road["length"])
    else:
        centre = parabolic_line(road["k"], road["m"], road["length"])
    built = []
    for index, spec in enumerate(obstacles):
        path = f"obstacles[{index}]"
        if "box" in spec:
            box = spec["box"]
        elif spec["epsilon"] != 0:
            box = paper_obstacle_box(spec["x0"], spec["xe"], spec["epsilon"], road["lane_width"])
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

    vehicle_table = data["vehicle"]
    params = PARAMETER_SETS[vehicle_table["parameters"]]()._asdict()
    params.update({k: v for k, v in vehicle_table.items() if k != "parameters"})
    data["vehicle"] = {"parameters": vehicle_table["parameters"], **params}
    sim = data["simulation"]
    try:
        vehicle = vehicle_parameters(**params)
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
        road=road, initial_state=np.array([init[k] for k in ("x", "y", "psi", "vx", "vy", "r")]),
        kind=ctl["kind"], controller=controller, t_end=sim["t_end"], step=sim["step"],
        slip_limit=data["evaluation"]["slip_limit"], paper_success=data["evaluation"]["paper_success"],
        tlc_warning=data["risk"]["tlc_warning"], ttc_warning=data["risk"]["ttc_warning"], data=data,
        mpc=mpc)


def parse_scenario(text: str, where: str = "<scenario>", base: Path | None = None) -> Scenario:
    """Validate scenario TOML text; `base` resolves relative track paths."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(f"{where}: not valid TOML: {error}") from error
    return scenario_from_data(raw, where, base)


def load_scenario(path) -> Scenario:
    """Load and validate a scenario file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise ScenarioError(f"{path}: cannot read: {error.strerror}") from error
    return parse_scenario(text, str(path), path.parent)


def shipped_scenarios() -> dict[str, Path]:
    """Name -> path of the scenarios shipped with the package, sorted by name."""
    folder = resources.files("lkfmu") / "scenarios"
    return {Path(str(p)).stem: Path(str(p)) for p in sorted(folder.iterdir(), key=lambda p: p.name)
            if p.name.endswith(".toml")}


def resolve_scenario_path(name_or_path: str) -> Path:
    """The file of a shipped scenario by name, or the given scenario file."""
    shipped = shipped_scenarios()
    if name_or_path in shipped:
        return shipped[name_or_path]
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        return path
    raise ScenarioError(f"no shipped scenario named {name_or_path!r} and no such file "
                        f"(shipped: {', '.join(shipped)})")


def resolve_scenario(name_or_path: str) -> Scenario:
    """A shipped scenario by name, or a scenario file by path."""
    return load_scenario(resolve_scenario_path(name_or_path))
