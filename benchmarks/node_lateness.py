"""How late the live nodes act: `lkfmu run <scenario> --nodes` on udp_multicast in a network
namespace of its own (the script re-runs itself under `unshare -n`, lo up with a multicast
route: no traffic leaves it), at each time scale, optionally beside busy-loop processes.

    python benchmarks/node_lateness.py [--time-scale 1 10] [--load N] [--runs R] [--nice N]
                                       [--recording] [--reference ../ref] [--scenarios table4 ...]

Per scenario, time scale and tree it prints the ECU's command lateness (sent_k - T_k, simulated
ms, its evaluation.json `command_lateness_ms`: p50, p99, max), the lateness of its first three
samples, the worst sample (index and bus time), the plant's step lateness (p99, max, the worst
step) and the actuator's fallbacks. The per-sample and per-step values come from the nodes'
own TimingFigures (`send_lateness`, the plant's `lateness`), recorded value by value by a
sitecustomize module this script puts first on the nodes' PYTHONPATH (the trees run unchanged).
With --reference the same runs of that tree follow each run of this one, side by side. --load N
starts N busy loops (default niceness) for the whole benchmark; --nice N starts the nodes at
niceness N (the nodes of this tree lower theirs to -10 themselves where they may, an older
tree's do not); --recording has both nodes write run.rrd, as `run --nodes` does by default.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

REPO = Path(__file__).parents[1]
BUS = "udp_multicast:239.74.163.2"
SCENARIOS = ("table4", "tests/data/mpc_table4.toml", "table4_mpc", "rough_obstacle_mpc", "curve_r80_26")
FIRST = 3  # samples reported one by one

# Put first on a node's PYTHONPATH: every harness.timing.TimingFigures made keeps its values too,
# named by the assignment that made it ("self.send_lateness", "lateness"), written at exit.
RECORDER = textwrap.dedent('''\
    import atexit, json, linecache, os, sys
    import harness.timing as timing

    _made = []


    class Recorded(timing.TimingFigures):
        def __init__(self):
            super().__init__()
            caller = sys._getframe(1)
            line = linecache.getline(caller.f_code.co_filename, caller.f_lineno)
            self.name, self.values = line.split("=")[0].strip(), []
            _made.append(self)

        def add(self, seconds):
            self.values.append(seconds)
            super().add(seconds)


    timing.TimingFigures = Recorded


    @atexit.register
    def _dump():
        node = "ecu" if "ecu" in sys.argv else "plant" if "plant" in sys.argv else None
        if node and _made:
            with open(os.path.join(os.environ["LKFMU_NODE_TIMES"], node + ".json"), "w") as file:
                json.dump({f.name: f.values for f in _made}, file)
    ''')


def one_run(tree: Path, scenario: str, scale: float, folder: Path, args) -> dict:
    """`run --nodes` of `tree`; the figures of this run."""
    hook = folder / "hook"
    hook.mkdir(parents=True, exist_ok=True)
    (hook / "sitecustomize.py").write_text(RECORDER)
    source = str(tree / scenario) if (tree / scenario).is_file() else scenario
    out = folder / "run"
    shutil.rmtree(out, ignore_errors=True)  # a --keep folder given again holds the run before
    env = {**os.environ, "PYTHONPATH": f"{hook}{os.pathsep}{tree}", "LKFMU_NODE_TIMES": str(folder)}
    nice = ["nice", "-n", str(args.nice)] if args.nice else []
    done = subprocess.run([*nice, sys.executable, "-m", "harness.cli", "run", source, "--nodes", "--can", BUS, "--out",
                           str(out), "--quiet", *([] if args.recording else ["--no-recording"]),
                           "--fmu-dir", str(folder.parent / "fmu"), "--time-scale", repr(scale)],
                          cwd=tree, env=env, capture_output=True, text=True)
    evaluation = json.loads((out / "evaluation.json").read_text())
    ecu_report = evaluation["ecu_evaluation"]["ecu"]
    values = json.loads((folder / "ecu.json").read_text())["self.send_lateness"]
    steps = json.loads((folder / "plant.json").read_text())["lateness"]
    times = [float(line.split(",")[0]) for line in (out / "ecu" / "samples.csv").read_text().splitlines()[1:]]
    worst = max(range(len(values)), key=lambda k: values[k])
    worst_step = max(range(len(steps)), key=lambda k: steps[k])
    fallbacks = [line.split()[0] for line in (out / "plant" / "events.log").read_text().splitlines()
                 if "actuator fallback" in line]
    return {"status": done.returncode, "samples": ecu_report["samples"], **ecu_report["command_lateness_ms"],
            "first": [1e3 * v for v in values[:FIRST]], "worst": (worst, times[worst] if worst < len(times) else None),
            "step_p99": evaluation["plant"]["step_lateness_ms"]["p99"], "step_max": 1e3 * steps[worst_step],
            "worst_step": worst_step, "fallbacks": evaluation["can"]["fallbacks"], "fallback_times": fallbacks}


def row(label: str, r: dict) -> str:
    first = "/".join(f"{v:.1f}" for v in r["first"])
    k, t = r["worst"]
    return (f"  {label:10s}{r['samples']:5d}{r['p50']:8.2f}{r['p99']:8.2f}{r['max']:8.2f}  {first:>16s}"
            f"  #{k:<4d} t={t if t is None else round(t, 3)!s:<7s}{r['step_p99']:8.2f}{r['step_max']:8.2f} "
            f"#{r['worst_step']:<5d}{r['fallbacks']:3d} {' '.join(r['fallback_times'])}"
            + ("" if r["status"] == 0 else f"  exit {r['status']}"))


def inside(args) -> None:
    trees = {"this": REPO, **({"reference": Path(args.reference).resolve()} if args.reference else {})}
    load = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    try:
        with tempfile.TemporaryDirectory(prefix="lkfmu_node_lateness_") as folder:
            folder = args.keep or folder
            print(f"load: {args.load} busy loops; nodes at nice {args.nice}, recording "
                  f"{'on' if args.recording else 'off'}; figures in simulated ms (wall ms / time scale)")
            print(f"  {'tree':10s}{'smp':>5s}{'p50':>8s}{'p99':>8s}{'max':>8s}  {'first 3 samples':>16s}"
                  f"  {'worst sample':15s}{'step p99':>8s}{'max':>8s} {'step':6s}{'fb':>3s}")
            for scale in args.time_scale:
                for scenario in args.scenarios:
                    print(f"{scenario} at time scale {scale:g}", flush=True)
                    maxima = {}
                    for run in range(args.runs):
                        for label, tree in trees.items():
                            result = one_run(tree, scenario, scale,
                                             Path(folder) / label / f"{Path(scenario).stem}-{scale}-{run}", args)
                            maxima.setdefault(label, []).append(result["max"])
                            print(row(label, result), flush=True)
                    if args.runs > 1:
                        print("  median max: " + ", ".join(f"{label} {statistics.median(m):.2f}"
                                                           for label, m in maxima.items()))
    finally:
        for process in load:
            process.kill()
            process.wait()


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--time-scale", type=float, nargs="+", default=[1.0, 10.0],
                        help="wall seconds per simulated second, each in turn (default 1 10)")
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), help="shipped names or files")
    parser.add_argument("--load", type=int, default=0, help="busy-loop processes beside the nodes")
    parser.add_argument("--runs", type=int, default=1, help="runs of each scenario, time scale and tree")
    parser.add_argument("--nice", type=int, default=0, help="the nodes' niceness (negative: before the load)")
    parser.add_argument("--recording", action="store_true", help="the nodes write their run.rrd too")
    parser.add_argument("--keep", help="a folder to keep the runs in (else a temporary one)")
    parser.add_argument("--reference", help="another tree (e.g. ../ref) run beside this one")
    args = parser.parse_args()
    if os.environ.get("LKFMU_NAMESPACE") == "1":
        return inside(args)
    setup = "ip link set lo up && ip route add 224.0.0.0/4 dev lo"
    os.execvp("unshare", ["unshare", "-n", "sh", "-c", f'{setup} && LKFMU_NAMESPACE=1 exec "$0" "$@"',
                          sys.executable, str(Path(__file__).resolve()), *sys.argv[1:]])


if __name__ == "__main__":
    main()
