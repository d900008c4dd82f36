"""Evaluation of a run: the paper's evaluation tables (Tables 5-6) and engineering metrics.

The paper's table has five rows, each "Success" or not:
- Vehicle Motion: the run completed, the CoG stayed within the lane margins (the paper plots
  the CoG path against them) and the footprint never touched an obstacle box;
- Steering Angle and Braking Ratio: the range used lies within the controller's bounds;
- Front and Rear Slip Angle: the range lies within +/- the scenario's slip limit (eq. 10 and
  Table 2: 2/pi rad by default).
"""

import json
import math

import numpy as np

from lkfmu.simulation import COMPLETED, STOPPED, RunResult


PAPER_TESTS = ("Vehicle Motion", "Steering Angle", "Braking Ratio", "Front Slip Angle", "Rear Slip Angle")


def _range(values: np.ndarray) -> list[float]:
    return [float(values.min()), float(values.max())] if len(values) else [math.nan, math.nan]


def _time_rms(time: np.ndarray, values: np.ndarray) -> float:
    """RMS over time (trapezoidal), so that uneven steps weigh by their length."""
    span = time[-1] - time[0]
    return float(np.sqrt(np.trapezoid(values**2, time) / span)) if span > 0 else float(abs(values[-1]))


def _finite_or_none(value: float):
    return float(value) if math.isfinite(value) else None


def evaluate(result: RunResult) -> dict:
    """The evaluation of a run as a JSON-ready dict."""
    scenario, trace = result.scenario, result.trace
    if len(trace.steps) < 2 or not trace.samples:  # cut short before the first sample ended
        return {"scenario": scenario.name, "status": result.status, "message": result.message,
                "paper_success": scenario.paper_success, "success": False,
                "paper_table": [{"test": test, "value": None, "success": False} for test in PAPER_TESTS],
                "metrics": None, **result.extra}
    steps = {name: trace.column(name) for name in trace.steps[0]}
    config = scenario.controller
    half = scenario.road.lane_width / 2
    slip = scenario.slip_limit
    delta, beta = steps["delta"][1:], steps["beta"][1:]
    alpha_f, alpha_r = steps["alpha_front"][1:], steps["alpha_rear"][1:]
    clearance = float(steps["obstacle_clearance"].min())
    cog_inside = bool(np.all(np.abs(steps["cog_offset"]) <= half))
    no_collision = clearance > 0
    eps = 1e-12
    table = [
        {"test": PAPER_TESTS[0], "value": None,
         "success": result.status in (COMPLETED, STOPPED) and cog_inside and no_collision},
        {"test": PAPER_TESTS[1], "value": _range(delta),
         "success": bool(np.all((delta >= config.delta_bounds[0] - eps) & (delta <= config.delta_bounds[1] + eps)))},
        {"test": PAPER_TESTS[2], "value": _range(beta),
         "success": bool(np.all((beta >= config.beta_bounds[0] - eps) & (beta <= config.beta_bounds[1] + eps)))},
        {"test": PAPER_TESTS[3], "value": _range(alpha_f), "success": bool(np.all(np.abs(alpha_f) <= slip))},
        {"test": PAPER_TESTS[4], "value": _range(alpha_r), "success": bool(np.all(np.abs(alpha_r) <= slip))},
    ]
    deviation = steps["lateral_deviation"]
    solve = np.array([row["solve_time"] for row in trace.samples]) * 1e3
    dts = np.array([row["dt"] for row in trace.samples])
    statuses = [row["status"] for row in trace.samples]
    lower, upper = config.lower, config.upper
    sample_commands = np.array([[row["delta"], row["beta"], row["dt"]] for row in trace.samples]).reshape(-1, 3)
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
            "bounds": int(np.sum(np.any((sample_commands < lower - eps) | (sample_commands > upper + eps), axis=1))),
            "front_slip_beyond_limit": int(np.sum(np.abs(alpha_f) > slip)),
            "rear_slip_beyond_limit": int(np.sum(np.abs(alpha_r) > slip)),
            "front_slip_beyond_penalty": int(np.sum(np.abs(alpha_f) > config.cost.slip_limit)),
            "rear_slip_beyond_penalty": int(np.sum(np.abs(alpha_r) > config.cost.slip_limit)),
        },
        "samples": len(trace.samples),
        "sample_length": {"min": float(dts.min()), "median": float(np.median(dts)), "max": float(dts.max())}
        if len(dts) else None,
        "solver_status": {name: statuses.count(name) for name in sorted(set(statuses))},
        "controller_time_ms": {"median": float(np.median(solve)), "p99": float(np.percentile(solve, 99)),
                               "max": float(solve.max())} if len(solve) else None,
        "simulated_time": float(steps["time"][-1]),
        "wall_time": result.wall_time,
        "real_time_factor": float(steps["time"][-1] / result.wall_time) if result.wall_time > 0 else None,
    }
    return {"scenario": scenario.name, "status": result.status, "message": result.message,
            "paper_success": scenario.paper_success,
            "success": all(row["success"] for row in table), "paper_table": table,
            "metrics": metrics, **result.extra}


def format_evaluation(evaluation: dict) -> str:
    """The evaluation as a text table, as the paper prints it, with the metrics below."""
    lines = [f"Scenario {evaluation['scenario']}: {evaluation['status']} ({evaluation['message']})",
             f"{'Test':<18}{'Value':<26}Evaluation"]
    for row in evaluation["paper_table"]:
        value = "-" if row["value"] is None else f"in [{row['value'][0]:.3f}, {row['value'][1]:.3f}]"
        lines.append(f"{row['test']:<18}{value:<26}{'Success' if row['success'] else 'Failure'}")
    m = evaluation["metrics"]
    if m is None:
        return "\n".join(lines + ["", "no metrics: the run ended before its first sample"])
    timing = m["controller_time_ms"] or {"median": math.nan, "p99": math.nan, "max": math.nan}
    clearance = m["min_obstacle_clearance"]
    lines += [
        "",
        f"lateral deviation   RMS {m['rms_lateral_deviation']:.3f} m, max {m['max_lateral_deviation']:.3f} m, "
        f"final {m['final_lateral_deviation']:.3f} m",
        f"max heading error   {m['max_heading_error']:.4f} rad",
        f"obstacle clearance  {'no obstacles' if clearance is None else f'min {clearance:.3f} m'}",
        f"lane                max CoG offset {m['max_cog_offset']:.3f} m, "
        f"max footprint exceedance {m['max_lane_exceedance']:.3f} m",
        f"speed               final {m['final_speed']:.3f} m/s (vmax {m['vmax']} m/s)",
        f"violations          {m['constraint_violations']}",
        f"controller          {m['samples']} samples, time per sample median {timing['median']:.3f} ms, "
        f"p99 {timing['p99']:.3f} ms, max {timing['max']:.3f} ms",
        f"run                 {m['simulated_time']:.3f} s simulated in {m['wall_time']:.2f} s",
    ]
    if "can" in evaluation:
        bus = evaluation["can"]
        rejected = {k: v for k, v in bus["rejected"].items() if v}
        lines.append(f"CAN                 {bus['frames']} frames on {bus['bus']}, {bus['accepted']} commands "
                     f"accepted, rejected {rejected or 'none'}, {bus['lost_frames']} lost, "
                     f"{bus['fallbacks']} fallbacks, {bus['recoveries']} recoveries")
    return "\n".join(lines)


def write_evaluation(evaluation: dict, path) -> None:
    """Write the evaluation as JSON (infinities as null)."""
    with open(path, "w") as handle:
        json.dump(evaluation, handle, indent=2, allow_nan=False)
        handle.write("\n")
