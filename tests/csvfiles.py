"""Reading back the CSV files a run or a sweep writes (timeseries.csv, samples.csv, results.csv)."""

import csv
from pathlib import Path


def read_rows(path: Path) -> list[dict]:
    """The rows of a CSV file with a header line, each a dict of strings by column name."""
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))
