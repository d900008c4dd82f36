"""Memory of long runs and of many runs in one process (issue 9), as RSS.

1. One 10-minute simulated run (straight road at 10 m/s, 1 ms plant steps: 600,000 rows) with
   the run directory's files and the Rerun recording as sinks, as `lkfmu simulate` writes them:
   RSS every 10 % of the run and its peak in between (a batch sent to the recording is a brief
   high-water mark, so the peaks show the trend more steadily), and after the evaluation.
2. 50 recorded runs of 1 s in one process (files, recording, evaluation each time): RSS after
   each, growth from run 5 (warmed up) to run 50.

Targets: growth under 5 MiB in both. Run with `taskset -c 1 python benchmarks/memory.py`
(`--minutes`, `--runs` to scale, `--no-recording` to leave run.rrd out of the long run).
"""

import argparse
import gc
import tempfile
from pathlib import Path

SCENARIO = """
name = "memory_straight"
[road]
type = "straight"
length = {length}
[initial]
vx = 10.0
[controller]
n_divisions = {n_divisions}
vmax = 10.0
weights = [0.75, 0.45, 0.1, 0.1]
[simulation]
t_end = {t_end}
"""


def rss_mib(field: str = "VmRSS") -> float:
    """The resident set now (VmRSS), or its peak since `reset_peak` (VmHWM) [MiB]."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {field} in /proc/self/status")


def reset_peak() -> None:
    """Start a new window for VmHWM (Linux: clear_refs 5 resets the peak to the current RSS)."""
    Path("/proc/self/clear_refs").write_text("5")


def scenario_file(folder: Path, t_end: float) -> Path:
    path = folder / f"straight_{t_end:g}.toml"
    path.write_text(SCENARIO.format(length=20 * t_end + 100, n_divisions=round(t_end / 0.04), t_end=t_end))
    return path


def recorded_run(scenario, directory: Path, progress=None, recording: bool = True):
    """A run as the CLI makes it: CSV files and run.rrd as sinks, then the evaluation."""
    from harness.recording import RerunRecorder
    from harness.rundir import RunFiles
    from lkfmu.evaluation import evaluate, write_evaluation
    from lkfmu.simulation import run_closed_loop

    text = Path(scenario.source).read_text()
    files = RunFiles(directory, text)
    recorder = RerunRecorder(directory / "run.rrd", scenario, text) if recording else None
    result = run_closed_loop(scenario, sinks=[files] + ([recorder] if recorder else []), progress=progress)
    files.close()
    evaluation = evaluate(result)
    write_evaluation(evaluation, directory / "evaluation.json")
    if recorder:
        recorder.finish(evaluation)
    return result


def long_run(folder: Path, minutes: float, recording: bool) -> None:
    from lkfmu.scenario import load_scenario

    scenario = load_scenario(scenario_file(folder, 60 * minutes))
    marks = []

    def progress(fraction):
        if fraction >= (len(marks) + 1) / 10:
            marks.append((fraction, rss_mib(), rss_mib("VmHWM")))
            reset_peak()

    before = rss_mib()
    reset_peak()
    result = recorded_run(scenario, folder / "long", progress, recording)
    steps = result.trace.n_steps
    del result
    gc.collect()
    print(f"{minutes:g}-minute run ({steps} plant steps, {'with' if recording else 'without'} run.rrd): "
          f"RSS at start {before:.1f} MiB")
    for fraction, rss, peak in marks:
        print(f"  at {fraction:4.0%} of the run: {rss:7.1f} MiB (peak since the last mark {peak:7.1f})")
    print(f"  growth from 10 % to the end of the run: {marks[-1][1] - marks[0][1]:+.1f} MiB; of the peak, from "
          f"the 10-20 % window to the last: {marks[-1][2] - marks[1][2]:+.1f} MiB; "
          f"after the evaluation: {rss_mib():.1f} MiB")


def many_runs(folder: Path, runs: int) -> None:
    from lkfmu.scenario import load_scenario

    scenario = load_scenario(scenario_file(folder, 1.0))
    rss = []
    for k in range(runs):
        recorded_run(scenario, folder / f"run{k}")
        gc.collect()
        rss.append(rss_mib())
    print(f"{runs} recorded 1-s runs in one process: RSS after run 1 {rss[0]:.1f} MiB, run 5 {rss[4]:.1f}, "
          f"run {runs} {rss[-1]:.1f}; growth from run 5 to run {runs}: {rss[-1] - rss[4]:+.1f} MiB "
          f"({(rss[-1] - rss[4]) / (runs - 5) * 1024:+.0f} KiB per run)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0, help="simulated length of the long run")
    parser.add_argument("--runs", type=int, default=50, help="runs in one process (0: none)")
    parser.add_argument("--no-recording", action="store_true", help="the long run without run.rrd")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        if args.runs:
            many_runs(Path(folder), args.runs)
        if args.minutes:
            long_run(Path(folder), args.minutes, not args.no_recording)


if __name__ == "__main__":
    main()
