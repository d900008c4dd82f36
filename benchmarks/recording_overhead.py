"""What recording costs: real-time factors of in-process runs with and without run.rrd.

    python benchmarks/recording_overhead.py [--repeat N] [--reference TREE] [SCENARIO ...]
                                            (default: every shipped one)

Pinned to one core. Both variants write the CSV files (RunFiles); the difference is the Rerun
recorder alone (medians of N interleaved pairs, after a warm-up of each). Besides the real-time
factors and the recording's share of a recorded run's wall time: the recording's cost per run in
ms of wall time and of the process's CPU time (all threads: rerun encodes and writes in its own),
which a host busy with other jobs inflates less, and the recorder alone (`alone`): one run's sink
calls (rows, samples, events) replayed into fresh recorders, each opened, fed and closed as in
the run, without the simulation's noise around it (medians of N after a warm-up; rerun's
encoder threads on the same core); the run files alone (`files`: the same calls replayed into
`RunFiles`); the controller's solve time in a recorded run (`ctl`); and `bound`, the largest
share of the run's wall time the controller could take were everything else free: ctl / (ctl +
alone + files), which no faster plant, risk or FMI path can raise (issue 21's targets: 70 % in
`lkfmu simulate`, 50 % in `lkfmu run`, which records the same files). Then rerun-sdk's own
floor: the recording's `entities` (every store's, the layout's too: each takes a chunk at
least), the wall time of saving that many static entities of one value each (`floor`), and
the bound were that the recording's whole cost and the files free: ctl / (ctl + floor). The target is a recording
cost of at most 20 % of a run's time. `--reference TREE` runs the same measurement on another checkout (e.g. main's) in a
subprocess, scenario by scenario in turn with this one, and prints both rows one above the other.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def timed(scenario, folder: Path, record: bool) -> tuple[float, float, float]:
    """Wall and CPU time of one run with its files (and the recording), their closing included,
    and the controller's solve time in it."""
    from harness.recording import RerunRecorder
    from harness.rundir import RunFiles
    from lkfmu.simulation import run_closed_loop

    files = RunFiles(folder, "")
    sinks = [files] + ([RerunRecorder(folder / "run.rrd", scenario, "")] if record else [])
    started, cpu = time.perf_counter(), time.process_time()
    result = run_closed_loop(scenario, sinks=sinks)
    for sink in sinks:
        sink.close()
    solve = float(result.trace.column("solve_time", "samples").sum())
    return time.perf_counter() - started, time.process_time() - cpu, solve


class _Calls:
    """A sink that keeps the calls it gets, to hand them to a recorder later."""

    def __init__(self):
        self.calls = []

    def add_steps(self, rows):
        self.calls.append(("add_steps", (np.array(rows),)))

    def add_samples(self, rows):
        self.calls.append(("add_samples", ([dict(row) for row in rows],)))

    def event(self, *args):
        self.calls.append(("event", args))

    def close(self):
        pass


def replayed(make_sink, calls: _Calls) -> tuple[float, float]:
    """Wall and CPU time of a sink made by `make_sink()` fed one run's sink calls, its close included."""
    started, cpu = time.perf_counter(), time.process_time()
    sink = make_sink()
    for method, args in calls.calls:
        getattr(sink, method)(*args)
    sink.close()
    return time.perf_counter() - started, time.process_time() - cpu


def measure(name: str, repeat: int) -> dict:
    """Median wall and CPU times of `repeat` interleaved pairs of runs, of the recorder alone and
    the run files alone, the controller's solve time, and rerun-sdk's floor for the recording's
    entities, in this process."""
    from harness.recording import RerunRecorder
    from harness.rundir import RunFiles
    from lkfmu.scenario import resolve_scenario
    from lkfmu.simulation import run_closed_loop

    scenario = resolve_scenario(name)
    root = Path(tempfile.mkdtemp(prefix="lkfmu_recording_"))
    timed(scenario, root / "warm-plain", False)
    timed(scenario, root / "warm", True)
    pairs = [(timed(scenario, root / f"p{k}", False), timed(scenario, root / f"r{k}", True))
             for k in range(repeat)]  # interleaved, so that drift hits both alike
    (plain, _, _), (recorded, _, controller) = np.median(pairs, axis=0)
    calls = _Calls()
    run_closed_loop(scenario, sinks=[calls])
    alone = [replayed(lambda: RerunRecorder(root / f"a{k}.rrd", scenario, ""), calls)
             for k in range(repeat + 1)][1:]  # after a warm-up
    files = [replayed(lambda: RunFiles(root / f"f{k}", ""), calls)[0] for k in range(repeat + 1)][1:]
    (alone, alone_cpu), files = np.median(alone, axis=0), float(np.median(files))
    entities = stored_entities(root / "a1.rrd")
    floor = float(np.median([least_recording(entities, root / f"e{k}.rrd") for k in range(repeat + 1)][1:]))
    return {"t_end": scenario.t_end, "plain": plain, "recorded": recorded,
            "cost_cpu": float(np.median([r[1] - p[1] for p, r in pairs])), "alone": alone, "alone_cpu": alone_cpu,
            "files": files, "controller": controller, "entities": entities, "floor": floor}


def stored_entities(path: Path) -> int:
    """The entities of every store of a .rrd file, the recording's and the layout's: each takes a
    chunk at least."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    return sum(len({str(chunk.entity_path) for chunk in reader.stream(store=store)})
               for store in reader.recordings() + reader.blueprints())


def least_recording(entities: int, path: Path) -> float:
    """Wall time of rerun-sdk saving a file of `entities` static entities of one value each: about
    the least a recording of that many entities can cost (a chunk each, the fewest bytes)."""
    import rerun as rr

    started = time.perf_counter()
    stream = rr.RecordingStream("floor")
    stream.save(path)
    for k in range(entities):
        stream.log(f"e/{k}", rr.Scalars([float(k)]), static=True)
    stream.disconnect()
    return time.perf_counter() - started


def _row(label: str, figures: dict) -> str:
    plain, recorded = figures["plain"], figures["recorded"]
    return (f"{label:22s}{figures['t_end'] / plain:11.2f}{figures['t_end'] / recorded:14.2f}"
            f"{(recorded - plain) * 1e3:12.1f}{figures['cost_cpu'] * 1e3:10.1f}{(recorded - plain) / recorded:9.1%}"
            f"{figures['alone'] * 1e3:10.1f}{figures['alone_cpu'] * 1e3:10.1f}{figures['files'] * 1e3:10.1f}"
            f"{figures['controller'] * 1e3:10.1f}{_share(figures, figures['alone'] + figures['files']):8.0%}"
            f"{figures['entities']:9d}{figures['floor'] * 1e3:10.1f}{_share(figures, figures['floor']):8.0%}")


def _share(figures: dict, besides: float) -> float:
    """The controller's share of a run's wall time were nothing but its solves and `besides` s to pay."""
    return figures["controller"] / (figures["controller"] + besides)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--reference", metavar="TREE", help="also measure this checkout (rows marked ref)")
    parser.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one scenario's figures
    parser.add_argument("scenario", nargs="*", help="shipped scenario names (default: all)")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    if args.json:
        print(json.dumps(measure(args.scenario[0], args.repeat)))
        return
    from lkfmu.scenario import shipped_scenarios

    print(f"one core, medians of {args.repeat} interleaved pairs; cost = recorded - plain run, "
          f"share = cost / recorded run (wall time)")
    print(f"{'scenario':22s}{'RTF plain':>11s}{'RTF recorded':>14s}{'cost ms':>12s}{'cpu ms':>10s}{'share':>9s}"
          f"{'alone ms':>10s}{'cpu ms':>10s}{'files ms':>10s}{'ctl ms':>10s}{'bound':>8s}"
          f"{'entities':>9s}{'floor ms':>10s}{'bound':>8s}")
    totals = {"ref": [0.0, 0.0], "": [0.0, 0.0]}
    for name in args.scenario or shipped_scenarios():
        rows = []
        if args.reference:
            command = [sys.executable, __file__, "--json", "--repeat", str(args.repeat), name]
            env = {**os.environ, "PYTHONPATH": str(Path(args.reference).resolve())}
            output = subprocess.run(command, env=env, check=True, capture_output=True, text=True).stdout
            rows.append(("ref", json.loads(output.splitlines()[-1])))
        rows.append(("", measure(name, args.repeat)))
        for tag, figures in rows:
            totals[tag][0] += figures["plain"]
            totals[tag][1] += figures["recorded"]
            print(_row(f"{name} ({tag})" if tag else name, figures), flush=True)
    for tag, (plain, recorded) in totals.items():
        if recorded:
            print(f"{'all' + (f' ({tag})' if tag else ''):22s}{'':25s}{(recorded - plain) * 1e3:12.1f}{'':10s}"
                  f"{(recorded - plain) / recorded:9.1%}")


if __name__ == "__main__":
    main()
