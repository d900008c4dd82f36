"""Small kernel modules for the tests of the kernels compiled ahead of time (tests/test_start.py,
tests/test_cache_attacks.py), and one build of them (lkfmu._aot.build, as `lkfmu build` does)
shared by those tests: a build costs about 15 s of CPU (numba.pycc and gcc), the same for one
kernel as for five, and each test that needs a module only reads it or copies the cache first."""

import fcntl
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

KERNELS = '''
import numpy as np
from lkfmu._jit import kernel

@kernel
def scaled(x):
    return 2.5 * x + 1.0

@kernel
def ramp(n):
    return np.arange(n) * 0.5  # an array: numba's runtime (NRT)

@kernel
def hashed(text):
    return hash(text)  # the hash secret's symbols

@kernel
def total(values):
    return values.sum() + values.ndim  # an array's sum: what its dtype and layout must match

@kernel
def scaled_twice(x):
    return scaled(scaled(x))  # another kernel: numba types it as its dispatcher
'''

TUPLE_KERNELS = '''
import numpy as np
from lkfmu._jit import kernel

@kernel
def head_sum(p):
    a = p[0]
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i]
    return s
'''

# what the build's run calls: KERNELS' scalar, array and hash kernels (4 signatures), TUPLE_KERNELS'
# head_sum with a tuple of one float64 array (1)
CALLS = ("import numpy as np, kernels_here as k, tuple_kernels as t; k.scaled(3.0); k.ramp(4); k.hashed('lkfmu'); "
         "k.total(np.arange(5.0)); t.head_sum((np.arange(4.0),))")
SIGNATURES = 5


def environment(folder: Path) -> dict:
    """The environment of a process that imports the kernel modules in `folder` with its cache."""
    return {**os.environ, "LKFMU_CACHE_DIR": str(folder / "cache"), "PYTHONPATH": f"{ROOT}:{folder}"}


def built(folder: Path) -> dict:
    """KERNELS (as kernels_here.py) and TUPLE_KERNELS (tuple_kernels.py) in `folder`, compiled
    ahead of time into `folder`/cache once, however many processes ask at once (pytest-xdist's
    workers: the first builds, the others wait and read what it said): {"folder", "cache",
    "line": what lkfmu._aot.build said}."""
    folder.mkdir(parents=True, exist_ok=True)
    said = folder / "build.json"
    with open(folder / "build.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not said.is_file():
            (folder / "kernels_here.py").write_text(KERNELS)
            (folder / "tuple_kernels.py").write_text(TUPLE_KERNELS)
            code = f"import json, sys\nfrom lkfmu._aot import build\nprint(json.dumps(build([[sys.executable, '-c', {CALLS!r}]])))"
            done = subprocess.run([sys.executable, "-c", code], cwd=folder, env=environment(folder), capture_output=True,
                                  text=True, timeout=600)
            assert done.returncode == 0, done.stderr
            said.write_text(done.stdout.splitlines()[-1])
    return {"folder": folder, "cache": folder / "cache", "line": json.loads(said.read_text())}
