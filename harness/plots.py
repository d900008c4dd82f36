"""The paper's figures of a run as PNG files, from the run directory alone.

path.png (X-Y path with the ideal line and the lane margins), cost.png, errors.png (orientation
error and deviation), commands.png (steering angle and braking ratio), slip.png (front and rear
slip angles with the penalty limit), sample_length.png (the dt of each sample).
`plot_comparison` overlays several runs of one scenario (e.g. both controller kinds): the path
and the commands.
"""

import csv
import json
from pathlib import Path

import numpy as np

from lkfmu.errors import LkfmuError


def _columns(path: Path) -> dict[str, np.ndarray]:
    try:
        with open(path, newline="") as handle:
            rows = list(csv.DictReader(handle))
    except OSError as error:
        raise LkfmuError(f"{path}: cannot read: {error.strerror}") from error
    if not rows:
        raise LkfmuError(f"{path}: no rows: nothing to plot")
    out = {}
    for key in rows[0]:
        try:
            out[key] = np.array([float(row[key]) for row in rows])
        except ValueError:
            out[key] = np.array([row[key] for row in rows])
    return out


def _run_files(run_dir: Path) -> tuple[dict, dict, dict]:
    """The step and sample columns and the geometry of a run directory."""
    run_dir = Path(run_dir)
    try:
        geometry = json.loads((run_dir / "geometry.json").read_text())
    except OSError as error:
        raise LkfmuError(f"{run_dir / 'geometry.json'}: cannot read: {error.strerror}") from error
    return _columns(run_dir / "timeseries.csv"), _columns(run_dir / "samples.csv"), geometry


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
        fig.savefig(path, dpi=110)
        plt.close(fig)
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
