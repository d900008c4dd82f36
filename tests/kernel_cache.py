"""The numba kernels for the vcan guest: compiled on the host, loaded from the cache in the guest.

Under emulation (qemu without KVM) numba compiles for minutes, and the kernels as plain Python
make the MPC ECU's samples take seconds. So the host compiles them (`build`, after it built the
FMI 2.0 FMUs the guest's parts run: the guest boots meanwhile), in a process of its own with
`NUMBA_CPU_NAME=generic` (the guest's CPU is qemu's, not the host's: numba keys a cached kernel
by the CPU name and features, which `ENV` fixes for both), into `$LKFMU_CACHE_DIR`
(lkfmu/_jit.py), by running what the guest runs: Algorithm 1 and the MPC in
process, the FMUs co-simulated, the ECU's core fed frames; then, in a new process that runs the
same with the kernels loaded from the cache, it lists those called from Python (not only as
another kernel's callee, whose code the caller's carries) with their signatures. The guest's
fork server (tests/forkserver.py) loads those once (`load`), so that its forked children have
them, and from then on any compilation in it or a child fails at once, naming the kernel: under
emulation it would take minutes, and it means the host's build missed it. A kernel not listed
loads from the cache where a child calls it.

    python tests/kernel_cache.py build CACHE_DIR FMU_DIR   # on the host, with ENV set: builds the FMUs there
"""

import importlib
import os
import pickle
import sys
import time
from pathlib import Path

ENV = {"NUMBA_CPU_NAME": "generic", "NUMBA_CPU_FEATURES": ""}  # baseline x86-64, on host and guest alike
SIGNATURES = "signatures.pickle"  # {(module, kernel name): [signature, ...]} of those called from Python
BUILT, FAILED = "built", "failed"  # the files that mark a finished build, a failed one (the guest waits)


def _refusing(cache: Path):
    """A numba event listener that makes a compilation fail as it starts (`numba:compile` is only
    sent for one: a kernel loaded from the cache sends none)."""
    from numba.core import event

    class Refusal(event.Listener):
        def on_start(self, event):
            name = ".".join(_name(event.data["dispatcher"]))
            raise RuntimeError(f"{name}{tuple(event.data['args'])} is not in the kernel cache {cache}: numba would "
                               "compile it for minutes under emulation (tests/kernel_cache.py builds the cache)")

        def on_end(self, event):
            pass

    return Refusal()


def _kernels() -> list:
    """Every numba kernel of the lkfmu modules imported."""
    from numba.core.registry import CPUDispatcher

    return [value for name, module in list(sys.modules.items()) if name == "lkfmu" or name.startswith("lkfmu.")
            for value in vars(module).values() if isinstance(value, CPUDispatcher)]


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


def build(cache: Path, fmus: Path) -> None:
    """Build the FMI 2.0 FMUs into `fmus`, compile into `cache` every kernel the guest's parts use
    (see the module's doc), then list those called from Python, with their signatures, in
    `cache`/SIGNATURES (`listing`)."""
    import subprocess

    from lkfmu.fmu.build import build_fmus

    build_fmus(fmus, force=True)
    _run_parts(fmus, cache / "runs" / "compiled")
    subprocess.run([sys.executable, __file__, "list", str(cache), str(fmus)], check=True)
    (cache / BUILT).touch()


def listing(cache: Path, fmus: Path) -> None:
    """The parts again, with the kernels `build` compiled: in a new process every kernel called
    from Python comes through numba's first-call path as it loads from the cache (compiled in
    one, a kernel that another one's compilation had compiled as its callee would not)."""
    called = set()
    noting = on_first_calls(called.add)
    _run_parts(fmus, cache / "runs" / "listed")
    listed = called if noting else _kernels()  # where numba moved it: all
    (cache / SIGNATURES).write_bytes(pickle.dumps({_name(d): list(d.signatures) for d in listed}))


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


def load(cache: Path) -> str:
    """Load the kernels the host built into `cache` that are called from Python, and make any
    compilation in this process and the ones it forks fail at once (see the module's doc; the
    kernels not loaded here load from the cache where called). Returns a line saying how many
    were loaded and how long it took."""
    from numba.core import event

    while not (cache / BUILT).exists():  # the host builds while the guest boots
        if (cache / FAILED).exists():
            raise RuntimeError(f"the host's kernel build failed: {(cache / FAILED).read_text()[-2000:]}")
        time.sleep(0.5)
    event.register("numba:compile", _refusing(cache))
    start = time.perf_counter()
    signatures = pickle.loads((cache / SIGNATURES).read_bytes())
    for (module, name), sigs in signatures.items():
        dispatcher = getattr(importlib.import_module(module), name)
        for sig in sigs:
            dispatcher.compile(sig)
    count, took = sum(map(len, signatures.values())), time.perf_counter() - start
    return f"{count} signatures of {len(signatures)} kernels loaded from the cache in {took:.1f} s"


if __name__ == "__main__":
    assert sys.argv[1] in ("build", "list") and all(os.environ.get(k) == v for k, v in ENV.items()), "see the doc"
    if sys.argv[1] == "list":
        listing(Path(sys.argv[2]), Path(sys.argv[3]))
        sys.exit()
    try:
        started = time.perf_counter()
        build(Path(sys.argv[2]), Path(sys.argv[3]))
        print(f"kernel_cache: built in {time.perf_counter() - started:.1f} s")
    except BaseException:
        import traceback

        Path(sys.argv[2], FAILED).write_text(traceback.format_exc())
        raise
