"""What the ECU's controller rebuild with `--lane-from bus` costs: at every matched lane set (50 ms)
`EcuCore._follow` makes the controller anew on the rebuilt road and prepares its next sample.
For each MPC scenario, in a process of its own pinned to core 1: the median of the rebuilds of a
2 s run (tests/test_lane_from_bus.py `pair_run`, the first one left out) and of 200 `SpeedProfile`s
of the scenario's centre line (part of each rebuild), in ms; with --reference, the same in that
tree after each run of this one.

    python benchmarks/ecu_rebuild.py [--reference ../ref] [--runs 3] [scenario ...]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CHILD = r'''
import json, statistics, sys, time
from harness.cosim import with_overrides
from harness.nodes.ecu import EcuCore
from lkfmu.control.mpc.speed_profile import SpeedProfile
from lkfmu.scenario import resolve_scenario
from test_lane_from_bus import pair_run

scenario = resolve_scenario(sys.argv[1])
config, line = scenario.mpc, scenario.road.centre.arrays
settings = (config.vmax, config.vehicle.mu, config.lateral_acceleration_fraction, config.braking_fraction)
profiles = []
for _ in range(201):
    started = time.perf_counter()
    profile = SpeedProfile(line, *settings)
    profiles.append(time.perf_counter() - started)
rebuilds, follow = [], EcuCore._follow


def timed(core, road):
    started = time.perf_counter()
    follow(core, road)
    rebuilds.append(time.perf_counter() - started)


EcuCore._follow = timed
pair_run(with_overrides(scenario, stop_time=2.0), lane_from="bus")
print(json.dumps([len(profile.u), statistics.median(profiles[1:]), statistics.median(rebuilds[1:])]))
'''


def measured(tree: Path, scenario: str) -> list:
    """[stations, SpeedProfile s, rebuild s] of `scenario` in `tree`."""
    done = subprocess.run(["taskset", "-c", "1", sys.executable, "-c", CHILD, scenario], capture_output=True,
                          text=True, cwd=tree, env={**os.environ, "PYTHONPATH": f"{tree}{os.pathsep}{tree / 'tests'}"})
    if done.returncode != 0:
        raise SystemExit(f"{tree}: {scenario} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenarios", nargs="*", default=["table4_mpc", "rough_obstacle_mpc", "table3_rough_mpc",
                                                         "curve_r80_26"], help="MPC scenarios (shipped names or files)")
    parser.add_argument("--reference", help="another tree (e.g. ../ref) run beside this one")
    parser.add_argument("--runs", type=int, default=3, help="runs of each tree (default 3); medians over them")
    args = parser.parse_args()
    trees = {"this": REPO, **({"reference": Path(args.reference).resolve()} if args.reference else {})}
    print(f"medians of {args.runs} runs, ms: SpeedProfile / the rebuild (`EcuCore._follow`)")
    print(f"{'scenario':22s} {'stations':>8s}" + "".join(f"{name:>22s}" for name in trees))
    for scenario in args.scenarios:
        runs = {name: [] for name in trees}
        for _ in range(args.runs):
            for name, tree in trees.items():
                runs[name].append(measured(tree, scenario))
        figures = "".join(f"{1e3 * statistics.median(r[1] for r in runs[name]):11.3f} /"
                          f"{1e3 * statistics.median(r[2] for r in runs[name]):8.2f}" for name in trees)
        print(f"{scenario:22s} {runs['this'][0][0]:8d}{figures}", flush=True)


if __name__ == "__main__":
    main()
