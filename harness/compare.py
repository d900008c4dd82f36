"""`lkfmu compare`: the controller kinds side by side on the same scenarios, in-process.

Each scenario runs once per kind (its file with `controller.kind` replaced), is evaluated, and
gives one row: the verdict and the check that failed, the paper table's flag, the deviation from
the ideal line, the largest lane exceedance, the smallest clearance to a box and to a gate's
cone line, and the controller's time per sample.
"""

import csv
import io
import math
from pathlib import Path

from lkfmu.evaluation import evaluate
from lkfmu.scenario import load_scenario_tables, resolve_scenario_path, scenario_from_data
from lkfmu.simulation import run_closed_loop

COLUMNS = ("scenario", "kind", "verdict", "failed", "paper_table", "rms_deviation", "max_deviation",
           "lane_exceedance", "box_clearance", "gate_margin", "final_speed", "median_ms", "p99_ms")


def scenario_as(name_or_path: str, kind: str):
    """The scenario with its controller kind replaced."""
    path = resolve_scenario_path(name_or_path)
    raw = load_scenario_tables(path)
    raw.setdefault("controller", {})["kind"] = kind
    return scenario_from_data(raw, str(path), path.parent)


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
    gates = next((c["value"] for c in judged["checks"] if c["check"] == "gates"), None)
    row.update(failed=" ".join(c["check"] for c in judged["checks"] if not c["success"]),
               rms_deviation=judged["rms_deviation"], max_deviation=judged["max_deviation"],
               lane_exceedance=judged["max_lane_exceedance"],
               box_clearance=min(judged["box_clearances"]) if judged["box_clearances"] else None,
               gate_margin=-max(v for v in gates if v is not None) if gates else None,
               final_speed=metrics["final_speed"],
               median_ms=metrics["controller_time_ms"]["median"], p99_ms=metrics["controller_time_ms"]["p99"])
    return row


def _run(scenario, directory: Path | None):
    """The scenario in closed loop; with a directory, its run files there too."""
    if directory is None:
        return run_closed_loop(scenario)
    from harness.rundir import RunFiles, write_geometry

    files = RunFiles(directory, Path(scenario.source).read_text())
    write_geometry(directory / "geometry.json", scenario)
    try:
        return run_closed_loop(scenario, sinks=[files])
    finally:
        files.close()


def compare(scenarios, kinds, progress=None, plot_dir: Path | None = None) -> list[dict]:
    """One row per scenario and kind, in that order; `progress(row)` after each run. With
    `plot_dir`, each run's files go to PLOT_DIR/SCENARIO-KIND/ and the overlays of the kinds
    to PLOT_DIR/SCENARIO_path.png and SCENARIO_commands.png."""
    rows = []
    for name in scenarios:
        directories = {}
        for kind in kinds:
            scenario = scenario_as(name, kind)
            directory = None if plot_dir is None else Path(plot_dir) / f"{scenario.name}-{kind}"
            row = comparison_row(evaluate(_run(scenario, directory)))
            rows.append(row)
            directories[kind] = directory
            if progress is not None:
                progress(row)
        if plot_dir is not None:
            from harness.plots import plot_comparison

            plot_comparison(directories, Path(plot_dir), f"{scenario.name}_")
    return rows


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
