"""The modified Fiala tire (eqs. 6, 7, 11, 13) against its closed-form properties."""

import math

import numpy as np
import pytest

from lkfmu.tire import braking_eta, lateral_force, longitudinal_force, slip_limit_angle

C, MU, FZ = 80_000.0, 1.0, 5000.0


@pytest.mark.parametrize("eta", [1.0, 0.6, 0.2])
def test_small_slip_slope_is_minus_cornering_stiffness(eta):
    for alpha in (1e-6, -1e-6, 1e-5):
        assert lateral_force(alpha, eta, MU, FZ, C) / alpha == pytest.approx(-C, rel=1e-3)


@pytest.mark.parametrize("eta", [1.0, 0.5])
def test_saturates_at_eta_mu_fz_beyond_slip_limit(eta):
    limit = slip_limit_angle(eta, MU, FZ, C)
    assert limit == pytest.approx(math.atan(3 * MU * eta * FZ / C))  # eq. 11
    for alpha in (limit, limit * 1.5, 0.5, 1.2):
        assert lateral_force(alpha, eta, MU, FZ, C) == -eta * MU * FZ
        assert lateral_force(-alpha, eta, MU, FZ, C) == eta * MU * FZ


@pytest.mark.parametrize("eta", [1.0, 0.3])
def test_continuous_with_zero_slope_at_slip_limit(eta):
    limit = slip_limit_angle(eta, MU, FZ, C)
    below = lateral_force(limit * (1 - 1e-9), eta, MU, FZ, C)
    assert below == pytest.approx(-eta * MU * FZ, rel=1e-6)
    slope = (lateral_force(limit * (1 - 1e-6), eta, MU, FZ, C)
             - lateral_force(limit * (1 - 2e-6), eta, MU, FZ, C)) / (limit * 1e-6)
    assert abs(slope) < 1e-3 * C


def test_odd_and_bounded_by_saturation():
    for alpha in np.linspace(-1.0, 1.0, 401):
        force = lateral_force(alpha, 0.8, MU, FZ, C)
        assert lateral_force(-alpha, 0.8, MU, FZ, C) == pytest.approx(-force, abs=1e-9)
        assert abs(force) <= 0.8 * MU * FZ * (1 + 1e-12)
        assert force * alpha <= 0


def test_braking_coefficient_and_longitudinal_force():
    assert braking_eta(0.0) == 1.0
    assert braking_eta(0.6) == pytest.approx(0.8)  # eq. 13
    assert braking_eta(-0.6) == pytest.approx(0.8)
    assert longitudinal_force(-0.5, MU, FZ) == -0.5 * FZ  # eq. 6
