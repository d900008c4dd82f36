"""The ECU node's timing over whole runs: `lkfmu run --nodes` on udp_multicast in a network
namespace of its own (the script re-runs itself under `unshare -n`; root or user namespaces
needed), numba on, real time.

    python benchmarks/ecu_latency.py [--runs N] [--time-scale S] [--recording]

Per run and ECU it prints p50, p99 and max of
- the state-to-command latency: the feedback set complete at the ECU -> the command that used it
  on the bus;
- the command period jitter: (sent_k - sent_k-1) - (T_k - T_k-1), the sample period as realised
  against the one decided;
- the part of that jitter the ECU adds: successive differences of its latency (the rest comes
  with the feedback sets' arrival, the plant's timing and the bus);
- the command lateness (sent_k - T_k) and the plant's step lateness.
Scenarios: `table4` (the paper's controller, its own sample lengths 2..40 ms, 2 s), `table4_20ms`
(the same controller held to a fixed 20 ms period: N_d = 100, dt_min_fraction = 1), and the MPC
(period 20 ms) on `table4_mpc` (2 s, 100 samples) and `iso3888_15` (the double lane change at
15 m/s, 10 s, 500 samples). Targets at 20 ms: p99 jitter <= 1 ms, latency <= 2 ms. Figures are
in simulated ms (wall ms / time scale). Both nodes run with --no-recording unless --recording
(each node then also writes its run.rrd, as `lkfmu run --nodes` does by default).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).parents[1]
BUS = "udp_multicast:239.74.163.2"
FIGURES = (("state_to_command_latency_ms", "latency"), ("command_period_jitter_ms", "jitter"),
           ("latency_jitter_ms", "ECU's jitter"),
           ("command_lateness_ms", "lateness"))


def fixed_period_scenario(folder: Path) -> Path:
    text = (REPO / "lkfmu" / "scenarios" / "table4.toml").read_text()
    text = text.replace('name = "table4"', 'name = "table4_20ms"', 1)
    text = text.replace("n_divisions = 50", "n_divisions = 100\ndt_min_fraction = 1.0", 1)
    path = folder / "table4_20ms.toml"
    path.write_text(text)
    return path


def inside(args) -> None:
    with tempfile.TemporaryDirectory(prefix="lkfmu_ecu_latency_") as folder:
        runs(args, Path(folder))


def runs(args, folder: Path) -> None:
    scenarios = {"table4": "table4", "table4_20ms": str(fixed_period_scenario(folder)),
                 "table4_mpc": "table4_mpc", "iso3888_15": "iso3888_15"}
    print(f"{'scenario':13s}{'run':>4s}{'samples':>8s}" + "".join(f"{label + ' p50/p99/max ms':>28s}"
                                                             for _, label in FIGURES) + f"{'plant step late p99':>22s}  plant status")
    for name, scenario in scenarios.items():
        for run in range(args.runs):
            out = folder / f"{name}-{run}"
            subprocess.run([sys.executable, "-m", "harness.cli", "run", scenario, "--nodes", "--can", BUS,
                            "--out", str(out), "--quiet", *([] if args.recording else ["--no-recording"]),
                            "--fmu-dir", str(folder / "fmu"), "--time-scale", str(args.time_scale)], cwd=REPO,
                           env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.DEVNULL)
            evaluation = json.loads((out / "evaluation.json").read_text())
            ecu = evaluation["ecu_evaluation"]["ecu"]
            cells = "".join(f"{ecu[key]['p50']:9.3f}{ecu[key]['p99']:9.3f}{ecu[key]['max']:10.3f}" for key, _ in FIGURES)
            print(f"{name:13s}{run:4d}{ecu['samples']:8d}{cells}"
                  f"{evaluation['plant']['step_lateness_ms']['p99']:22.3f}  {evaluation['status']}, "
                  f"{sum(ecu['request_drops'].values())} request drops, {evaluation['can']['fallbacks']} fallbacks")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--time-scale", type=float, default=1.0)
    parser.add_argument("--recording", action="store_true", help="the nodes write their run.rrd too")
    args = parser.parse_args()
    if os.environ.get("LKFMU_NAMESPACE") == "1":
        return inside(args)
    setup = "ip link set lo up && ip route add 224.0.0.0/4 dev lo"
    command = " ".join([sys.executable, str(Path(__file__).resolve()), "--runs", str(args.runs),
                        "--time-scale", str(args.time_scale), *(["--recording"] if args.recording else [])])
    subprocess.run(["unshare", "-n", "sh", "-c", f"{setup} && LKFMU_NAMESPACE=1 {command}"], check=True)


if __name__ == "__main__":
    main()
