"""Check that `lkfmu simulate` records the same run.rrd as another checkout, read back through
rerun's dataframe API (rerun.chunk's `ChunkStore.reader`, which needs the datafusion package).

    python benchmarks/recording_identity.py --reference TREE [--folder DIR] [NAME ...]

Default: table3, table4, table4_mpc. Compared: the recording's tables on the `step` and
`sim_time` indexes and its static one (every entity's components; rows in index order), and the
stored layout (its static and `blueprint` tables), with what differs from run to run taken out:
`log_time` (the wall clock), `log_tick` and the recording's start time, the wall and controller times in the evaluation's text,
and the layout's container and view ids (random), named by their place under the root container
instead. Exit 1 naming the columns that differ.
"""

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
DEFAULT = ("table3", "table4", "table4_mpc")
RUN_CLOCKS = ("log_time", "log_tick", "RecordingInfo")  # the wall clock, the log calls, the start
RUN_FIGURES = ("wall_time", "real_time_factor", "controller_time_ms")  # the evaluation's, in metrics
_ID = re.compile(r"(container|view)/[0-9a-f-]{36}")


def simulate(tree: Path, scenario: str, out: Path) -> Path:
    """`lkfmu simulate` of `tree` into `out`, made anew (a --folder given again holds the runs before)."""
    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "PYTHONPATH": str(tree)}
    subprocess.run([sys.executable, "-m", "harness.cli", "simulate", scenario, "--out", str(out), "--quiet"],
                   env=env, check=True, capture_output=True, cwd=out.parent)
    return out / "run.rrd"


def _timeless_evaluation(text: str) -> str:
    """The evaluation's text without the run's wall and controller times."""
    head, _, document = text.partition("```json\n")
    head = "\n".join(line for line in head.splitlines()
                     if "simulated in" not in line and "controller time median" not in line)
    evaluation = json.loads(document.removesuffix("\n```"))
    for key in RUN_FIGURES:
        (evaluation.get("metrics") or {}).pop(key, None)
    (evaluation.get("recording") or {}).pop("recording_id", None)
    return head + json.dumps(evaluation, sort_keys=True)


def _values(column) -> list:
    """A column's values, durations as integer nanoseconds."""
    import pyarrow as pa

    return (column.cast(pa.int64()) if pa.types.is_duration(column.type) else column).to_pylist()


def _table(store, index) -> dict:
    """{column: values in index order} of one of the store's dataframe views."""
    table = store.reader(index).to_arrow_table()
    if index is not None:
        table = table.sort_by([(index, "ascending")])
    columns = {name: _values(table.column(name)) for name in table.column_names
               if name.split(":")[0] not in RUN_CLOCKS}
    for name in columns:
        if name.startswith("/evaluation:TextDocument:text"):
            columns[name] = [None if cell is None else [_timeless_evaluation(text) for text in cell]
                             for cell in columns[name]]
    return columns


def _named_ids(columns: dict) -> dict:
    """The layout's columns with each container's and view's id replaced by its place in the
    container tree ("root", "root.0", "root.0.1", ...)."""
    names, contents = {}, {}
    for name, values in columns.items():
        if name.endswith(":ContainerBlueprint:contents"):
            contents[name.split(":")[0].lstrip("/")] = values[-1]
        if name.endswith(":ViewportBlueprint:root_container"):
            names[f"container/{uuid.UUID(bytes=bytes(values[-1][0]))}"] = "root"
    pending = list(names.items())
    while pending:
        path, label = pending.pop()
        for k, child in enumerate(contents.get(path) or []):
            names[child] = f"{label}.{k}"
            pending.append((child, f"{label}.{k}"))

    def rename(value):
        if isinstance(value, str):
            return _ID.sub(lambda m: names.get(m.group(0), m.group(0)), value)
        if isinstance(value, list):
            return [rename(v) for v in value]
        if isinstance(value, dict):
            return {k: rename(v) for k, v in value.items()}
        return value

    found = {rename(name): rename(values) for name, values in columns.items()}
    found["/viewport:ViewportBlueprint:root_container"] = "root"  # its id, as 16 bytes
    return found


def _rows(reader) -> dict:
    """{entity: every row logged to it, static or not, as text, sorted}: what the index views
    could merge (rows at one index value) and how the rows were cut into chunks left aside."""
    rows = {}
    for chunk in reader.stream():
        table = chunk.to_record_batch()
        names = [name for name in table.column_names if name.split(":")[0] not in (*RUN_CLOCKS, "rerun.controls.RowId")]
        columns = [_values(table.column(name)) for name in names]
        if str(chunk.entity_path) == "/evaluation":
            columns = [[None if cell is None else [_timeless_evaluation(t) for t in cell] for cell in values]
                       if name == "TextDocument:text" else values for name, values in zip(names, columns)]
        rows.setdefault(str(chunk.entity_path), []).extend(
            json.dumps(dict(zip(names, row)), sort_keys=True) for row in zip(*columns))
    return {entity: sorted(found) for entity, found in rows.items()}


def contents(path: Path) -> dict:
    """{table: {column: values}} of a recording and its stored layout."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    recording = reader.stream().collect()
    found = {f"recording[{index}]": _table(recording, index) for index in ("step", "sim_time", None)}
    found["rows"] = _rows(reader)
    (store,) = reader.blueprints()
    layout = reader.stream(store=store).collect()
    for index in ("blueprint", None):
        found[f"layout[{index}]"] = _named_ids(_table(layout, index))
    return found


def differences(ours: dict, theirs: dict) -> list[str]:
    found = []
    for table in ours.keys() | theirs.keys():
        a, b = ours.get(table, {}), theirs.get(table, {})
        found += [f"{table} {name}" for name in sorted(a.keys() | b.keys()) if a.get(name) != b.get(name)]
    return found


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*", default=DEFAULT)
    parser.add_argument("--reference", required=True, type=Path)
    parser.add_argument("--folder", type=Path)
    args = parser.parse_args()
    folder = args.folder or Path(tempfile.mkdtemp(prefix="lkfmu_recording_identity_"))
    folder.mkdir(parents=True, exist_ok=True)
    differing = []
    for name in args.names:
        ours = contents(simulate(HERE, name, folder / f"{name}-ours"))
        found = differences(ours, contents(simulate(args.reference.resolve(), name, folder / f"{name}-ref")))
        rows = sum(len(entity) for entity in ours["rows"].values())
        print(f"{name:20s} {sum(map(len, ours.values())):5d} columns {rows:7d} rows  "
              f"{'identical' if not found else f'{len(found)} columns differ:'}", flush=True)
        for column in found[:20]:
            print(f"    {column}")
        differing += [name] if found else []
    print(f"{len(args.names) - len(differing)} of {len(args.names)} recordings identical; files in {folder}")
    sys.exit(1 if differing else 0)

if __name__ == "__main__":
    main()
