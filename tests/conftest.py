import numpy as np
import pytest

from lkfmu.params import paper_parameters, static_parameters


@pytest.fixture(params=["paper", "static"])
def params(request):
    return {"paper": paper_parameters, "static": static_parameters}[request.param]()


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


def require_tool(path_or_name: str, why: str) -> str:
    """The tool's path; skips where it is missing, except in CI, which installs it (then fails)."""
    import os
    import shutil

    found = shutil.which(path_or_name)
    if found:
        return found
    message = f"{path_or_name} not found: {why}"
    if os.environ.get("CI") == "true":
        pytest.fail(message + " (CI installs it: see .ci/run)")
    pytest.skip(message)


def require_files(pattern: str, why: str) -> list[str]:
    """The files matching a glob; skips where there are none, except in CI (then fails)."""
    import glob
    import os

    found = sorted(glob.glob(pattern))
    if found:
        return found
    message = f"nothing matches {pattern}: {why}"
    if os.environ.get("CI") == "true":
        pytest.fail(message + " (CI installs it: see .ci/run)")
    pytest.skip(message)
