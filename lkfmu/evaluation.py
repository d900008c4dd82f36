"""Evaluation of a run: the paper's evaluation tables (Tables 5-6), an engineering verdict, metrics.

The paper's table has five rows, each "Success" or not:
- Vehicle Motion: the run completed, the CoG stayed within the lane margins (the paper plots
  the CoG path against them) and the footprint never touched an obstacle box;
- Steering Angle and Braking Ratio: the range used lies within the controller's bounds;
- Front and Rear Slip Angle: the range lies within +/- the scenario's slip limit (eq. 10 and
  Table 2: 2/pi rad by default).
Its own flag is `paper_table_success`. The engineering verdict (`success`) judges what a test
engineer would: the run completed, the scenario's pass criterion (`evaluation.criterion`: the
footprint within the lane, driven through every ISO 3888-1 gate inside its cone lines, or at
most 0.3 m beyond the marking for Euro NCAP LSS), every obstacle box clear of the footprint, the
commands within their bounds, and the thresholds the scenario states (deviation, settling,
comfort). Beside it: the deviation, the largest lane exceedance, the clearance to each box,
comfort figures and whether physics allows the path at all (`lkfmu.protocols.feasibility`),
which a run cannot beat.
"""

import json
import math

import numpy as np

from lkfmu.control.base import BRAKING_TO_STOP, STATUS_NAMES
from lkfmu.geometry import vehicle_footprint
from lkfmu.offnominal import tested_under
from lkfmu.passage import collision_unavoidable, lane_allowance
from lkfmu.protocols import check_gates, feasibility, iso3888_gates
from lkfmu.simulation import COMPLETED, STOPPED, RunResult


COMFORT_WINDOW = 0.1  # s: jerk is the change of lateral acceleration over this window
BOUND_SLACK = 1e-12  # a command this close beyond its bound is within it (float noise)
INHERITED_TOLERANCE = 1e-9  # m: a lane exceedance that grows by less than this does not grow
STEP_NAMES = ("time", "X", "Y", "psi", "vx", "vy", "r", "speed", "delta", "beta", "alpha_front",
              "alpha_rear", "lateral_deviation", "heading_error", "tlc", "ttc", "obstacle_clearance",
              "lane_clearance", "cog_offset", "lane_departure_warning")
SAMPLE_NAMES = ("time", "delta", "beta", "dt", "solve_time", "status")
PAPER_TESTS = ("Vehicle Motion", "Steering Angle", "Braking Ratio", "Front Slip Angle", "Rear Slip Angle")


def _range(values: np.ndarray) -> list[float]:
    return [float(values.min()), float(values.max())] if len(values) else [math.nan, math.nan]


def _time_rms(time: np.ndarray, values: np.ndarray) -> float:
    """RMS over time (trapezoidal), so that uneven steps weigh by their length."""
    span = time[-1] - time[0]
    return float(np.sqrt(np.trapezoid(values**2, time) / span)) if span > 0 else float(abs(values[-1]))


def _finite_or_none(value: float):
    return float(value) if math.isfinite(value) else None


def _trace_data(trace) -> tuple[dict, dict]:
    """The columns the evaluation reads: the one place it touches the trace."""
    if trace.n_steps < 2:  # cut short before the first step (a plant node's run has no samples)
        return {}, {}
    return ({name: trace.column(name, "steps") for name in STEP_NAMES},
            {name: trace.column(name, "samples") for name in SAMPLE_NAMES})


def footprint_corners(steps: dict, vehicle) -> np.ndarray:
    """The footprint's corners (n, 4, 2) at every step: the footprint of a car at the origin
    heading along X, rotated by psi about the CoG and moved to (X, Y)."""
    local = vehicle_footprint(0.0, 0.0, 0.0, vehicle).corners()
    c, s = np.cos(steps["psi"])[:, None], np.sin(steps["psi"])[:, None]
    return np.stack([steps["X"][:, None] + c * local[:, 0] - s * local[:, 1],
                     steps["Y"][:, None] + s * local[:, 0] + c * local[:, 1]], axis=-1)


def gate_exceedance(corners: np.ndarray, gate) -> float:
    """Largest distance [m] by which the footprint (corners (n, 4, 2)) crosses a cone line of
    the gate, over the part of it between the gate's X; negative: the smallest margin; -inf:
    never between them. The footprint's Y range over the strip is exact: its corners inside
    the strip and its edges' crossings of the strip's two ends."""
    x, y = corners[..., 0], corners[..., 1]
    candidates = [np.where((x >= gate.x_start) & (x <= gate.x_end), y, np.nan)]
    x_next, y_next = np.roll(x, -1, axis=1), np.roll(y, -1, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for bound in (gate.x_start, gate.x_end):
            t = (bound - x) / (x_next - x)
            candidates.append(np.where((t >= 0) & (t <= 1), y + t * (y_next - y), np.nan))
    ys = np.concatenate(candidates, axis=1)
    inside = ~np.all(np.isnan(ys), axis=1)
    if not inside.any():
        return -math.inf
    ys = ys[inside]
    return float(max(np.nanmax(ys) - gate.high, gate.low - np.nanmin(ys)))


def gate_shortfall(corners: np.ndarray, gate) -> str | None:
    """How the footprint (corners (n, 4, 2)) fell short of driving through the gate, or None
    where it did: it was between the gate's X at a step, and wholly beyond the gate's end (its
    rear past x_end) then or later, so that every part of it was judged."""
    rear, front = corners[..., 0].min(axis=1), corners[..., 0].max(axis=1)
    between = (front >= gate.x_start) & (rear <= gate.x_end)
    if not between.any():
        if front.max() < gate.x_start:
            return f"not reached, its entry at X = {gate.x_start:.3f} m"
        return f"never entered, between X = {gate.x_start:.3f} and {gate.x_end:.3f} m"
    if not np.any(rear[np.argmax(between):] >= gate.x_end):
        return f"not passed, its end at X = {gate.x_end:.3f} m"
    return None


def lateral_acceleration(steps: dict) -> np.ndarray:
    """a_y = vy' + vx r in the body frame [m/s^2] (vy' by central differences)."""
    return np.gradient(steps["vy"], steps["time"]) + steps["vx"] * steps["r"]


def peak_jerk(time: np.ndarray, ay: np.ndarray, window: float = COMFORT_WINDOW) -> float:
    """Largest change of lateral acceleration over `window`, per second [m/s^3]."""
    span = time[-1] - time[0]
    if span < window:
        return math.nan
    t = time[0] + np.arange(math.floor((span - window) / (window / 10) + 1e-9) + 1) * (window / 10)
    return float(np.abs(np.interp(t + window, time, ay) - np.interp(t, time, ay)).max() / window)


def scenario_gates(scenario) -> list:
    """The gates the scenario's criterion judges: its own, or ISO 3888-1's for the vehicle's
    width from `gate_start`; none unless the criterion is iso3888."""
    settings = scenario.data["evaluation"]
    if settings["criterion"] != "iso3888":
        return []
    if "gates" in settings:
        return check_gates(scenario.source, settings["gates"])
    return iso3888_gates(scenario.vehicle.wt, settings["gate_start"])


def _check(name: str, value, limit, success: bool) -> dict:
    return {"check": name, "value": value, "limit": limit, "success": bool(success)}


def command_bounds(steps: dict, config) -> dict:
    """The commands applied after t = 0 against the controller's bounds: steering and braking ->
    (range, bounds, within them to BOUND_SLACK). The one judgement both the paper table's Steering
    Angle and Braking Ratio rows and the verdict's steering and braking checks show."""
    judged = {}
    for name, column, (low, high) in (("steering", "delta", config.delta_bounds),
                                      ("braking", "beta", config.beta_bounds)):
        values = steps[column][1:]
        judged[name] = (_range(values), [low, high],
                        bool(np.all((values >= low - BOUND_SLACK) & (values <= high + BOUND_SLACK))))
    return judged


def lane_check(lane_clearance: np.ndarray, limit: float) -> dict:
    """The lane criterion: the footprint at most `limit` beyond the lane edge over the run. An
    exceedance the start state already had, and that only shrinks (never grows, ends smaller), is
    the scenario's, not the controller's: reported (value and note), not failed."""
    beyond = np.maximum(0.0, -lane_clearance)
    exceedance = float(beyond.max())
    check = _check("lane", exceedance, limit, exceedance <= limit)
    shrinking = np.all(np.diff(beyond) <= INHERITED_TOLERANCE) and beyond[-1] < beyond[0] - INHERITED_TOLERANCE
    if not check["success"] and shrinking:
        check.update(success=True, note=f"reported, not failed: the start state's footprint is {beyond[0]:.3f} m "
                                        f"beyond the edge and the run only brought it in")
    return check


def verdict(scenario, status: str, steps: dict, samples: dict, clearances: list[float]) -> dict:
    """The engineering verdict on a run (see the module's docstring) and the figures it rests on;
    `clearances`: the least to each obstacle box, as the trace's risk monitor found them."""
    settings = scenario.data["evaluation"]
    criterion = settings["criterion"]
    config = scenario.controller
    exceedance = float(max(0.0, -steps["lane_clearance"].min()))
    deviation = np.abs(steps["lateral_deviation"])
    ay = lateral_acceleration(steps)
    rates = np.abs(np.diff(samples["delta"])) / np.maximum(np.diff(samples["time"]), 1e-12)
    speed = max(float(scenario.initial_state[3]), config.cost.vmax)
    physics = feasibility(scenario.road.ideal_line, scenario.vehicle, max(map(abs, config.delta_bounds)), speed)
    # a deliberate stop (the controller braked for a box it could not pass) completes the run
    stopped = status == STOPPED and STATUS_NAMES[BRAKING_TO_STOP] in set(map(str, samples["status"]))
    checks = [_check("completed", "stopped (no passage)" if stopped else status, COMPLETED,
                     status == COMPLETED or stopped)]
    if criterion == "iso3888":
        corners = footprint_corners(steps, scenario.vehicle)
        gates = scenario_gates(scenario)
        worst = [gate_exceedance(corners, gate) for gate in gates]
        shortfalls = [f"gate {number} {reason}" for number, gate in enumerate(gates, 1)
                      if (reason := gate_shortfall(corners, gate))]
        checks.append(_check("gates", [_finite_or_none(w) for w in worst], 0.0,
                             max(worst) <= 0 and not shortfalls))
        if shortfalls:
            last = corners[-1, :, 0]
            checks[-1]["note"] = (f"{'; '.join(shortfalls)}; the run ended with the footprint between "
                                  f"X = {last.min():.3f} and {last.max():.3f} m")
    else:
        checks.append(lane_check(steps["lane_clearance"], lane_allowance(settings)))
    if clearances:
        checks.append(_check("obstacles", clearances, 0.0, min(clearances) > 0))
    for name, (value, bounds, within) in command_bounds(steps, config).items():
        checks.append(_check(name, value, bounds, within))
    if "max_deviation" in settings:
        checks.append(_check("max_deviation", float(deviation.max()), settings["max_deviation"],
                             deviation.max() <= settings["max_deviation"]))
    if "settling_time" in settings:
        after = deviation[steps["time"] >= settings["settling_time"]]
        worst_after = float(after.max()) if len(after) else math.nan
        checks.append(_check(f"settled after {settings['settling_time']} s", worst_after,
                             settings["settled_deviation"], worst_after <= settings["settled_deviation"]))
        if not len(after):
            checks[-1]["note"] = f"the run ended at {steps['time'][-1]:.3f} s, before the settling time"
    if physics["forbidden"] == ["friction"]:  # graceful degradation: slow to what the bend allows
        checks.append(_check("brakes", float(steps["speed"].min()), physics["allowed_speed"],
                             steps["speed"].min() <= physics["allowed_speed"]))
    comfort = {"peak_lateral_acceleration": float(np.abs(ay).max()),
               "peak_lateral_jerk": _finite_or_none(peak_jerk(steps["time"], ay)),
               "peak_steering_rate": float(rates.max()) if len(rates) else 0.0}
    for key, figure in (("max_lateral_acceleration", "peak_lateral_acceleration"),
                        ("max_lateral_jerk", "peak_lateral_jerk"), ("max_steering_rate", "peak_steering_rate")):
        if key in settings:
            value = comfort[figure]
            checks.append(_check(figure, value, settings[key], value is not None and value <= settings[key]))
    return {"criterion": criterion, "success": all(c["success"] for c in checks), "checks": checks,
            "rms_deviation": _time_rms(steps["time"], steps["lateral_deviation"]),
            "max_deviation": float(deviation.max()), "max_lane_exceedance": exceedance,
            "box_clearances": clearances, "comfort": comfort, "physics": physics,
            "collision_unavoidable": collision_unavoidable(scenario.road, scenario.vehicle, scenario.initial_state,
                                                           config.beta_bounds[0], lane_allowance(settings))}


def evaluate(result: RunResult) -> dict:
    """The evaluation of a run as a JSON-ready dict."""
    scenario = result.scenario
    steps, samples = _trace_data(result.trace)
    if not steps:  # cut short before the first step
        return {"scenario": scenario.name, "kind": scenario.kind, "status": result.status,
                "message": result.message, "paper_success": scenario.paper_success, "success": False,
                "paper_table_success": False, "verdict": None,
                "paper_table": [{"test": test, "value": None, "success": False} for test in PAPER_TESTS],
                "metrics": None, "tested_under": tested_under(scenario.data), **result.extra}
    config = scenario.controller
    half = scenario.road.lane_width / 2
    slip = scenario.slip_limit
    alpha_f, alpha_r = steps["alpha_front"][1:], steps["alpha_rear"][1:]
    clearance = float(steps["obstacle_clearance"].min())
    cog_inside = bool(np.all(np.abs(steps["cog_offset"]) <= half))
    no_collision = clearance > 0
    commands = command_bounds(steps, config)
    table = [
        {"test": PAPER_TESTS[0], "value": None,
         "success": result.status in (COMPLETED, STOPPED) and cog_inside and no_collision},
        {"test": PAPER_TESTS[1], "value": commands["steering"][0], "success": commands["steering"][2]},
        {"test": PAPER_TESTS[2], "value": commands["braking"][0], "success": commands["braking"][2]},
        {"test": PAPER_TESTS[3], "value": _range(alpha_f), "success": bool(np.all(np.abs(alpha_f) <= slip))},
        {"test": PAPER_TESTS[4], "value": _range(alpha_r), "success": bool(np.all(np.abs(alpha_r) <= slip))},
    ]
    deviation = steps["lateral_deviation"]
    solve = samples["solve_time"] * 1e3
    dts = samples["dt"]
    statuses = [str(name) for name in samples["status"]]
    lower, upper = config.lower, config.upper
    sample_commands = np.column_stack([samples["delta"], samples["beta"], dts]).reshape(-1, 3)
    metrics = {
        "rms_lateral_deviation": _time_rms(steps["time"], deviation),
        "max_lateral_deviation": float(np.abs(deviation).max()),
        "final_lateral_deviation": float(deviation[-1]),
        "max_heading_error": float(np.abs(steps["heading_error"]).max()),
        "min_obstacle_clearance": _finite_or_none(clearance),
        "max_lane_exceedance": float(max(0.0, -steps["lane_clearance"].min())),
        "max_cog_offset": float(np.abs(steps["cog_offset"]).max()),
        "min_tlc": _finite_or_none(float(steps["tlc"].min())),
        "min_ttc": _finite_or_none(float(steps["ttc"].min())),
        "lane_departure_warnings": int(np.sum(steps["lane_departure_warning"][1:])),
        "final_speed": float(steps["speed"][-1]),
        "vmax": config.cost.vmax,
        "constraint_violations": {
            "bounds": int(np.sum(np.any((sample_commands < lower - BOUND_SLACK) | (sample_commands > upper + BOUND_SLACK), axis=1))),
            "front_slip_beyond_limit": int(np.sum(np.abs(alpha_f) > slip)),
            "rear_slip_beyond_limit": int(np.sum(np.abs(alpha_r) > slip)),
            "front_slip_beyond_penalty": int(np.sum(np.abs(alpha_f) > config.cost.slip_limit)),
            "rear_slip_beyond_penalty": int(np.sum(np.abs(alpha_r) > config.cost.slip_limit)),
        },
        "samples": len(dts),
        "sample_length": {"min": float(dts.min()), "median": float(np.median(dts)),
                          "max": float(dts.max())} if len(dts) else None,
        "solver_status": {name: statuses.count(name) for name in sorted(set(statuses))},
        "controller_time_ms": {"median": float(np.median(solve)), "p99": float(np.percentile(solve, 99)),
                               "max": float(solve.max())} if len(solve) else None,
        "simulated_time": float(steps["time"][-1]),
        "wall_time": result.wall_time,
        "real_time_factor": float(steps["time"][-1] / result.wall_time) if result.wall_time > 0 else None,
    }
    judged = verdict(scenario, result.status, steps, samples, result.trace.box_clearances)
    return finite_figures({"scenario": scenario.name, "kind": scenario.kind, "status": result.status,
                           "message": result.message, "paper_success": scenario.paper_success,
                           "success": judged["success"], "paper_table_success": all(row["success"] for row in table),
                           "verdict": judged, "paper_table": table, "metrics": metrics,
                           "tested_under": tested_under(scenario.data), **result.extra})


def finite_figures(evaluation: dict) -> dict:
    """The evaluation with every NaN or infinite figure written as None (JSON has neither), and
    `not_finite` naming each with what it was: a figure a run is too short to define (a range of
    no commands, a settling time never reached) or one of a state that was not a number."""
    nulled = {}

    def clean(value, path):
        if isinstance(value, float) and not math.isfinite(value):
            nulled[path] = f"{value} (not a finite number: too few steps to define it, or a state that was not one)"
            return None
        if isinstance(value, dict):
            return {key: clean(item, f"{path}.{key}" if path else key) for key, item in value.items()}
        if isinstance(value, (list, tuple)):
            return [clean(item, f"{path}[{i}]") for i, item in enumerate(value)]
        return value

    cleaned = clean(evaluation, "")
    if nulled:
        cleaned["not_finite"] = nulled
    return cleaned


def format_evaluation(evaluation: dict) -> str:
    """The evaluation as a text table, as the paper prints it, with the metrics below."""
    lines = [f"Scenario {evaluation['scenario']} ({evaluation['kind']}): {evaluation['status']} "
             f"({evaluation['message']})",
             f"The paper's table: {'Success' if evaluation['paper_table_success'] else 'Failure'}",
             f"{'Test':<18}{'Value':<26}Evaluation"]
    for row in evaluation["paper_table"]:
        value = "-" if row["value"] is None else f"in {_figure(row['value'])}"
        lines.append(f"{row['test']:<18}{value:<26}{'Success' if row['success'] else 'Failure'}")
    m = evaluation["metrics"]
    if m is None:
        return "\n".join(lines + ["", "Verdict: Failure (the run ended before its first sample)"])
    lines += ["", *format_verdict(evaluation["verdict"])]
    timing = m["controller_time_ms"] or {"median": None, "p99": None, "max": None}
    clearance = m["min_obstacle_clearance"]
    lines += [
        "",
        f"lateral deviation   RMS {_figure(m['rms_lateral_deviation'])} m, max {_figure(m['max_lateral_deviation'])} m, "
        f"final {_figure(m['final_lateral_deviation'])} m",
        f"max heading error   {_figure(m['max_heading_error'], 4)} rad",
        f"obstacle clearance  {'no obstacles' if clearance is None else f'min {_figure(clearance)} m'}",
        f"lane                max CoG offset {_figure(m['max_cog_offset'])} m, "
        f"max footprint exceedance {_figure(m['max_lane_exceedance'])} m",
        f"speed               final {_figure(m['final_speed'])} m/s (vmax {m['vmax']} m/s)",
        f"violations          {m['constraint_violations']}",
        f"controller          {m['samples']} samples, time per sample median {_figure(timing['median'])} ms, "
        f"p99 {_figure(timing['p99'])} ms, max {_figure(timing['max'])} ms",
        f"run                 {_figure(m['simulated_time'])} s simulated in {_figure(m['wall_time'], 2)} s",
    ]
    if "can" in evaluation:
        bus = evaluation["can"]
        rejected = {k: v for k, v in bus["rejected"].items() if v}
        lines.append(f"CAN                 {bus['frames']} frames on {bus['bus']}, {bus['accepted']} commands "
                     f"accepted, rejected {rejected or 'none'}, {bus['lost_frames']} lost, "
                     f"{bus['fallbacks']} fallbacks, {bus['recoveries']} recoveries")
    return "\n".join(lines)


def _figure(value, digits: int = 3) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(_figure(v, digits) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return "-" if value is None else str(value)


def format_verdict(judged: dict) -> list[str]:
    """The verdict's lines: the outcome, each check, the comfort and physics figures."""
    lines = [f"Verdict: {'Success' if judged['success'] else 'Failure'} (criterion {judged['criterion']})",
             f"{'Check':<32}{'Value':<28}{'Limit':<18}Evaluation"]
    for check in judged["checks"]:
        lines.append(f"{check['check']:<32}{_figure(check['value']):<28}{_figure(check['limit']):<18}"
                     f"{'Success' if check['success'] else 'Failure'}"
                     + (f" ({check['note']})" if "note" in check else ""))
    comfort, physics = judged["comfort"], judged["physics"]
    lines += [f"comfort             peak lateral acceleration {_figure(comfort['peak_lateral_acceleration'], 2)} m/s^2, "
              f"jerk {_figure(comfort['peak_lateral_jerk'])} m/s^3, steering rate "
              f"{_figure(comfort['peak_steering_rate'], 2)} rad/s",
              format_physics(physics)]
    crash = judged.get("collision_unavoidable")
    if crash:
        lines.append(f"collision unavoidable from the start state: {crash['box']} {crash['distance']:.2f} m ahead at "
                     f"{crash['speed']:.2f} m/s, stopping distance {crash['stopping_distance']:.2f} m at "
                     f"{crash['deceleration']:.2f} m/s^2; "
                     + ("no room beside it in the lane" if crash["shift_needed"] is None else
                        f"sideways reach {crash['lateral_reach']:.2f} m of the {crash['shift_needed']:.2f} m needed"))
    return lines


def format_physics(physics: dict) -> str:
    """What the ideal line asks of a car (`lkfmu.protocols.feasibility`): information about the
    road, which a controller may leave (e.g. to cut a corner), not a check of the run."""
    asks = (f"ideal line          curvature up to {physics['max_curvature']:.4f} 1/m (the steering bound "
            f"turns {physics['curvature_limit']:.4f} 1/m at most), lateral acceleration "
            f"{physics['lateral_acceleration_needed']:.2f} m/s^2 at speed (mu g "
            f"{physics['lateral_acceleration_limit']:.2f})")
    if not physics["forbidden"]:
        return asks + ": a car within the bounds can follow it exactly"
    beyond = " and ".join({"curvature": "the steering bound", "friction": "the tyres' grip"}[name]
                          for name in physics["forbidden"])
    return asks + f": no car within the bounds follows it exactly (beyond {beyond}); information, not a check"


def write_evaluation(evaluation: dict, path) -> None:
    """Write the evaluation as JSON (infinities as null)."""
    with open(path, "w") as handle:
        json.dump(evaluation, handle, indent=2, allow_nan=False)
        handle.write("\n")
