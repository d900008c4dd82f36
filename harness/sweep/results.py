"""A sweep's results: one row per case in `results.csv` and `results.parquet`, written as cases
finish.

`results.csv` is the journal: each row is appended and flushed as its case finishes, so a sweep
that is stopped or crashes keeps every finished case (a crash mid-line leaves a torn line, which
`--resume` leaves out and runs again; it never shortens the file). `results.parquet` is rewritten from all rows into a temporary
file and renamed over the old one (atomic on POSIX), at most every few seconds and when the
sweep ends, so it is always a complete file, never more than those seconds behind the journal.
Rows are keyed by case id: a case already written is never written again (Dask may run a task
twice when a worker dies).
"""

import csv
import json
import os
import time
from contextlib import contextmanager
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from lkfmu.errors import LkfmuError, clip

CSV_NAME, PARQUET_NAME = "results.csv", "results.parquet"
METADATA_KEY = b"lkfmu.sweep"

# the figures of a row (after case_id and the varied fields), with their types
FIGURES = {
    "status": pa.string(),  # the run's status (completed, model_domain_error), or "error" when the case raised
    "success": pa.bool_(),  # the engineering verdict (evaluation.json "success")
    "failed_checks": pa.string(),  # the verdict's checks that failed, comma-separated (null if none)
    "paper_table_success": pa.bool_(),  # the paper's table, all five rows (Tables 5-6)
    "vehicle_motion": pa.bool_(),  # the paper table's Vehicle Motion row
    "rms_deviation": pa.float64(),  # m, RMS over time of the deviation from the ideal line
    "max_deviation": pa.float64(),  # m
    "final_deviation": pa.float64(),  # m
    "max_lane_exceedance": pa.float64(),  # m, the footprint beyond the lane edge
    "max_cog_offset": pa.float64(),  # m, the CoG from the centre line
    "min_clearance": pa.float64(),  # m, to the obstacle boxes (null: no obstacle)
    "front_slip_peak": pa.float64(),  # rad, largest |alpha_front|
    "rear_slip_peak": pa.float64(),  # rad, largest |alpha_rear|
    "final_speed": pa.float64(),  # m/s
    "samples": pa.int64(),  # controller samples
    "time_per_sample_ms": pa.float64(),  # controller time per sample, median
    "time_per_sample_p99_ms": pa.float64(),
    "wall_time": pa.float64(),  # s, the case on its worker: validation, run and evaluation
    "error": pa.string(),  # what a case that raised raised
}


def row_from_evaluation(evaluation: dict) -> dict:
    """A row's figures from a run's evaluation (`lkfmu.evaluation.evaluate`); the one place that
    knows the evaluation's layout. `wall_time` and `error` are the runner's."""
    metrics = evaluation["metrics"] or {}
    table = {row["test"]: row for row in evaluation["paper_table"]}

    def peak(test):
        value = table[test]["value"]
        return None if value is None else max(abs(v) for v in value)

    timing = metrics.get("controller_time_ms") or {}
    checks = (evaluation.get("verdict") or {}).get("checks", [])
    return {
        "status": evaluation["status"], "success": evaluation["success"],
        "failed_checks": ",".join(check["check"] for check in checks if not check["success"]) or None,
        "paper_table_success": evaluation["paper_table_success"],
        "vehicle_motion": table["Vehicle Motion"]["success"],
        "rms_deviation": metrics.get("rms_lateral_deviation"),
        "max_deviation": metrics.get("max_lateral_deviation"),
        "final_deviation": metrics.get("final_lateral_deviation"),
        "max_lane_exceedance": metrics.get("max_lane_exceedance"),
        "max_cog_offset": metrics.get("max_cog_offset"),
        "min_clearance": metrics.get("min_obstacle_clearance"),
        "front_slip_peak": peak("Front Slip Angle"), "rear_slip_peak": peak("Rear Slip Angle"),
        "final_speed": metrics.get("final_speed"), "samples": metrics.get("samples"),
        "time_per_sample_ms": timing.get("median"), "time_per_sample_p99_ms": timing.get("p99"),
    }


def error_row(error: BaseException) -> dict:
    """The figures of a case that raised: the error's text, the rest empty."""
    return {**{name: None for name in FIGURES}, "status": "error", "success": False,
            "error": f"{type(error).__name__}: {error}"}


def _field_type(values) -> pa.DataType:
    if all(isinstance(v, bool) for v in values):
        return pa.bool_()
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return pa.int64()
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return pa.float64()
    return pa.string()


def results_schema(sweep) -> pa.Schema:
    """case_id, the varied fields (by dotted path) and the figures; the sweep's name and fields in
    the schema's metadata."""
    fields = [pa.field("case_id", pa.string(), nullable=False)]
    fields += [pa.field(path, _field_type([case.values[path] for case in sweep.cases])) for path in sweep.fields]
    fields += [pa.field(name, kind) for name, kind in FIGURES.items()]
    meta = {"name": sweep.name, "fields": list(sweep.fields), "design": sweep.design, "context": sweep.context}
    return pa.schema(fields, metadata={METADATA_KEY: json.dumps(meta).encode()})


def _cell(value):
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return " ".join(value.splitlines())  # a row is one line: a torn one is found by its line
    return repr(value) if isinstance(value, float) else value


def _parse(kind: pa.DataType, text: str):
    """A cell's value; ValueError for a cell that is not one of its type (torn by a crash)."""
    if text == "":
        return None
    if kind == pa.bool_():
        if text not in ("true", "false"):
            raise ValueError(f"not a boolean: {text!r}")
        return text == "true"
    if kind == pa.int64():
        return int(text)
    if kind == pa.float64():
        return float(text)
    return text


@contextmanager
def sweep_file(path: Path):
    """Around the writing of a sweep's file: an OSError (a folder in its place, a full disk) as
    an LkfmuError naming it."""
    try:
        yield
    except OSError as error:
        raise LkfmuError(f"{path}: cannot write the sweep's files ({error.strerror or error})") from error


class ResultsWriter:
    """Appends rows to results.csv as they come, keeps results.parquet complete; one row per case."""

    def __init__(self, directory: Path, schema: pa.Schema, rows: list[dict] | None = None,
                 parquet_interval: float = 5.0):
        """`rows`: those a resume read from the folder's results.csv (`read_journal`), appended
        to; None: a new results.csv."""
        resume = rows is not None
        self.directory = Path(directory)
        self.schema = schema
        self.columns = schema.names
        self.parquet_interval = parquet_interval
        self.rows = list(rows or [])
        self.written = {row["case_id"] for row in self.rows}
        with sweep_file(self.directory / CSV_NAME):
            self._handle = open(self.directory / CSV_NAME, "a" if resume else "w", newline="")
            if resume and self._handle.tell() and not _ends_a_line(self.directory / CSV_NAME):
                self._handle.write("\n")  # after a torn last line: the next row starts a line of its own
            self._csv = csv.writer(self._handle)
            if not self.rows and self._handle.tell() == 0:
                self._csv.writerow(self.columns)
                self._handle.flush()
        self.write_parquet()

    def add(self, row: dict) -> bool:
        """Write a case's row; False (and nothing written) if that case has a row already."""
        if row["case_id"] in self.written:
            return False
        self.written.add(row["case_id"])
        self.rows.append(row)
        with sweep_file(self.directory / CSV_NAME):
            self._csv.writerow([_cell(row.get(name)) for name in self.columns])
            self._handle.flush()
        if time.monotonic() - self._parquet_at >= self.parquet_interval:
            self.write_parquet()
        return True

    def write_parquet(self) -> None:
        table = pa.Table.from_pylist(self.rows, schema=self.schema)
        temporary = self.directory / (PARQUET_NAME + ".tmp")
        with sweep_file(self.directory / PARQUET_NAME):
            pq.write_table(table, temporary)
            os.replace(temporary, self.directory / PARQUET_NAME)
        self._parquet_at = time.monotonic()

    def close(self) -> None:
        self._handle.close()
        self.write_parquet()


def _ends_a_line(path: Path) -> bool:
    with open(path, "rb") as handle:
        handle.seek(-1, os.SEEK_END)
        return handle.read(1) == b"\n"


def read_journal(path: Path, schema: pa.Schema) -> list[dict]:
    """The whole rows of a results.csv, the first per case. A line that is not a whole row (torn
    by a crash: too few cells, a number or word cut mid-way, a case that raised without its error)
    is left out, so that its case runs again; the file is never shortened, and a torn header is
    refused with the file as it was. An error text cut inside is kept as far as it goes (it is
    the last cell: nothing after it tells)."""
    if not path.is_file() or path.stat().st_size == 0:
        return []
    lines = path.read_bytes().decode("utf-8", errors="replace").splitlines()
    header = next(csv.reader(lines[:1]), None)
    if header != schema.names:
        raise LkfmuError(f"{path}: its columns {header} are not this sweep's {schema.names}: "
                         f"resume only the sweep that wrote it")
    rows, seen = [], set()
    for line in lines[1:]:
        cells = next(csv.reader([line]), [])
        if len(cells) != len(schema.names):
            continue
        try:
            row = {field.name: _parse(field.type, cell) for field, cell in zip(schema, cells)}
        except ValueError:
            continue
        if (row["status"] == "error") != bool(row["error"]):  # a case that raised has its error: cut off
            continue
        if row["case_id"] and row["case_id"] not in seen:
            seen.add(row["case_id"])
            rows.append(row)
    return rows


def read_results(path) -> tuple[pa.Table, dict]:
    """A sweep's results (its folder, results.parquet or results.csv) and the sweep's metadata."""
    path = Path(path)
    if path.is_dir():
        path = path / PARQUET_NAME
    if not path.is_file():
        raise LkfmuError(f"{path}: no such results file (give a sweep folder or its {PARQUET_NAME})")
    parquet = path.with_name(PARQUET_NAME) if path.suffix == ".csv" else path
    try:
        if parquet is path:
            table = pq.read_table(path)
        else:
            schema = pq.read_schema(parquet)
            table = pa.Table.from_pylist(read_journal(path, schema), schema=schema)
    except (pa.ArrowException, OSError) as error:  # not Parquet, or cut short
        raise LkfmuError(f"{parquet}: not a readable Parquet file ({clip(' '.join(str(error).split()))})") from error
    try:
        meta = json.loads((table.schema.metadata or {})[METADATA_KEY])
    except (KeyError, ValueError):
        meta = None
    if not (isinstance(meta, dict) and isinstance(meta.get("name"), str) and isinstance(meta.get("fields"), list)
            and meta["fields"] and all(isinstance(field, str) for field in meta["fields"])):
        raise LkfmuError(f"{path}: not a sweep's results (no {METADATA_KEY.decode()} metadata naming the sweep "
                         "and its fields)")
    missing = [name for name in (*meta["fields"], "success", "min_clearance") if name not in table.column_names]
    if missing:
        raise LkfmuError(f"{path}: a sweep's results without the column {', '.join(missing)}")
    return table, meta
