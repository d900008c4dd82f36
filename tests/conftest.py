import numpy as np
import pytest

from lkfmu.params import paper_parameters, static_parameters


@pytest.fixture(params=["paper", "static"])
def params(request):
    return {"paper": paper_parameters, "static": static_parameters}[request.param]()


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)


def _missing(message: str):
    """Skip for want of something, except in CI, which installs it: there the test fails."""
    import os

    if os.environ.get("CI") == "true":
        pytest.fail(message + " (CI installs it: see .ci/run)")
    pytest.skip(message)


def require_tool(path_or_name: str, why: str) -> str:
    """The tool's path, or a skip (a failure in CI) where it is missing."""
    import shutil

    return shutil.which(path_or_name) or _missing(f"{path_or_name} not found: {why}")


def require_files(pattern: str, why: str) -> list[str]:
    """The files matching a glob, or a skip (a failure in CI) where there are none."""
    import glob

    return sorted(glob.glob(pattern)) or _missing(f"nothing matches {pattern}: {why}")


@pytest.fixture(scope="session")
def fmi2_fmus(tmp_path_factory):
    """Both FMI 2.0 FMUs, built once per test session (with the C-host shim where gcc is found)."""
    from lkfmu.fmu.build import build_fmus

    return build_fmus(tmp_path_factory.mktemp("fmi2_fmus"), force=True)


@pytest.fixture(scope="session")
def fmi3_fmus(tmp_path_factory):
    """Both FMI 3.0 FMUs (pythonfmu3), built once per test session."""
    from lkfmu.fmu.build import build_fmus

    return build_fmus(tmp_path_factory.mktemp("fmi3_fmus"), force=True, fmi=3)
