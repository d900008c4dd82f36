"""A run directory: the files every run leaves, written as the run goes.

- `scenario.toml`: the scenario file the run used;
- `timeseries.csv`: one row per plant step (state, command, slip, deviation, risk);
- `samples.csv`: one row per controller sample (command, dt, cost components, solver figures);
- `events.log`: start, end, violations and faults, one line each;
- `evaluation.json`: the evaluation, written at the end (also after an interruption).

Rows are flushed after every controller sample, so a run cut short leaves readable files.
"""

import csv
import re
from datetime import datetime
from pathlib import Path

import numpy as np
import orjson

from lkfmu.errors import LkfmuError
from lkfmu.scenario import NAME_PATTERN
from lkfmu.trace import SAMPLE_COLUMNS, STEP_COLUMNS


DEFAULT_ROOT = Path("runs")  # where runs and sweeps go when no --out names a folder


def new_run_directory(root: Path, name: str) -> Path:
    """A fresh folder `root/NAME-YYYYmmdd-HHMMSS[-k]`; NAME must be a plain name (no path)."""
    if not re.fullmatch(NAME_PATTERN[0], name):
        raise LkfmuError(f"run name {name[:64]!r}: expected {NAME_PATTERN[1]}")
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    for k in range(1000):
        path = root / (f"{name}-{stamp}" + (f"-{k}" if k else ""))
        try:
            path.mkdir(parents=True)
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"cannot create a new run directory under {root}")


def run_directory(out, name: str, root: Path = DEFAULT_ROOT) -> tuple[Path, bool]:
    """The run directory, made here: `out`, or a new one NAME-... under `root` when `out` is
    empty; and whether it is new (else `out` named an existing folder)."""
    if not out:
        return new_run_directory(root, name), True
    directory = Path(out)
    created = not directory.exists()
    directory.mkdir(parents=True, exist_ok=True)
    return directory, created


_INTEGERS = [STEP_COLUMNS.index(name) for name in ("sample", "lane_departure_warning", "collision_warning")]


def csv_lines(rows: np.ndarray) -> str:
    """The CSV lines of step rows (n, STEP_COLUMNS), byte for byte as csv.writer writes the row
    dicts (floats as repr, the sample and the warnings as integers), formatted in C: orjson's
    shortest round-trip digits are repr's wherever repr writes no exponent (|x| in [1e-4, 1e16)
    or 0), and the other values (and inf, nan) are repr's own."""
    cells = rows.tolist()
    for row in cells:
        for j in _INTEGERS:
            row[j] = int(row[j])
    magnitude = np.abs(rows)
    spelled = ~(((magnitude >= 1e-4) & (magnitude < 1e16)) | (rows == 0))
    spelled[:, _INTEGERS] = False
    for i, j in zip(*np.nonzero(spelled)):
        cells[i][j] = repr(cells[i][j])
    text = orjson.dumps(cells).decode()  # [[...],[...]], the spelled values quoted
    return text[2:-2].replace("],[", "\r\n").replace('"', "") + "\r\n" if cells else ""


def _cells(row: dict, columns: tuple) -> list:
    """A row's cells in column order: booleans as 0/1 (floats print as repr does, inf as inf)."""
    return [int(value) if isinstance(value := row[name], bool) else value for name in columns]


class RunFiles:
    """A trace sink that streams the run's rows into its directory (the step rows of a sample
    are written together, when the next sample comes or the files are flushed)."""

    def __init__(self, directory: Path, scenario_text: str):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        (self.directory / "scenario.toml").write_text(scenario_text)
        self._files = []
        self._writer("timeseries.csv", STEP_COLUMNS)
        self._steps = self._files[-1]
        self._samples = self._writer("samples.csv", SAMPLE_COLUMNS)
        self._events = open(self.directory / "events.log", "w")
        self._files.append(self._events)
        self._step_rows = []  # CSV lines not yet written

    def _writer(self, name, columns):
        handle = open(self.directory / name, "w", newline="")
        self._files.append(handle)
        writer = csv.writer(handle)
        writer.writerow(columns)
        return writer

    def add_steps(self, rows: np.ndarray) -> None:
        self._step_rows.append(csv_lines(rows))

    def add_sample(self, row: dict) -> None:
        self._samples.writerow(_cells(row, SAMPLE_COLUMNS))
        self.flush()

    def event(self, time: float, level: str, text: str) -> None:
        self._events.write(f"{time:10.6f} {level.upper():5s} {text}\n")
        self._events.flush()

    def _write_steps(self) -> None:
        self._steps.write("".join(self._step_rows))
        self._step_rows.clear()

    def flush(self) -> None:
        self._write_steps()
        for handle in self._files:
            if handle is not self._events:  # flushed with each event
                handle.flush()

    def close(self) -> None:
        self._write_steps()
        for handle in self._files:
            handle.close()


def write_geometry(path: Path, scenario) -> None:
    """The road as point lists (centre, ideal line, lane margins, obstacle boxes, the gates the
    evaluation judges), for plots."""
    import json

    from lkfmu.evaluation import scenario_gates

    road = scenario.road
    left, right = road.lane_edges(0.25)
    geometry = {
        "centre": road.centre.sample(0.25)[1].tolist(),
        "ideal_line": road.ideal_line.sample(0.25)[1].tolist(),
        "lane_margins": [left.tolist(), right.tolist()],
        "obstacles": [{"name": o.name, "corners": o.box.corners().tolist()} for o in road.obstacles],
        "gates": [list(gate) for gate in scenario_gates(scenario)],  # [x_start, x_end, y, width]
        "delta_bounds": list(scenario.controller.delta_bounds),
        "beta_bounds": list(scenario.controller.beta_bounds),
        "slip_penalty_limit": scenario.controller.cost.slip_limit,
        "vmax": scenario.controller.cost.vmax,
    }
    path.write_text(json.dumps(geometry))
