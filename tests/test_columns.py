"""The compact column table the trace keeps its rows in: it reads back exactly what was
appended (by column, by row, iterated), across blocks on disk and the rows still in memory."""

import numpy as np

from lkfmu.columns import BOOL, CHUNK_ROWS, INT, STR, ColumnTable
from lkfmu.trace import Trace


def test_a_table_reads_back_every_row_and_column_exactly(rng):
    n = 2 * CHUNK_ROWS + 123  # two blocks on disk and a partial one in memory
    rows = [{"time": float(t), "sample": int(k), "flag": bool(k % 3 == 0), "status": ("a", "bb", "c")[k % 3],
             "value": float(v)}
            for k, (t, v) in enumerate(zip(np.cumsum(rng.uniform(0, 1e-3, n)), rng.normal(size=n) * 1e6))]
    rows[5]["value"] = float("inf")
    table = ColumnTable(("time", "sample", "flag", "status", "value"),
                        {"sample": INT, "flag": BOOL, "status": STR})
    for row in rows:
        table.append(row)
    assert len(table) == n
    for name in rows[0]:
        expected = np.array([row[name] for row in rows])
        got = table.column(name)
        assert got.dtype.kind == expected.dtype.kind or name == "status"
        assert list(got) == list(expected), name
    assert list(table) == rows
    assert table[-1] == rows[-1] and table[CHUNK_ROWS + 7] == rows[CHUNK_ROWS + 7] and table[0] == rows[0]
    table.close()
    assert len(table) == 0


def test_the_trace_counts_its_rows():
    from lkfmu.scenario import parse_scenario
    from lkfmu.simulation import run_closed_loop
    from test_scenario import MINIMAL

    result = run_closed_loop(parse_scenario(MINIMAL.replace("t_end = 1.0", "t_end = 5.0")))
    trace = result.trace
    assert trace.n_steps == len(trace.steps) == len(trace.column("time")) > CHUNK_ROWS
    assert trace.n_samples == len(trace.samples) == len(trace.column("dt", "samples"))
    assert isinstance(trace, Trace) and trace.steps[-1]["time"] == trace.column("time")[-1]
