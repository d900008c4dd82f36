"""Check that `lkfmu simulate` writes the same trace as another checkout: timeseries.csv and
events.log byte for byte, samples.csv in every column but solve_time.

    python benchmarks/trace_identity.py --reference TREE [--no-numba] [--jobs 2] [--folder DIR]
                                       [NAME|FILE ...]

Without names: every shipped scenario and tests/data's scenario files. `--no-numba` runs both
trees in plain Python (numba hidden, as tests/conftest.py hides it in the vcan guest). Exit 1
naming the files that differ.
"""

import argparse
import csv
import io
import os
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def simulate(tree: Path, scenario: str, out: Path, hidden: Path | None) -> None:
    path = str(tree) if hidden is None else f"{hidden}:{tree}"
    env = {**os.environ, "PYTHONPATH": path}
    subprocess.run([sys.executable, "-m", "harness.cli", "simulate", scenario, "--out", str(out),
                    "--no-recording", "--quiet"], env=env, check=False, capture_output=True, cwd=out.parent)


def _without_solve_time(path: Path) -> list:
    rows = list(csv.reader(io.StringIO(path.read_text())))
    drop = rows[0].index("solve_time")
    return [row[:drop] + row[drop + 1:] for row in rows]


def differences(ours: Path, theirs: Path) -> list[str]:
    found = []
    for name in ("timeseries.csv", "events.log", "samples.csv"):
        a, b = ours / name, theirs / name
        if not (a.exists() and b.exists()):
            found.append(f"{name} missing ({a.exists()}, {b.exists()})")
        elif name == "samples.csv":
            if _without_solve_time(a) != _without_solve_time(b):
                found.append(name)
        elif a.read_bytes() != b.read_bytes():
            found.append(name)
    return found


def check(name: str, reference: Path, folder: Path, hidden: Path | None) -> tuple[str, list[str], int]:
    label = Path(name).stem
    ours, theirs = folder / f"{label}-ours", folder / f"{label}-ref"
    shutil.rmtree(ours, ignore_errors=True)
    scenario = str(Path(name).resolve()) if name.endswith(".toml") else name
    simulate(HERE, scenario, ours, hidden)
    if not (theirs / "events.log").exists():  # kept from an earlier check in the same --folder
        simulate(reference, scenario, theirs, hidden)
    rows = max(0, len((ours / "timeseries.csv").read_text().splitlines()) - 1) if (ours / "timeseries.csv").exists() else 0
    return name, differences(ours, theirs), rows


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*")
    parser.add_argument("--reference", required=True, type=Path)
    parser.add_argument("--no-numba", action="store_true")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--folder", type=Path, help="work here, reusing the reference's runs found there")
    args = parser.parse_args()
    sys.path.insert(0, str(HERE))
    from lkfmu.scenario import shipped_scenarios

    names = args.names or [*shipped_scenarios(), *sorted(str(p) for p in (HERE / "tests" / "data").glob("*.toml"))]
    folder = args.folder or Path(tempfile.mkdtemp(prefix="lkfmu_identity_"))
    folder.mkdir(parents=True, exist_ok=True)
    hidden = None
    if args.no_numba:
        hidden = folder / "without_numba"
        (hidden / "numba").mkdir(parents=True, exist_ok=True)
        (hidden / "numba" / "__init__.py").write_text('raise ImportError("numba is hidden")\n')
    failed = 0
    with ThreadPoolExecutor(args.jobs) as pool:
        for name, found, rows in pool.map(lambda n: check(n, args.reference.resolve(), folder, hidden), names):
            print(f"{Path(name).stem:28s} {rows:7d} rows  {'DIFFERS: ' + ', '.join(found) if found else 'identical'}",
                  flush=True)
            failed += bool(found)
    print(f"{len(names) - failed} of {len(names)} identical ({'plain Python' if hidden else 'numba'}); files in {folder}")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
