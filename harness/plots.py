"""The paper's figures of a run as PNG files, from the run directory alone.

path.png (X-Y path with the ideal line and the lane margins), cost.png, errors.png (orientation
error and deviation), commands.png (steering angle and braking ratio), slip.png (front and rear
slip angles with the penalty limit), sample_length.png (the dt of each sample).
`plot_comparison` overlays several runs of one scenario (e.g. both controller kinds): the path
and the commands.

A run killed mid-write leaves the last line of its CSV files cut (harness/rundir.py): that line
is left out, with a note, and the run is plotted up to it, which is what its reader came for.
Any other damage (a line of the wrong cells, a cell that is no number, geometry.json not a
run's) is an error naming the file and the line.
"""

import csv
import io
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

from lkfmu.columns import STR
from lkfmu.errors import LkfmuError, clip
from lkfmu.trace import SAMPLE_KINDS, STEP_KINDS

TEXT_COLUMNS = {name for name, kind in {**STEP_KINDS, **SAMPLE_KINDS}.items() if kind is STR}  # the rest: numbers
NUMBER_PREFIX = re.compile(r"[-+]?(\d*\.?\d*([eE][-+]?\d*)?|i(nf?)?|n(an?)?)")  # what a cut number may end with
GEOMETRY_KEYS = ("centre", "ideal_line", "lane_margins", "obstacles", "delta_bounds", "slip_penalty_limit")


def _number(cell: str) -> float:
    return float(cell) if cell else math.nan


def _is_number(cell: str) -> bool:
    try:
        _number(cell)
    except ValueError:
        return False
    return True


def _cut_row(cells: list[str], header: list[str]) -> bool:
    """Whether `cells` can be the start of a row cut mid-write: no more cells than the header,
    each but the last a value of its column, the last the start of one."""
    if len(cells) > len(header):
        return False
    if not all(name in TEXT_COLUMNS or _is_number(cell) for name, cell in zip(header, cells[:-1])):
        return False
    return header[len(cells) - 1] in TEXT_COLUMNS or bool(NUMBER_PREFIX.fullmatch(cells[-1]))


def _columns(path: Path) -> dict[str, np.ndarray]:
    """A run's CSV file as arrays by column: numbers (an empty cell nan), TEXT_COLUMNS as text.
    A last line without its line end that a write cut short is left out, and said so."""
    try:
        text = path.read_bytes().decode("utf-8", errors="replace")
    except OSError as error:
        raise LkfmuError(f"{path}: cannot read: {error.strerror}") from error
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        records = [(reader.line_num, cells) for cells in reader]
    except csv.Error as error:
        raise LkfmuError(f"{path}: line {reader.line_num + 1}: {error}") from error
    header, body = (records[0][1], records[1:]) if records else ([], [])
    if body and not text.endswith("\n") and _cut_row(body[-1][1], header):
        line, _ = body.pop()
        print(f"lkfmu: {path}: line {line}, the last, is cut (the run was stopped mid-write): left out, "
              f"{len(body)} rows plotted", file=sys.stderr)
    if not body:
        raise LkfmuError(f"{path}: no rows: nothing to plot")
    for line, cells in body:
        if len(cells) != len(header):
            raise LkfmuError(f"{path}: line {line}: not a row of the header's {len(header)} cells: "
                             f"{clip(repr(','.join(cells)), 60)}")
    out = {}
    for k, name in enumerate(header):
        column = [cells[k] for _, cells in body]
        if name in TEXT_COLUMNS:
            out[name] = np.array(column)
            continue
        try:
            out[name] = np.array([_number(cell) for cell in column])
        except ValueError:
            line, cell = next((line, cells[k]) for line, cells in body if not _is_number(cells[k]))
            raise LkfmuError(f"{path}: line {line}: {name} is not a number: {clip(repr(cell), 60)}") from None
    return out


def _geometry(path: Path) -> dict:
    """A run's geometry.json (written by harness.rundir.write_geometry)."""
    try:
        geometry = json.loads(path.read_bytes())
    except OSError as error:
        raise LkfmuError(f"{path}: cannot read: {error.strerror}") from error
    except ValueError as error:  # not JSON, or not UTF-8
        raise LkfmuError(f"{path}: not valid JSON ({error})") from error
    missing = [key for key in GEOMETRY_KEYS if key not in geometry] if isinstance(geometry, dict) else GEOMETRY_KEYS
    if missing:
        raise LkfmuError(f"{path}: not a run's geometry (no {', '.join(missing)})")
    return geometry


def _run_files(run_dir: Path) -> tuple[dict, dict, dict]:
    """The step and sample columns and the geometry of a run directory."""
    run_dir = Path(run_dir)
    return _columns(run_dir / "timeseries.csv"), _columns(run_dir / "samples.csv"), _geometry(run_dir / "geometry.json")


def save_png(figure, path: Path) -> None:
    """Save and close a matplotlib figure; an OSError as an LkfmuError naming the file."""
    import matplotlib.pyplot as plt

    try:
        figure.savefig(path, dpi=110)
    except OSError as error:
        raise LkfmuError(f"{path}: cannot write the figure ({error.strerror or error})") from error
    finally:
        plt.close(figure)


def _figure_writer(folder: Path, written: list, prefix: str = ""):
    """`figure(name, draw, rows)`: a figure of `rows` axes drawn by `draw(*axes)`, saved as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def figure(name, draw, rows=1):
        fig, axes = plt.subplots(rows, 1, figsize=(8, 3.2 * rows), squeeze=False, sharex=rows > 1)
        draw(*axes[:, 0])
        for ax in axes[:, 0]:
            ax.grid(True, alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        path = Path(folder) / f"{prefix}{name}.png"
        save_png(fig, path)
        written.append(path)

    return figure


def _draw_road(ax, geometry: dict, x_range) -> None:
    """Ideal line, lane margins, centre line, obstacle boxes and gates between x_range."""
    centre, ideal = np.array(geometry["centre"]), np.array(geometry["ideal_line"])
    near = lambda p: p[(p[:, 0] >= x_range[0]) & (p[:, 0] <= x_range[1])]  # noqa: E731
    ax.plot(*near(ideal).T, "r--", lw=1.2, label="ideal line")
    for k, margin in enumerate(geometry["lane_margins"]):
        ax.plot(*near(np.array(margin)).T, "k--", lw=1, label="lane margins" if k == 0 else None)
    ax.plot(*near(centre).T, color="0.6", lw=0.8, label="centre line")
    for obstacle in geometry["obstacles"]:
        corners = np.array(obstacle["corners"] + obstacle["corners"][:1])
        ax.fill(*corners.T, color="orange", alpha=0.6, label=obstacle["name"])
    for k, (x_start, x_end, y, width) in enumerate(geometry.get("gates", [])):
        for edge in (y - width / 2, y + width / 2):
            ax.plot([x_start, x_end], [edge, edge], color="darkorange", lw=2.5, marker="^", ms=5,
                    label="gates (cone lines)" if k == 0 and edge < y else None)


def plot_run(run_dir: Path) -> list[Path]:
    """Write the figures into the run directory; returns their paths."""
    run_dir = Path(run_dir)
    steps, samples, geometry = _run_files(run_dir)
    written = []
    figure = _figure_writer(run_dir, written)

    def path_plot(ax):
        _draw_road(ax, geometry, (steps["X"].min() - 5, steps["X"].max() + 5))
        ax.plot(steps["X"], steps["Y"], "b", lw=1.5, label="vehicle")
        ax.set(xlabel="X [m]", ylabel="Y [m]", title="Vehicle path")
        ax.set_aspect("equal", adjustable="datalim")

    def cost_plot(ax):
        ax.plot(samples["time"], samples["cost"], "k", label="C")
        for part in ("position", "orientation", "speed", "slip"):
            ax.plot(samples["time"], samples[f"cost_{part}"], lw=0.8, label=part)
        ax.set(xlabel="t [s]", ylabel="cost [-]", title="Cost (eq. 25)")

    def errors_plot(top, bottom):
        top.plot(steps["time"], steps["heading_error"], "b")
        top.set(ylabel="[rad]", title="Orientation error")
        bottom.plot(steps["time"], steps["lateral_deviation"], "b")
        bottom.set(xlabel="t [s]", ylabel="[m]", title="Deviation from the ideal line")

    def commands_plot(top, bottom):
        top.step(samples["time"], samples["delta"], where="post", color="b", label="commanded")
        top.plot(steps["time"], steps["delta"], "g", lw=0.8, label="applied")
        top.axhline(geometry["delta_bounds"][0], color="r", ls=":")
        top.axhline(geometry["delta_bounds"][1], color="r", ls=":")
        top.set(ylabel="[rad]", title="Steering angle")
        bottom.step(samples["time"], samples["beta"], where="post", color="b", label="commanded")
        bottom.plot(steps["time"], steps["beta"], "g", lw=0.8, label="applied")
        bottom.set(xlabel="t [s]", ylabel="[-]", title="Braking ratio")

    def slip_plot(top, bottom):
        limit = geometry["slip_penalty_limit"]
        for ax, column, title in ((top, "alpha_front", "Front slip angle"), (bottom, "alpha_rear", "Rear slip angle")):
            ax.plot(steps["time"][1:], steps[column][1:], "b")
            ax.axhline(limit, color="r", ls=":", label="penalty limit")
            ax.axhline(-limit, color="r", ls=":")
            ax.set(ylabel="[rad]", title=title)
        bottom.set(xlabel="t [s]")

    def dt_plot(ax):
        ax.step(samples["time"], samples["dt"] * 1e3, where="post", color="b")
        ax.set(xlabel="t [s]", ylabel="dt [ms]", title="Sample lengths")

    figure("path", path_plot)
    figure("cost", cost_plot)
    figure("errors", errors_plot, rows=2)
    figure("commands", commands_plot, rows=2)
    figure("slip", slip_plot, rows=2)
    figure("sample_length", dt_plot)
    return written


def plot_comparison(runs: dict, folder: Path, prefix: str) -> list[Path]:
    """Overlay runs of one scenario (label -> run directory): `{prefix}path.png` (the CoG paths
    on the road, lateral scale stretched) and `{prefix}commands.png` (steering and braking as
    applied); returns their paths."""
    loaded = {label: _run_files(directory) for label, directory in runs.items()}
    geometry = next(iter(loaded.values()))[2]
    colours = ("b", "g", "m", "c")
    written = []
    figure = _figure_writer(folder, written, prefix)
    x_low = min(steps["X"].min() for steps, _, _ in loaded.values()) - 5
    x_high = max(steps["X"].max() for steps, _, _ in loaded.values()) + 5

    def path_plot(ax):
        _draw_road(ax, geometry, (x_low, x_high))
        for colour, (label, (steps, _, _)) in zip(colours, loaded.items()):
            ax.plot(steps["X"], steps["Y"], colour, lw=1.5, label=label)
        ax.set(xlabel="X [m]", ylabel="Y [m]", title="Vehicle path (CoG)", xlim=(x_low, x_high))

    def commands_plot(top, bottom):
        for colour, (label, (steps, _, _)) in zip(colours, loaded.items()):
            top.plot(steps["time"], steps["delta"], colour, lw=1, label=label)
            bottom.plot(steps["time"], steps["beta"], colour, lw=1, label=label)
        for bound in geometry["delta_bounds"]:
            top.axhline(bound, color="r", ls=":")
        top.set(ylabel="[rad]", title="Steering angle (applied)")
        bottom.set(xlabel="t [s]", ylabel="[-]", title="Braking ratio (applied)")

    figure("path", path_plot)
    figure("commands", commands_plot, rows=2)
    return written
