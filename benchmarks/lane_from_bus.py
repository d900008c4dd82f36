"""How close `lkfmu ecu --lane-from bus` comes to the scenario-file ECU on every shipped scenario,
over its whole run: both ECUs' cores against the same plant in one process (tests/
test_lane_from_bus.py `pair_run`: the library's vehicle at 1 ms behind the actuator, the DBC's
feedback and lane set, no latency), the metrics of tests/test_nodes.py `check_close` side by side
with their tolerances (0.02 m / rad and 0.05 m of clearance plus one plant step times the
reference's largest rate, 0.1 m/s of final speed).

    PYTHONPATH=$PWD taskset -c 1 python benchmarks/lane_from_bus.py [scenario ...]
"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
from test_lane_from_bus import STEP, pair_run  # noqa: E402
from test_nodes import check_close  # noqa: E402

from lkfmu.evaluation import evaluate  # noqa: E402
from lkfmu.errors import LkfmuError  # noqa: E402
from lkfmu.scenario import SHIPPED_DIR, resolve_scenario  # noqa: E402

KEYS = ("rms_lateral_deviation", "max_lateral_deviation", "max_heading_error", "min_obstacle_clearance", "final_speed")


def main(scenarios: dict) -> None:
    """The table for scenarios {name: Scenario}."""
    print(f"{'scenario':22s} {'kind':5s} " + " ".join(f"{k[:18]:>18s}" for k in KEYS) + "  within")
    for name, scenario in scenarios.items():
        reference, _ = pair_run(scenario)
        result, _ = pair_run(scenario, lane_from="bus")
        file_metrics, bus = evaluate(reference), evaluate(result)
        differences = [None if file_metrics["metrics"][k] is None else abs(bus["metrics"][k] - file_metrics["metrics"][k])
                       for k in KEYS]
        try:
            check_close(bus, reference, lag=STEP)
            within = "yes"
        except AssertionError as error:
            within = f"no: {str(error).splitlines()[0][:60]}"
        print(f"{name:22s} {scenario.kind:5s} " + " ".join(f"{'-' if d is None else f'{d:.4f}':>18s}"
                                                           for d in differences) + f"  {within}", flush=True)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenarios", nargs="*", help="shipped names or files (default: every shipped scenario)")
    names = parser.parse_args().scenarios or sorted(p.stem for p in SHIPPED_DIR.glob("*.toml"))
    try:
        scenarios = {name: resolve_scenario(name) for name in names}
    except LkfmuError as error:  # a name that is no scenario, a file that is none
        parser.error(str(error))
    main(scenarios)
