"""Stability maps of a sweep: success and obstacle clearance over two varied fields, a heatmap
per value of a third, as one PNG.

A cell's success is the fraction of its cases the evaluation calls a success (a case that
raised counts as a failure; in a grid each cell holds one case per panel, so 0 or 1); its
clearance is the smallest over its cases. A numeric field with more than `MAX_LEVELS` distinct
values (a random design) is binned into `BINS` equal intervals.
"""

import math
from pathlib import Path

import numpy as np

from lkfmu.errors import LkfmuError
from harness.plots import save_png
from harness.sweep.results import read_results

MAX_LEVELS, BINS = 12, 8


def _levels(values: list):
    """The axis labels of a field and each row's index on that axis."""
    distinct = sorted(set(values), key=lambda v: (isinstance(v, str), v))
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in distinct)
    if not numeric or len(distinct) <= MAX_LEVELS:
        lookup = {v: i for i, v in enumerate(distinct)}
        return [f"{v:g}" if numeric else str(v) for v in distinct], [lookup[v] for v in values]
    edges = np.linspace(min(distinct), max(distinct), BINS + 1)
    index = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, BINS - 1)
    return [f"{0.5 * (a + b):.3g}" for a, b in zip(edges[:-1], edges[1:])], list(index)


def _grids(x_index, y_index, success, clearance, nx, ny):
    ok, count = np.zeros((ny, nx)), np.zeros((ny, nx))
    closest = np.full((ny, nx), np.nan)
    for i, j, good, gap in zip(x_index, y_index, success, clearance):
        count[j, i] += 1
        ok[j, i] += bool(good)
        if gap is not None and not (closest[j, i] <= gap):
            closest[j, i] = gap
    with np.errstate(invalid="ignore"):
        return np.where(count > 0, ok / np.maximum(count, 1), np.nan), closest


def stability_grids(rows: list[dict], x: str, y: str | None, panel: str | None) -> dict:
    """Per panel label: (x labels, y labels, success fraction[y, x], least clearance[y, x])."""
    x_labels, x_index = _levels([r[x] for r in rows])
    y_labels, y_index = _levels([r[y] for r in rows]) if y else ([""], [0] * len(rows))
    p_labels, p_index = _levels([r[panel] for r in rows]) if panel else ([""], [0] * len(rows))
    grids = {}
    for k, label in enumerate(p_labels):
        mine = [i for i, p in enumerate(p_index) if p == k]
        grids[label] = (x_labels, y_labels, *_grids(
            [x_index[i] for i in mine], [y_index[i] for i in mine], [rows[i]["success"] for i in mine],
            [rows[i]["min_clearance"] for i in mine], len(x_labels), len(y_labels)))
    return grids


def map_fields(fields, x: str | None, y: str | None, panel: str | None, where) -> tuple:
    """The fields across, up and per panel of a sweep varying `fields` (the SPEC's first,
    second and third where not given); an LkfmuError naming `where` for a field it does not
    vary or one chosen twice."""
    x = x or fields[0]
    y = y or (fields[1] if len(fields) > 1 else None)
    panel = panel or (next((f for f in fields if f not in (x, y)), None) if len(fields) > 2 else None)
    chosen = [f for f in (x, y, panel) if f]
    for name in chosen:
        if name not in fields:
            raise LkfmuError(f"{where}: {name} is not a varied field of this sweep (varied: {', '.join(fields)})")
    if len(set(chosen)) < len(chosen):
        raise LkfmuError(f"{where}: x, y and panel must be different fields, got {chosen}")
    return x, y, panel


def plot_sweep(results, x: str | None = None, y: str | None = None, panel: str | None = None) -> list[Path]:
    """Draw the map of a sweep folder (or its results.parquet) into `map-X-Y[-by-PANEL].png` there."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table, meta = read_results(results)
    x, y, panel = map_fields(meta["fields"], x, y, panel, results)
    if table.num_rows == 0:
        raise LkfmuError(f"{results}: no results yet")
    rows = table.to_pylist()
    grids = stability_grids(rows, x, y, panel)
    n = len(grids)
    figure, axes = plt.subplots(2, n, figsize=(1.2 + 3.6 * n, 6.4), squeeze=False, constrained_layout=True)
    clearances = [r["min_clearance"] for r in rows if r["min_clearance"] is not None]
    low, top = (min(min(clearances), 0.0), max(clearances)) if clearances else (0.0, 1.0)  # < 0: in the box
    for k, (label, (x_labels, y_labels, success, clearance)) in enumerate(grids.items()):
        for row, (grid, cmap, vmin, vmax, name) in enumerate(
                [(success, "RdYlGn", 0.0, 1.0, "success"), (clearance, "viridis", low, top, "clearance [m]")]):
            ax = axes[row, k]
            image = ax.imshow(grid, origin="lower", aspect="auto", cmap=cmap, vmin=vmin, vmax=vmax,
                              interpolation="nearest")
            ax.set_xticks(range(len(x_labels)), x_labels, rotation=45 if len(x_labels) > 6 else 0)
            ax.set_yticks(range(len(y_labels)), y_labels)
            ax.set_xlabel(x)
            if k == 0:
                ax.set_ylabel(y or "")
            ax.set_title(f"{name}{f', {panel} = {label}' if panel else ''}", fontsize=9)
            if grid.size <= 225:
                for (j, i), value in np.ndenumerate(grid):
                    if not math.isnan(value):
                        ax.text(i, j, f"{value:.2f}", ha="center", va="center", fontsize=7,
                                color="black" if row == 0 or value > 0.5 * (vmin + vmax) else "white")
            if k == n - 1:
                figure.colorbar(image, ax=ax, shrink=0.9)
    figure.suptitle(f"sweep {meta['name']}: {table.num_rows} cases", fontsize=11)
    folder = Path(results) if Path(results).is_dir() else Path(results).parent
    path = folder / f"map-{x}-{y or 'none'}{f'-by-{panel}' if panel else ''}.png"
    save_png(figure, path)
    return [path]
