"""A table of fixed columns kept compactly, so that a run's memory stays flat however long it is.

The latest rows wait in a `RowBlock`, written a row at a time; every `CHUNK_ROWS` rows the
block goes to an anonymous temporary file (deleted when the table is closed or collected). A
column is read back
block by block; rows are rebuilt as dicts on demand. Integers (below 2^53), booleans and
strings (through a vocabulary) are stored as float64 codes and come back as their own types.
"""

import tempfile
from typing import Iterator

import numpy as np

CHUNK_ROWS = 4096  # rows per block on disk (about 0.7 MB of a 22-column table)
FLOAT, INT, BOOL, STR = float, int, bool, str


class RowBlock:
    """Rows of floats written one at a time into a preallocated block, column by column, so that
    no append stalls a paced loop (turning 4,096 rows of a list into an array at once took
    6-10 ms in the plant's 1 ms loop)."""

    def __init__(self, n_columns: int, capacity: int):
        self.values = np.empty((n_columns, capacity))
        self.count = 0

    def append(self, values) -> bool:
        """Store one row; True once the block is full."""
        self.values[:, self.count] = values
        self.count += 1
        return self.count == self.values.shape[1]

    def extend(self, rows: np.ndarray, when_full) -> None:
        """Store rows (n, columns), calling `when_full()` each time the block fills (it must
        empty the block)."""
        start = 0
        while start < len(rows):
            count = min(len(rows) - start, self.values.shape[1] - self.count)
            self.values[:, self.count:self.count + count] = rows[start:start + count].T
            self.count += count
            start += count
            if self.count == self.values.shape[1]:
                when_full()

    @property
    def filled(self) -> np.ndarray:
        """The rows stored so far, by column (a view)."""
        return self.values[:, :self.count]


class ColumnTable:
    """Rows with the given columns; `kinds` maps a column to INT, BOOL or STR (default FLOAT).

    Reads as a sequence of row dicts (`len`, indexing, iteration) and by column (`column`)."""

    def __init__(self, columns: tuple, kinds: dict | None = None):
        self.columns = tuple(columns)
        self.kinds = {name: (kinds or {}).get(name, FLOAT) for name in self.columns}
        self._index = {name: j for j, name in enumerate(self.columns)}
        self._codes = {name: {} for name, kind in self.kinds.items() if kind is STR}
        self._latest = RowBlock(len(self.columns), CHUNK_ROWS)  # the rows not yet on disk
        self._chunks = 0
        self._file = None

    def append(self, row: dict) -> None:
        values = [row[name] for name in self.columns]
        for name, codes in self._codes.items():
            j = self._index[name]
            values[j] = codes.setdefault(values[j], len(codes))
        if self._latest.append(values):
            self._spill()

    def extend(self, rows: np.ndarray) -> None:
        """Append rows (n, columns) of values in column order (a table without STR columns)."""
        if self._codes:
            raise TypeError("extend takes no STR columns")  # pragma: no cover - a caller's mistake
        self._latest.extend(rows, self._spill)

    def _spill(self) -> None:
        if self._file is None:
            self._file = tempfile.TemporaryFile(prefix="lkfmu-trace-")
        self._file.seek(0, 2)
        self._file.write(self._latest.values.tobytes())
        self._chunks += 1
        self._latest.count = 0

    def _block(self, k: int, j: int | None = None) -> np.ndarray:
        """Chunk k on disk: all columns (ncols, CHUNK_ROWS), or column j alone."""
        size = CHUNK_ROWS * 8
        first, count = (0, len(self.columns)) if j is None else (j, 1)
        self._file.seek((k * len(self.columns) + first) * size)
        data = np.frombuffer(self._file.read(count * size), dtype=float)
        return data.reshape(len(self.columns), CHUNK_ROWS) if j is None else data

    def __len__(self) -> int:
        return self._chunks * CHUNK_ROWS + self._latest.count

    def column(self, name: str) -> np.ndarray:
        """All values of one column, as an array of the column's kind."""
        j = self._index[name]
        parts = [self._block(k, j) for k in range(self._chunks)]
        parts.append(self._latest.filled[j].copy())
        return self._typed(name, np.concatenate(parts))

    def _typed(self, name: str, values: np.ndarray) -> np.ndarray:
        kind = self.kinds[name]
        if kind is BOOL:
            return values != 0
        if kind is INT:
            return values.astype(np.int64)
        if kind is STR:
            return np.array(list(self._codes[name]), dtype=object)[values.astype(np.int64)]
        return values

    def _words(self) -> dict:
        return {name: list(codes) for name, codes in self._codes.items()}

    def _row(self, values, words: dict) -> dict:
        out = {}
        for name, value in zip(self.columns, values):
            kind = self.kinds[name]
            out[name] = words[name][int(value)] if kind is STR else kind(value)
        return out

    def __getitem__(self, index: int) -> dict:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"row {index} of {n}")
        index %= n
        k, i = divmod(index, CHUNK_ROWS)
        return self._row((self._latest.values if k == self._chunks else self._block(k))[:, i], self._words())

    def __iter__(self) -> Iterator[dict]:
        words = self._words()
        for k in range(self._chunks):
            yield from (self._row(values, words) for values in self._block(k).T)
        yield from (self._row(values, words) for values in self._latest.filled.T.copy())

    def close(self) -> None:
        """Drop the rows on disk (the table is then empty)."""
        if self._file is not None:
            self._file.close()
            self._file = None
        self._chunks, self._latest.count = 0, 0
