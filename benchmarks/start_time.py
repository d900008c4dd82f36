"""Start time of the command line: wall time from a fresh process's start to `lkfmu --help`
done, to `lkfmu run`'s first doStep and to its end, with a warm cache (FMUs built, kernels
compiled).

    python benchmarks/start_time.py [--repeat N] [--reference TREE] [--scenario NAME] [--cpu K]

Each figure is the median of N fresh processes, pinned to one core (`--cpu`, default the
first this process may use); with `--reference TREE` (e.g. main's checkout) the same commands
run on that tree in turn with this one (PYTHONPATH), in the same rounds. `python` is the bare
interpreter's start and exit, for scale. The first doStep is the first call of either FMU
model's `do_step` (the run's process exits there). CPU: the process's user and system time
(over the wall time, a host busy with other jobs inflates it far less). Each tree builds its
FMUs once, into a temporary folder, with `lkfmu build` and a warm-up run that are not counted;
the children cache their bytecode in that folder too, and each tree's runs use a cache folder
of their own there (`LKFMU_CACHE_DIR`): the warm-up compiles the kernels (numba's cache and,
where the tree has it, the module compiled ahead of time that `lkfmu build` makes).
"""

import sys
import time

MODELS = {"lkfmu.fmu.vehicle": "VehicleModel", "lkfmu.fmu.controller": "ControllerModel"}


def _child(argv: list[str]) -> None:
    """Run `lkfmu ARGV`; at the first doStep of either FMU model print the clock and the modules
    loaded (a JSON list, for tests/test_start.py) and exit."""
    import builtins
    import json
    import os

    patched = set()
    original_import = builtins.__import__

    def first_step(*_):
        print(f"first-step {time.monotonic()!r}\nmodules {json.dumps(sorted(sys.modules))}", file=sys.stderr,
              flush=True)
        os._exit(0)

    def watching_import(*args, **kwargs):  # patch the models as soon as they are imported
        module = original_import(*args, **kwargs)
        for name in MODELS.keys() - patched:
            if name in sys.modules and hasattr(sys.modules[name], MODELS[name]):
                getattr(sys.modules[name], MODELS[name]).do_step = first_step
                patched.add(name)
        return module

    builtins.__import__ = watching_import
    from harness.cli import main

    sys.exit(main(argv))


def _children_cpu() -> float:
    import resource

    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _environment(tree: str, folder, label: str) -> dict:
    """The children's: `tree` first on the path, the bytecode of every tree cached in `folder`
    (part of a warm cache; this host's PYTHONDONTWRITEBYTECODE would compile every module anew),
    lkfmu's cache (kernels, parsed DBC) one of the tree's own there, which no other checkout's
    runs change."""
    import os

    env = {**os.environ, "PYTHONPATH": tree, "PYTHONPYCACHEPREFIX": str(folder / "pycache"),
           "LKFMU_CACHE_DIR": str(folder / label / "cache")}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _timed(command: list[str], env: dict, cwd, first_step: bool) -> tuple[float, float]:
    """(wall, CPU) seconds from spawning `command` to its end, or to the first doStep it
    reports (where it exits). It runs in `cwd`, so that `python -m` does not import from here."""
    import subprocess

    cpu = _children_cpu()
    started = time.monotonic()
    done = subprocess.run(command, env=env, cwd=cwd, capture_output=True, text=True)
    ended, cpu = time.monotonic(), _children_cpu() - cpu
    if not first_step:
        if done.returncode:
            raise SystemExit(f"{' '.join(command)} failed: {done.stderr[-2000:]}")
        return ended - started, cpu
    marks = [line.split()[1] for line in done.stderr.splitlines() if line.startswith("first-step ")]
    if not marks:
        raise SystemExit(f"{' '.join(command)} reached no doStep (exit {done.returncode}): {done.stderr[-2000:]}")
    return float(marks[0]) - started, cpu


def main() -> None:
    import argparse
    import os
    import shutil
    import statistics
    import subprocess
    import tempfile
    from pathlib import Path

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=7, help="fresh processes per figure (default 7)")
    parser.add_argument("--reference", metavar="TREE", help="also measure this checkout (rows marked ref)")
    parser.add_argument("--scenario", default="table4", help="the run's scenario (default table4)")
    parser.add_argument("--cpu", type=int, help="the core to pin to (default: the first allowed)")
    args = parser.parse_args()
    os.sched_setaffinity(0, {args.cpu if args.cpu is not None else min(os.sched_getaffinity(0))})
    here = str(Path(__file__).resolve().parents[1])
    trees = [("ref", str(Path(args.reference).resolve()))] if args.reference else []
    trees.append(("this", here))
    folder = Path(tempfile.mkdtemp(prefix="lkfmu_start_"))
    python = sys.executable

    def commands(label: str) -> dict:
        run = [python, __file__, "--child", "run", args.scenario, "--quiet", "--fmu-dir", str(folder / label / "fmu")]
        return {"python": ([python, "-c", "pass"], False),
                "lkfmu --help": ([python, "-m", "harness.cli", "--help"], False),
                "lkfmu run: first doStep": (run + ["--out", str(folder / label / "run")], True),
                "lkfmu run: whole run": (run[:1] + ["-m", "harness.cli"] + run[3:] + ["--out", str(folder / label / "run")],
                                         False)}

    try:
        for label, tree in trees:  # warm-up: builds the FMUs, fills the caches
            build = [python, "-m", "harness.cli", "build", "--out", str(folder / label / "fmu")]
            warm = [python, "-m", "harness.cli", "run", args.scenario, "--quiet", "--stop-time", "0.1",
                    "--fmu-dir", str(folder / label / "fmu"), "--out", str(folder / label / "warm")]
            for command in (build, warm):
                subprocess.run(command, env=_environment(tree, folder, label), cwd=folder, check=True,
                               capture_output=True)
        times = {(label, name): [] for label, _ in trees for name in commands(label)}
        for _ in range(args.repeat):
            for label, tree in trees:
                for name, (command, first_step) in commands(label).items():
                    shutil.rmtree(folder / label / "run", ignore_errors=True)
                    times[label, name].append(_timed(command, _environment(tree, folder, label), folder, first_step))
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    print(f"scenario {args.scenario}, one core, medians of {args.repeat} fresh processes [s]: wall (CPU) "
          f"(load average {' '.join(f'{v:.1f}' for v in os.getloadavg())})")
    print(f"{'':28s}" + "".join(f"{label:>18s}" for label, _ in trees))
    for name in commands("this"):
        row = "".join(f"{statistics.median(w for w, _ in times[label, name]):10.3f} "
                      f"({statistics.median(c for _, c in times[label, name]):.3f})" for label, _ in trees)
        print(f"{name:28s}{row}")


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        _child(sys.argv[2:])
    else:
        main()
