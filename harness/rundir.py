"""A run directory: the files every run leaves, written as the run goes.

- `scenario.toml`: the scenario file the run used (`scenario_text`: with the values the run
  overrode, so that running it again gives the same rows), and its track CSV (`copy_track`);
- `timeseries.csv`: one row per plant step (state, command, slip, deviation, risk);
- `samples.csv`: one row per controller sample (command, dt, cost components, solver figures);
- `events.log`: start, end, violations and faults, one line each;
- `evaluation.json`: the evaluation, written at the end (also after an interruption).

The rows are written in blocks of whole lines, at most `WRITE_INTERVAL` of wall time apart,
before each event line and when the files close (also after Ctrl-C and SIGTERM): a run cut
short leaves readable files, a killed one its rows up to the last block (its last line cut if
the kill fell in that write), events.log no event past them.

A run goes into a folder of its own: one that holds a run already (`used_run_file`) is refused
before anything is done, so that no folder mixes two runs' files.
"""

import copy
import csv
import io
import itertools
import math
import operator
import os
import re
import time as clock
from datetime import datetime
from pathlib import Path

import numpy as np
import orjson

from lkfmu.errors import LkfmuError
from lkfmu.reprtext import COMPILED, csv_layout
from lkfmu.scenario import NAME_PATTERN, scenario_from_data, scenario_tables
from lkfmu.trace import SAMPLE_COLUMNS, STEP_COLUMNS


DEFAULT_ROOT = Path("runs")  # where runs and sweeps go when no --out names a folder
RUN_FILES = ("scenario.toml", "timeseries.csv", "samples.csv", "events.log", "evaluation.json", "geometry.json",
             "run.rrd", "frames.log", "frames.asc")  # what runs write into their directory
NODE_FOLDERS = ("ecu", "plant")  # `lkfmu run --nodes`: the nodes' run directories inside its own


class RunFilesError(LkfmuError):
    """A run file that cannot be written: a full disk, a folder removed or not writable."""


def run_files_error(path, error: OSError) -> RunFilesError:
    """The error of a run file at `path` that `error` did not let be written."""
    return RunFilesError(f"{path}: cannot write the run's files: {error.strerror or error}")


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
        except OSError as error:
            raise run_files_error(path, error) from error
    raise FileExistsError(f"cannot create a new run directory under {root}")


def used_run_file(directory: Path) -> Path | None:
    """The first run file (`RUN_FILES`, a regular file) in `directory` or in its `NODE_FOLDERS`:
    what shows that the folder holds a run already; None if there is none."""
    for folder in (directory, *(directory / node for node in NODE_FOLDERS)):
        for name in RUN_FILES:
            try:
                if (folder / name).is_file():
                    return folder / name
            except OSError:  # not to be looked into: writing there says why
                continue
    return None


def refuse_used_out(out) -> None:
    """LkfmuError when the folder `out` (a --out) holds a run already: a second run would mix
    its files with the first's (an empty or new folder, or none given, is fine)."""
    found = used_run_file(Path(out)) if out else None
    if found:
        raise LkfmuError(f"{out}: holds a run already ({found.relative_to(out)}); use a new --out")


def run_directory(out, name: str, root: Path = DEFAULT_ROOT) -> tuple[Path, bool]:
    """The run directory, made here: `out` (refused if it holds a run already), or a new one
    NAME-... under `root` when `out` is empty; and whether it is new (else `out` named an
    existing folder)."""
    if not out:
        return new_run_directory(root, name), True
    refuse_used_out(out)
    directory = Path(out)
    created = not directory.exists()
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise run_files_error(directory, error) from error
    return directory, created


def scenario_text(scenario) -> str:
    """The text of `scenario.toml`: the source file's text (its comments kept) where the
    scenario is the file's; else, where the run overrode values (`lkfmu run --stop-time`,
    `--step`: harness.cosim.with_overrides) or the file names its track above its folder, the
    file's tables with the run's values (the track by its whole path), a comment at the top
    naming them; a scenario without a file: its data. A track below the file's folder is
    copied beside it (`copy_track`)."""
    import tomli_w

    source = Path(scenario.source)
    if not source.is_file():
        return tomli_w.dumps(scenario.data)
    text = source.read_text()
    tables = scenario_tables(text, scenario.source)
    as_filed = scenario_from_data(copy.deepcopy(tables), scenario.source, source.parent).data
    overridden = list(_differences(as_filed, scenario.data))
    track = _track(scenario)
    if track and not track[1]:  # not to be copied beside scenario.toml: named by its whole path
        overridden.append((("road", "track"), str(track[0])))
    if not overridden:
        return text
    for keys, value in overridden:
        table = tables
        for key in keys[:-1]:
            table = table.setdefault(key, {})
        table[keys[-1]] = value
    names = ", ".join(".".join(keys) for keys, _ in overridden)
    head = f"# {scenario.source!r} as this run used it: {names} set to the run's (the file's comments left out)"
    return f"{head}\n{tomli_w.dumps(tables, multiline_strings=True)}"  # the name by repr: no control character


def _track(scenario) -> tuple[Path, Path | None] | None:
    """A track road's CSV as the scenario file names it relative to its folder: the file, and
    that name where a copy can take it in a run directory (inside, as tracks/NAME.csv is; None
    for one above the folder or named as a run file); None for other roads and a track named by
    its whole path."""
    name = Path(scenario.data["road"]["track"] or "")
    if scenario.data["road"]["type"] != "track" or name.is_absolute() or not Path(scenario.source).is_file():
        return None
    inside = ".." not in name.parts and name.parts[0] not in RUN_FILES + NODE_FOLDERS
    return (Path(scenario.source).parent / name).resolve(), name if inside else None


def copy_track(directory: Path, scenario) -> None:
    """The track CSV the scenario file names relative to its folder, copied to the same name in
    the run directory: its scenario.toml then runs from there as the source did."""
    import shutil

    track = _track(scenario)
    if track and track[1]:
        target = directory / track[1]
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(track[0], target)
        except OSError as error:
            raise run_files_error(target, error) from error


def _differences(before: dict, after: dict, keys: tuple = ()):
    """(keys, value) of every value of `after` that `before` lacks or holds otherwise, tables
    compared key by key (lists whole)."""
    for key, value in after.items():
        if isinstance(value, dict) and isinstance(before.get(key), dict):
            yield from _differences(before[key], value, (*keys, key))
        elif key not in before or before[key] != value:
            yield (*keys, key), value


_INTEGERS = [STEP_COLUMNS.index(name) for name in ("sample", "lane_departure_warning", "collision_warning")]
_INTEGER_COLUMNS = np.isin(np.arange(len(STEP_COLUMNS)), _INTEGERS)
_BARE = re.compile(r"[\w.+-]+\Z", re.ASCII)  # text that csv.writer writes unquoted and orjson as it is


def csv_lines(rows: np.ndarray) -> str:
    """The CSV lines of step rows (n, STEP_COLUMNS), byte for byte as csv.writer writes the row
    dicts (floats as repr, the sample and the warnings as integers), formatted in C: orjson
    writes the array with the shortest round-trip digits (repr's), `csv_layout` puts them in
    repr's layout (lkfmu.reprtext); nan and inf, orjson's null, are replaced by repr's text (all
    in one pass where every one is inf)."""
    if not len(rows):
        return ""
    if not COMPILED:
        return _repr_lines(rows)
    text = csv_layout(orjson.dumps(np.ascontiguousarray(rows), option=orjson.OPT_SERIALIZE_NUMPY), _INTEGER_COLUMNS)
    finite = np.isfinite(rows)
    if finite.all():
        return text
    if np.isposinf(rows[~finite]).all():  # the common case: TLC, TTC, clearances inf, no nan
        return text.replace("null", "inf")
    parts = text.split("null")
    texts = map(repr, rows[~finite].tolist())  # row by row, as the nulls come
    return "".join(itertools.chain.from_iterable(zip(parts, texts))) + parts[-1]


def _repr_lines(rows: np.ndarray) -> str:
    """`csv_lines` without compiled code: orjson's text where it is repr's (|x| in [1e-4, 1e16)
    or 0), the other values (and inf, nan) and the integers in as nan (orjson's null) and
    replaced by their text, repr's and str's."""
    magnitude = np.abs(rows)
    spelled = ~(((magnitude >= 1e-4) & (magnitude < 1e16)) | (rows == 0))
    spelled[:, _INTEGERS] = True
    values, columns = rows[spelled], np.nonzero(spelled)[1]
    integer, finite = np.isin(columns, _INTEGERS), np.isfinite(values)
    texts = np.where(np.isnan(values), "nan", np.where(values > 0, "inf", "-inf")).astype(object)  # repr's
    texts[integer] = list(map(str, values[integer].astype(np.int64).tolist()))
    spelled_floats = finite & ~integer
    texts[spelled_floats] = list(map(repr, values[spelled_floats].tolist()))
    text = orjson.dumps(np.where(spelled, np.nan, rows), option=orjson.OPT_SERIALIZE_NUMPY).decode()
    parts = text[2:-2].replace("],[", "\r\n").split("null")  # [[...],[...]]: the lines, split at each null
    return "".join(itertools.chain.from_iterable(zip(parts, texts.tolist()))) + parts[-1] + "\r\n"


def csv_text(cells: list[list]) -> str:
    """The CSV lines of rows of cells (floats, integers, booleans as 0/1, plain words), byte for
    byte csv.writer's, formatted as `csv_lines` does (column by column where each column holds
    one kind, as a run's sample rows do: `_columns_text`); rows holding anything else go through
    csv.writer itself. The lists are changed."""
    if COMPILED and cells:
        text = _columns_text(cells)
        if text is not None:
            return text
    for row in cells:
        for j, value in enumerate(row):
            kind = type(value)
            if kind is float:
                if not (1e-4 <= abs(value) < 1e16 or value == 0.0):
                    row[j] = repr(value)
            elif kind is bool:
                row[j] = int(value)
            elif not (kind is int and -2**63 <= value < 2**63 or kind is str and _BARE.match(value)):
                text = io.StringIO()
                csv.writer(text).writerows([int(v) if type(v) is bool else v for v in row] for row in cells)
                return text.getvalue()
    return _joined(cells)


_INTEGER_KINDS = ({int}, {bool}, {int, bool})
_EXACT = 10**15  # integers below this are exact doubles that orjson writes without an exponent


def _columns_text(cells: list[list]) -> str | None:
    """`csv_text` of rows of equal length whose every column holds floats only, integers (or
    booleans) below `_EXACT` only or plain words only: the numbers as one float array through
    `csv_layout`, the words (and nan, inf) put in at orjson's nulls; None for other rows."""
    columns = list(zip(*cells))
    if not columns or set(map(len, cells)) != {len(columns)}:
        return None
    integers, words = np.zeros(len(columns), dtype=bool), set()
    for j, column in enumerate(columns):
        kinds = set(map(type, column))
        if kinds in _INTEGER_KINDS:
            if not (-_EXACT < min(column) and max(column) < _EXACT):
                return None
            integers[j] = True
        elif kinds == {str}:
            if not all(map(_BARE.match, column)):
                return None
            words.add(j)
        elif kinds != {float}:
            return None
    numbers = [j for j in range(len(columns)) if j not in words]
    values = np.full((len(cells), len(columns)), math.nan)
    values[:, numbers] = np.array([columns[j] for j in numbers], dtype=float).T
    text = csv_layout(orjson.dumps(values, option=orjson.OPT_SERIALIZE_NUMPY), integers)
    finite = np.isfinite(values)
    if finite.all():
        return text
    texts = [cells[i][j] if j in words else repr(cells[i][j]) for i, j in zip(*(a.tolist() for a in np.nonzero(~finite)))]
    parts = text.split("null")  # row by row, as the nulls come
    return "".join(itertools.chain.from_iterable(zip(parts, texts))) + parts[-1]


def _joined(cells: list[list]) -> str:
    """Rows of floats, integers and strings (words, the floats spelled by repr) as CSV lines."""
    text = orjson.dumps(cells).decode()  # [[...],[...]], the strings quoted
    return text[2:-2].replace("],[", "\r\n").replace('"', "") + "\r\n" if cells else ""


_SAMPLE_CELLS = operator.itemgetter(*SAMPLE_COLUMNS)
WRITE_INTERVAL = 0.1  # s of wall time: the longest the rows wait before they are written
TEXT_ROWS = 128  # step rows a text is made of: its buffers (60-90 KB) stay below glibc's mmap threshold (128 KiB)
# and are reused from the heap; those of 2,000 rows (1-3 MB) are mapped afresh each time, a page fault every 4 KiB
# (about 600, 3 ms of system time here), more than the 16 calls cost


class RunFiles:
    """A trace sink that streams the run's rows into its directory: they are kept and written
    as a block when `WRITE_INTERVAL` has passed since the last, before an event is written and
    when the files are flushed or closed. A block of step rows is kept as given (its array must
    not change after `add_steps`)."""

    def __init__(self, directory: Path, scenario_text: str):
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            (self.directory / "scenario.toml").write_text(scenario_text)
        except OSError as error:
            raise run_files_error(self.directory, error) from error
        self._steps = self._open("timeseries.csv", STEP_COLUMNS)
        self._samples = self._open("samples.csv", SAMPLE_COLUMNS)
        self._events = self._open("events.log")
        self._step_blocks = []  # step rows not yet written
        self._sample_rows = []  # sample rows' cells not yet written
        self._due = clock.monotonic() + WRITE_INTERVAL
        self.started = False  # whether the run has handed over an event or rows

    def _open(self, name: str, columns: tuple = ()):
        try:
            handle = open(self.directory / name, "wb", buffering=0)
        except OSError as error:
            raise run_files_error(self.directory / name, error) from error
        if columns:
            header = io.StringIO()
            csv.writer(header).writerow(columns)
            _write(handle, header.getvalue())
        return handle

    def add_steps(self, rows: np.ndarray) -> None:
        self.started = True
        self._step_blocks.append(rows)
        if clock.monotonic() >= self._due:
            self.flush()

    def add_samples(self, rows: list[dict]) -> None:
        self.started = True
        self._sample_rows += [list(_SAMPLE_CELLS(row)) for row in rows]
        if clock.monotonic() >= self._due:
            self.flush()

    def event(self, time: float, level: str, text: str) -> None:
        self.started = True
        self.flush()  # the rows up to the event first
        _write(self._events, f"{time:10.6f} {level.upper():5s} {text}\n")

    def flush(self) -> None:
        """Write the rows kept (whole lines; the step rows a text of `TEXT_ROWS` rows at a time)."""
        while self._step_blocks:  # rows are let go once their text is made (a signal may come in between)
            block = self._step_blocks[0]
            text = csv_lines(block[:TEXT_ROWS])
            if len(block) > TEXT_ROWS:
                self._step_blocks[0] = block[TEXT_ROWS:]
            else:
                del self._step_blocks[0]
            _write(self._steps, text)
        if self._sample_rows:
            text = csv_text(self._sample_rows)
            self._sample_rows = []
            _write(self._samples, text)
        self._due = clock.monotonic() + WRITE_INTERVAL

    def close(self) -> None:
        try:
            if not self._steps.closed:
                self.flush()
        finally:
            for handle in (self._steps, self._samples, self._events):
                handle.close()


def _write(handle, text: str) -> None:
    """All of `text` to an unbuffered file (a short write is continued)."""
    data = memoryview(text.encode())
    try:
        while data:
            data = data[os.write(handle.fileno(), data):]
    except OSError as error:
        raise run_files_error(handle.name, error) from error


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
