"""The numba kernels for the vcan guest: compiled ahead of time on the host, called in the guest
without numba.

Under emulation (qemu without KVM) numba compiles for minutes, its import alone takes 15-40 s and
loading its cached kernels 15-50 s, and the kernels as plain Python make the MPC ECU's samples
take seconds. So the host compiles them as `lkfmu build` does (lkfmu/_aot.py: a run notes the
kernels it calls from Python with their argument types, pycc compiles those into one extension
module), while the guest boots: `build` builds the FMI 2.0 FMUs the guest's parts run, then
compiles what they run (Algorithm 1 and the MPC in process, the FMUs co-simulated, the ECU's core
fed frames) with `NUMBA_CPU_NAME=generic` (the guest's CPU is qemu's, not the host's: a named CPU
keys the module alike on both, lkfmu/_jit.py) into the user's cache, once for these sources, and
copies the module into the guest's cache folder. The run that notes the kernels' argument types
runs on the host's CPU: the types are the same, and its numba kernels are those the host's tests
load from numba's cache (with an empty cache it compiles them for those tests, where for the
generic CPU it compiled a set nothing else used). The guest's fork server (tests/forkserver.py)
waits for it (`wait`) before it imports lkfmu, whose kernels then call it; from then on numba,
should a process in the guest import it, refuses to compile (`_refusing`): a kernel called with
types the host's run did not note fails at once, naming itself, where under emulation it would
compile for minutes.

    python tests/kernel_cache.py build CACHE_DIR FMU_DIR   # on the host, with ENV set: builds the FMUs there
"""

import os
import pickle
import sys
import time
from pathlib import Path

ENV = {"NUMBA_CPU_NAME": "generic", "NUMBA_CPU_FEATURES": ""}  # baseline x86-64, on host and guest alike
BUILT, FAILED = "built", "failed"  # the files that mark a finished build, a failed one (the guest waits)


def _refusing(cache: Path):
    """A numba event listener that makes a compilation fail as it starts (`numba:compile` is only
    sent for one: a kernel loaded from the cache sends none)."""
    from numba.core import event

    class Refusal(event.Listener):
        def on_start(self, event):
            name = ".".join(_name(event.data["dispatcher"]))
            raise RuntimeError(f"{name}{tuple(event.data['args'])} is not among the kernels compiled in {cache}: "
                               "numba would compile it for minutes under emulation (tests/kernel_cache.py's run "
                               "on the host did not call it so)")

        def on_end(self, event):
            pass

    return Refusal()


def _name(dispatcher) -> tuple[str, str]:
    return dispatcher.py_func.__module__, dispatcher.py_func.__name__


def _run_parts(fmus: Path, runs: Path) -> None:
    """What the guest's parts run, briefly, with their kernels: table4 and mpc_table4 co-simulated
    through the FMUs in `fmus` (into `runs`), each ECU's core fed the run's frames."""
    import can

    from harness.cli import main
    from harness.cosim import with_overrides
    from harness.nodes.ecu import replay
    from lkfmu.scenario import resolve_scenario
    from lkfmu.simulation import run_closed_loop

    for scenario in ("table4", str(Path(__file__).parent / "data" / "mpc_table4.toml")):
        run_closed_loop(with_overrides(resolve_scenario(scenario), stop_time=0.3))
        out = runs / Path(scenario).stem
        assert main(["run", scenario, "--stop-time", "0.3", "--fmu-dir", str(fmus), "--quiet", "--no-recording",
                     "--out", str(out)]) == 0
        replay(with_overrides(resolve_scenario(scenario), stop_time=0.3), can.LogReader(str(out / "frames.log")))


def build(cache: Path, fmus: Path) -> str:
    """Build the FMI 2.0 FMUs into `fmus`, compile ahead of time every kernel the guest's parts
    call from Python (with ENV, into the user's cache, where a later session finds them), and
    copy the module into the cache folder `cache` of the guest's (see the module's doc); what
    lkfmu/_aot.py said."""
    import shutil

    from lkfmu._aot import build as compile_ahead
    from lkfmu._jit import AOT_INDEX, aot_folder
    from lkfmu.fmu.build import build_fmus

    build_fmus(fmus, force=True)
    host = ["env", *(f"--unset={name}" for name in ENV)]  # the types noted are the CPU's as much as ENV's
    said = compile_ahead([[*host, sys.executable, __file__, "parts", str(fmus), str(cache / "runs")]])
    folder = aot_folder()
    if folder is None or not (folder / AOT_INDEX).is_file():
        raise RuntimeError(f"no kernels compiled ahead of time in {folder}: {said}")
    shutil.copytree(folder, cache / "aot" / folder.name)  # the name: the sources', numba's and the CPU's key
    (cache / BUILT).touch()
    return said or f"compiled before, in {folder}"


def wait(cache: Path) -> str:
    """Wait for the host's `build` into `cache`, then make any numba compilation in this process
    and the ones it forks fail at once (`_NoCompilation`). Call it before lkfmu is imported (its
    kernels take the module compiled ahead of time as they are defined). A line saying what
    the module holds."""
    while not (cache / BUILT).exists():  # the host builds while the guest boots
        if (cache / FAILED).exists():
            raise RuntimeError(f"the host's kernel build failed: {(cache / FAILED).read_text()[-2000:]}")
        time.sleep(0.5)
    from lkfmu._jit import AOT_INDEX, aot_folder

    index = aot_folder() / AOT_INDEX
    if not index.is_file():  # the guest computes another folder than the host did
        built = ", ".join(str(path.parent) for path in cache.glob(f"aot/*/{AOT_INDEX}"))
        raise RuntimeError(f"the host compiled the kernels into {built}; the guest looks for them in {index.parent}")
    sys.meta_path.insert(0, _NoCompilation(cache))
    kernels = pickle.loads(index.read_bytes())
    return f"{sum(map(len, kernels.values()))} signatures of {len(kernels)} kernels compiled ahead of time"


def on_first_calls(noted) -> bool:
    """From now on in this process, call `noted(dispatcher)` at each call of a numba kernel from
    Python with argument types it has no code loaded for, before numba loads that code from its
    cache or compiles it (numba's `Dispatcher._compile_for_args`, a numba internal). False, and
    nothing noted, where numba has moved it. Imports numba."""
    from numba.core.dispatcher import Dispatcher

    first_call = getattr(Dispatcher, "_compile_for_args", None)
    if first_call is None:
        return False

    def noting(dispatcher, *args, **kws):
        noted(dispatcher)
        return first_call(dispatcher, *args, **kws)

    Dispatcher._compile_for_args = noting
    return True


class _NoCompilation:
    """A finder that, where numba is imported, registers `_refusing` once numba's package ran."""

    def __init__(self, cache: Path):
        self.cache = cache

    def find_spec(self, name, path=None, target=None):
        if name != "numba":
            return None
        for finder in sys.meta_path:
            spec = finder.find_spec(name, path, target) if finder is not self else None
            if spec is not None:
                break
        else:
            return None
        imported, cache, finder = spec.loader.exec_module, self.cache, self

        def exec_module(module):
            imported(module)
            from numba.core import event

            event.register("numba:compile", _refusing(cache))
            if finder in sys.meta_path:
                sys.meta_path.remove(finder)

        spec.loader.exec_module = exec_module
        return spec


if __name__ == "__main__":
    assert sys.argv[1] == "parts" or sys.argv[1] == "build" and all(os.environ.get(k) == v for k, v in ENV.items()), \
        __doc__
    if sys.argv[1] == "parts":
        _run_parts(Path(sys.argv[2]), Path(sys.argv[3]))
        sys.exit()
    try:
        started = time.perf_counter()
        said = build(Path(sys.argv[2]), Path(sys.argv[3]))
        print(f"kernel_cache: built in {time.perf_counter() - started:.1f} s ({said})")
    except BaseException:
        import traceback

        Path(sys.argv[2], FAILED).write_text(traceback.format_exc())
        raise
