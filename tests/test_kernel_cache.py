"""tests/kernel_cache.py, the vcan guest's kernels, on the host: the module the host compiles for
the guest serves an MPC run in a process with the guest's environment without numba, and a
kernel numba would have to compile fails at once, naming itself (under emulation it would compile
for minutes)."""

import json
import os
import subprocess
import sys
from pathlib import Path

from kernel_cache import BUILT, ENV

TESTS = Path(__file__).resolve().parent
GUEST = """
import json, sys
from pathlib import Path
import numpy as np
import kernel_cache
said = kernel_cache.wait(Path(sys.argv[1]))
from harness.cosim import with_overrides
from lkfmu.scenario import resolve_scenario
from lkfmu.simulation import run_closed_loop
result = run_closed_loop(with_overrides(resolve_scenario(sys.argv[2]), stop_time=0.2))
numba_after_run = "numba" in sys.modules
from lkfmu._jit import kernel

@kernel
def halved(x):
    return 0.5 * x

try:
    halved(np.float32(1.0))
    refusal = None
except RuntimeError as error:
    refusal = str(error)
print(json.dumps({"said": said, "status": result.status, "numba_after_run": numba_after_run, "refusal": refusal}))
"""


def test_the_guests_kernels_serve_an_mpc_run_without_numba_and_refuse_a_compilation(vcan_guest, tmp_path):
    """`build` (after the session's guest build, which left the module in the user's cache: here
    it builds the FMUs and copies the module) marks the guest's cache folder built; a process
    with the guest's environment that `wait`s for it runs mpc_table4 (the MPC's phases called
    through `lkfmu._jit.entry_point`), imports no numba, and a new kernel's first call raises,
    naming the kernel and its argument types."""
    cache = tmp_path / "kernels"
    cache.mkdir()
    env = {**os.environ, **ENV, "PYTHONPATH": os.pathsep.join([str(TESTS.parent), str(TESTS)])}
    done = subprocess.run([sys.executable, str(TESTS / "kernel_cache.py"), "build", str(cache), str(tmp_path / "fmus")],
                          env=env, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0 and (cache / BUILT).exists(), done.stderr[-3000:]
    done = subprocess.run([sys.executable, "-c", GUEST, str(cache), str(TESTS / "data" / "mpc_table4.toml")],
                          env={**env, "LKFMU_CACHE_DIR": str(cache)}, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    guest = json.loads(done.stdout.splitlines()[-1])
    assert guest["said"].endswith("kernels compiled ahead of time") and guest["status"] == "completed"
    assert guest["numba_after_run"] is False
    assert guest["refusal"].startswith("__main__.halved(float32,) is not among the kernels compiled in "), guest
