import numpy as np
import pytest

from lkfmu.params import paper_parameters, static_parameters


@pytest.fixture(params=["paper", "static"])
def params(request):
    return {"paper": paper_parameters, "static": static_parameters}[request.param]()


@pytest.fixture
def rng():
    return np.random.default_rng(20261213)
