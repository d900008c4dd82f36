"""The modified Fiala tire model (eqs. 6, 7, 11, 13)."""

import math

from lkfmu._jit import kernel


@kernel
def braking_eta(beta):
    """Braking-dependent coefficient eta = sqrt(1 - beta^2) (eq. 13); needs |beta| < 1."""
    return math.sqrt(1.0 - beta * beta)


@kernel
def longitudinal_force(beta, mu, fz):
    """Longitudinal tire force in the tire frame, f_x = beta mu F_z (eq. 6)."""
    return beta * mu * fz


@kernel
def slip_limit_angle(eta, mu, fz, c_alpha):
    """Slip angle at which the tire saturates, alpha_sl = atan(3 mu eta F_z / C_alpha) (eq. 11)."""
    return math.atan(3.0 * mu * eta * fz / c_alpha)


@kernel
def lateral_force(alpha, eta, mu, fz, c_alpha):
    """Lateral tire force in the tire frame, modified Fiala model (eq. 7).

    The regimes switch on |alpha| (the text writes alpha < alpha_sl); the force is continuous
    and has zero slope at alpha_sl, and saturates at eta mu F_z.
    """
    saturation = eta * mu * fz
    if abs(alpha) >= slip_limit_angle(eta, mu, fz, c_alpha):
        return -saturation * math.copysign(1.0, alpha)  # (7b)
    return _unsaturated(math.tan(alpha), saturation, c_alpha)


@kernel
def _unsaturated(t, saturation, c_alpha):
    """(7a) at t = tan(alpha), saturation = eta mu F_z."""
    return (-c_alpha * t
            + c_alpha ** 2 / (3.0 * saturation) * abs(t) * t
            - c_alpha ** 3 / (27.0 * saturation ** 2) * t ** 3)


@kernel
def lateral_force_slopes(alpha, eta, limit, mu, fz, c_alpha):
    """`lateral_force` and its derivatives in alpha and in eta, (force, d/d alpha, d/d eta), with
    one tan; limit: the slip limit angle (eq. 11) at eta, worked out by the caller."""
    saturation = eta * mu * fz
    if abs(alpha) >= limit:
        sign = math.copysign(1.0, alpha)
        return -saturation * sign, 0.0, -mu * fz * sign  # (7b): -eta mu F_z sign(alpha)
    t = math.tan(alpha)
    d_t = -c_alpha + 2.0 * c_alpha ** 2 / (3.0 * saturation) * abs(t) - c_alpha ** 3 / (9.0 * saturation ** 2) * t * t
    d_saturation = (-c_alpha ** 2 / (3.0 * saturation ** 2) * abs(t) * t
                    + 2.0 * c_alpha ** 3 / (27.0 * saturation ** 3) * t ** 3)
    return _unsaturated(t, saturation, c_alpha), d_t * (1.0 + t * t), d_saturation * mu * fz
