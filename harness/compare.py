"""`lkfmu compare`: the controller kinds side by side on the same scenarios, in-process.

Each scenario runs once per kind (its file with `controller.kind` replaced), is evaluated, and
gives one row: the verdict and the check that failed, the paper table's flag, the deviation from
the ideal line, the largest lane exceedance, the smallest clearance to a box and to a gate's
cone line, and the controller's time per sample. Runs go through the sweep's runner
(harness/sweep/run.py `run_scenario`), as a sweep case would.

`envelope` runs them under the robustness envelope, ENVELOPE: the car, its sensors and its
actuators off the controller's model one condition at a time (lkfmu/offnominal.py), and the
first four together; docs/robustness.md shows the map.
"""

import copy
import csv
import io
import math
import re
from pathlib import Path

import numpy as np

from harness.sweep.run import run_scenario
from harness.sweep.spec import apply_override
from lkfmu.scenario import load_scenario_tables, resolve_scenario_path, scenario_from_data

COLUMNS = ("scenario", "condition", "kind", "verdict", "failed", "paper_table", "rms_deviation", "max_deviation",
           "lane_exceedance", "box_clearance", "gate_margin", "final_speed", "median_ms", "p99_ms")


def _mass(factor: float, vehicle) -> dict:
    """A car `factor` times as heavy: its mass and the vertical loads its wheels carry."""
    return {"plant.m": factor * vehicle.m, "plant.fz_front": factor * vehicle.fz_front,
            "plant.fz_rear": factor * vehicle.fz_rear}


# condition: the overrides it makes, from the model's [vehicle] (dotted paths, as in sweep SPECs)
ENVELOPE = {
    "nominal": lambda vehicle: {},
    "mass +20 %": lambda vehicle: _mass(1.2, vehicle),
    "mass -20 %": lambda vehicle: _mass(0.8, vehicle),
    "yaw inertia +30 %": lambda vehicle: {"plant.jz": 1.3 * vehicle.jz},
    "road mu 0.7": lambda vehicle: {"plant.mu": 0.7 * vehicle.mu},
    "cornering stiffness -20 %": lambda vehicle: {"plant.c_alpha": 0.8 * vehicle.c_alpha},
    "feedback delay 20 ms": lambda vehicle: {"sensors.delay": 0.02},
    "feedback delay 40 ms": lambda vehicle: {"sensors.delay": 0.04},
    "noise x, y 0.05 m, psi 0.005 rad": lambda vehicle: {"sensors.x.noise": 0.05, "sensors.y.noise": 0.05,
                                                          "sensors.psi.noise": 0.005},
    "steering lag 50 ms": lambda vehicle: {"actuators.steering_lag": 0.05},
    "mass +20 %, jz +30 %, mu 0.7, c_alpha -20 %": lambda vehicle: {
        **_mass(1.2, vehicle), "plant.jz": 1.3 * vehicle.jz, "plant.mu": 0.7 * vehicle.mu,
        "plant.c_alpha": 0.8 * vehicle.c_alpha},
}


def scenario_data(name_or_path: str, kind: str, condition: str = "nominal") -> tuple[dict, Path, str]:
    """The scenario's tables with its controller kind replaced and an ENVELOPE condition's
    overrides applied, its folder and its file."""
    path = resolve_scenario_path(name_or_path)
    raw = load_scenario_tables(path)
    raw.setdefault("controller", {})["kind"] = kind
    vehicle = scenario_from_data(copy.deepcopy(raw), str(path), path.parent).vehicle
    for field, value in ENVELOPE[condition](vehicle).items():
        apply_override(raw, field, value)
    return raw, path.parent, str(path)


def scenario_as(name_or_path: str, kind: str):
    """The scenario with its controller kind replaced."""
    raw, base, where = scenario_data(name_or_path, kind)
    return scenario_from_data(raw, where, base)


def comparison_row(evaluation: dict) -> dict:
    """The figures of one evaluated run, as `COLUMNS`."""
    judged, metrics = evaluation["verdict"], evaluation["metrics"]
    row = dict.fromkeys(COLUMNS)
    row.update(scenario=evaluation["scenario"], kind=evaluation["kind"],
               verdict="pass" if evaluation["success"] else "FAIL",
               paper_table="Success" if evaluation["paper_table_success"] else "Failure")
    if judged is None:
        row["failed"] = evaluation["status"]
        return row
    margins = [-v for c in judged["checks"] if c["check"] == "gates" for v in c["value"] if v is not None]
    row.update(failed=" ".join(c["check"] for c in judged["checks"] if not c["success"]),
               rms_deviation=judged["rms_deviation"], max_deviation=judged["max_deviation"],
               lane_exceedance=judged["max_lane_exceedance"],
               box_clearance=min(judged["box_clearances"]) if judged["box_clearances"] else None,
               gate_margin=min(margins) if margins else None,  # of the gates the footprint entered
               final_speed=metrics["final_speed"],
               median_ms=metrics["controller_time_ms"]["median"], p99_ms=metrics["controller_time_ms"]["p99"])
    return row


def compare(scenarios, kinds, progress=None, plot_dir: Path | None = None, conditions=("nominal",)) -> list[dict]:
    """One row per scenario, condition (of ENVELOPE) and kind, in that order; `progress(row)`
    after each run. With `plot_dir`, each run's files go to PLOT_DIR/SCENARIO-KIND/ (with a
    condition but the nominal, PLOT_DIR/SCENARIO-CONDITION-KIND/) and the overlays of the kinds
    to PLOT_DIR/SCENARIO_path.png and SCENARIO_commands.png."""
    rows = []
    for name in scenarios:
        for condition in conditions:
            directories = {}
            for kind in kinds:
                data, base, where = scenario_data(name, kind, condition)
                label = data["name"] if condition == "nominal" else f"{data['name']}-{_slug(condition)}"
                directory = None if plot_dir is None else Path(plot_dir) / f"{label}-{kind}"
                evaluation = run_scenario(data, str(base), None if directory is None else str(directory), where)
                row = {**comparison_row(evaluation), "condition": condition}
                rows.append(row)
                directories[kind] = directory
                if progress is not None:
                    progress(row)
            if plot_dir is not None:
                from harness.plots import plot_comparison

                plot_comparison(directories, Path(plot_dir), f"{label}_")
    return rows


def envelope(scenarios, kinds, progress=None, plot_dir: Path | None = None) -> list[dict]:
    """`compare` under every condition of the robustness envelope (ENVELOPE)."""
    return compare(scenarios, kinds, progress, plot_dir, tuple(ENVELOPE))


def plot_envelope(rows: list[dict], path: Path, kind: str) -> Path:
    """The envelope map of one kind's rows as a PNG: scenarios down, conditions across, green
    where the verdict passes, red where it fails, each cell naming the failed checks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [row for row in rows if row["kind"] == kind]
    scenarios = list(dict.fromkeys(row["scenario"] for row in rows))
    conditions = [c for c in ENVELOPE if any(row["condition"] == c for row in rows)]
    cell = {(row["scenario"], row["condition"]): row for row in rows}
    grid = np.full((len(scenarios), len(conditions)), np.nan)
    fig, ax = plt.subplots(figsize=(1.0 * len(conditions) + 3, 0.42 * len(scenarios) + 2.2))
    for i, scenario in enumerate(scenarios):
        for j, condition in enumerate(conditions):
            row = cell.get((scenario, condition))
            if row is None:
                continue
            grid[i, j] = row["verdict"] == "pass"
            if row["verdict"] != "pass":
                ax.text(j, i, (row["failed"] or "").replace(" ", "\n"), ha="center", va="center", fontsize=6)
    ax.imshow(grid, cmap=matplotlib.colors.ListedColormap(["#e06666", "#93c47d"]), vmin=0, vmax=1, aspect="auto")
    ax.set_xticks(range(len(conditions)), conditions, rotation=35, ha="right", fontsize=7)
    ax.set_yticks(range(len(scenarios)), scenarios, fontsize=7)
    ax.set_title(f"robustness envelope, controller {kind}: green pass, red fail (failed checks)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def _slug(condition: str) -> str:
    """A condition's name as a folder name."""
    return re.sub(r"[^A-Za-z0-9]+", "_", condition).strip("_")


def _cell(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "-" if not math.isfinite(value) else f"{value:.3f}"
    return str(value)


def format_table(rows: list[dict], markdown: bool = False) -> str:
    """The rows as an aligned text table, or a Markdown table."""
    cells = [list(COLUMNS)] + [[_cell(row[c]) for c in COLUMNS] for row in rows]
    if markdown:
        lines = ["| " + " | ".join(cells[0]) + " |", "|" + "---|" * len(COLUMNS)]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in cells[1:]])
    widths = [max(len(r[i]) for r in cells) for i in range(len(COLUMNS))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in cells)


def format_csv(rows: list[dict]) -> str:
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()
