"""The screenshots of docs/recordings.md: shipped scenarios run with `lkfmu simulate`, their
run.rrd opened in rerun's headless viewer as a reviewer opens it, saved to docs/figures/.

    python docs/screenshots.py [SCENARIO ...]   (default: table4 iso3888_20)

Needs a Vulkan driver (Debian: mesa-vulkan-drivers, software rendering is enough).
"""

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

from harness.recording import screenshot

FIGURES = Path(__file__).resolve().parent / "figures"
SCENARIOS = ("table4", "iso3888_20")
VIEWS = ("X-Y path", "Following the car")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="*", default=SCENARIOS)
    args = parser.parse_args()
    FIGURES.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="lkfmu_screenshots_") as root:
        for name in args.scenario:
            run = Path(root) / name
            subprocess.run([sys.executable, "-m", "harness.cli", "simulate", name, "--out", str(run), "--quiet"],
                           check=True, stdout=subprocess.DEVNULL)
            for view, path in screenshot(run / "run.rrd", FIGURES / f"recording-{name}.png", VIEWS).items():
                print(f"{name}: {view or 'the viewer'} -> {path.relative_to(FIGURES.parent.parent)}")


if __name__ == "__main__":
    main()
