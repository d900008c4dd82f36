"""Period jitter of the cyclic command frames in real-time runs over the virtual CAN bus.

    python benchmarks/can_jitter.py [--runs N] [--bus virtual]

The loop is paced to the wall clock (`lkfmu run --realtime`); every cyclic command frame's
send time is compared with the time its 10 ms cycle made it due. Prints p50, p99 and max of
|send time - due time| per run and over all runs. Target on this machine: p99 <= 1 ms.
"""

import argparse
import tempfile
from pathlib import Path

from harness.can.loop import CanOptions
from harness.cosim import CosimOptions, cosimulate
from lkfmu.fmu.build import build_fmus
from lkfmu.scenario import resolve_scenario

SCENARIOS = ("straight_6", "table4", "inclined_12")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--bus", default="virtual")
    args = parser.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="lkfmu_jitter_"))
    fmus = build_fmus(folder)
    base = dict(controller_fmu=fmus["LaneKeepingController"], vehicle_fmu=fmus["VehicleDynamics"],
                cache=folder / "cache")
    cosimulate(resolve_scenario("table4"), CosimOptions(**base, can=CanOptions(bus=args.bus)))  # warm-up
    print(f"{'scenario':14s}{'run':>4s}{'frames':>8s}{'p50 ms':>9s}{'p99 ms':>9s}{'max ms':>9s}")
    worst_p99 = worst_max = 0.0
    for name in SCENARIOS:
        for run in range(args.runs):
            result = cosimulate(resolve_scenario(name),
                                CosimOptions(**base, can=CanOptions(bus=args.bus, realtime=True)))
            late = result.extra["can"]["cyclic_frame_lateness_ms"]
            worst_p99, worst_max = max(worst_p99, late["p99"]), max(worst_max, late["max"])
            print(f"{name:14s}{run:4d}{late['frames']:8d}{late['p50']:9.3f}{late['p99']:9.3f}{late['max']:9.3f}")
    print(f"worst p99 {worst_p99:.3f} ms, worst max {worst_max:.3f} ms")


if __name__ == "__main__":
    main()
