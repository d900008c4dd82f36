"""What a command loads before it works: `lkfmu --help` none of the heavy packages, numba's
first kernel load not scipy.linalg (yet BLAS kernels and scipy.linalg still work)."""

import json
import os
import subprocess
import sys
from pathlib import Path



ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, cwd: Path) -> dict:
    """Run `code` in a fresh interpreter on this tree (outside it, so that the path is the
    tree's, not the folder's) and return the JSON it prints last."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def test_help_loads_none_of_the_packages_a_run_needs(tmp_path):
    loaded = _python("import json, sys\nfrom harness.cli import build_parser\nbuild_parser().format_help()\n"
                     "print(json.dumps(sorted(m for m in ('numba', 'rerun', 'fmpy', 'can', 'cantools', 'scipy', "
                     "'cryptography', 'matplotlib', 'dask') if m in sys.modules)))", tmp_path)
    assert loaded == []


def test_a_kernel_load_leaves_scipy_linalg_out_and_blas_still_serves(tmp_path):
    code = """
import json, sys
import numpy as np
from lkfmu.scenario import resolve_scenario
resolve_scenario("table4")  # the road's kernels: numba's first load
before = "scipy.linalg" in sys.modules
import numba
@numba.njit
def product(a, b):
    return np.dot(a, b)  # BLAS dgemm through scipy's cython_blas
rng = np.random.default_rng(1)
a, b = rng.normal(size=(5, 4)), rng.normal(size=(4, 3))
import scipy.linalg
m = rng.normal(size=(4, 4)) + 4 * np.eye(4)
x = scipy.linalg.solve(m, b)
print(json.dumps({"linalg_before": before, "dot_error": float(abs(product(a, b) - a @ b).max()),
                  "solve_error": float(abs(m @ x - b).max())}))
"""
    result = _python(code, tmp_path)
    assert result["linalg_before"] is False
    assert result["dot_error"] < 1e-12
    assert result["solve_error"] < 1e-12
