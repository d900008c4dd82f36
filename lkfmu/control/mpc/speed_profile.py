"""The speed the road ahead allows: the curvature-aware reference of the MPC's speed cost.

A bend of curvature kappa driven at speed v asks the lateral acceleration v^2 |kappa|, which the
tires give up to mu g (mu g = 9.81 m/s^2 on dry road); the reference keeps a fraction f_lat of it,

    v_bend(s) = min(vmax, sqrt(f_lat mu g / |kappa(s)|)),

and previews it by the braking that reaches every bend's speed by its entry at the deceleration
f_brake mu g (the backward pass of the usual forward-backward speed profile):

    v_ref(s) = min over s' >= s of sqrt(v_bend(s')^2 + 2 f_brake mu g (s' - s)).

Braking in the bend itself costs lateral grip (eta = sqrt(1 - beta^2), eq. 13), so the reference
slows the car on the straight before it. kappa is the centre line's (the Frenet frame's), so a
straight road, detours included, keeps v_ref = vmax. The MPC reads v_ref at each node's station
in the plan it linearises about and holds it over the iteration (its slope along the road is
left out of the Gauss-Newton step).
"""

import math

import numpy as np

from lkfmu._jit import kernel
from lkfmu.control.mpc.frenet import U, centre_frame
from lkfmu.params import GRAVITY

SPACING = 0.5  # m between the profile's stations along the centre line


class SpeedProfile:
    """v_ref along a centre line (its `LineArrays`), tabulated at its parameter u; `at(u)`
    interpolates."""

    def __init__(self, line, vmax: float, mu: float, lateral_fraction: float, braking_fraction: float):
        self.u, self.speed = _profile(line, float(vmax), lateral_fraction * mu * GRAVITY,
                                      2.0 * braking_fraction * mu * GRAVITY, 2.0)

    def at(self, u) -> np.ndarray:
        """v_ref at centre-line parameters u (the ends' values beyond them)."""
        return np.interp(u, self.u, self.speed)


@kernel
def speeds_at(xs, stations, speeds, out):
    """`SpeedProfile.at` of the plan's nodes xs (N+1, 6) into out, from its `u` and `speed`."""
    out[:] = np.interp(xs[:, U], stations, speeds)


@kernel
def _profile(line, vmax, lateral, braking, square):
    """`SpeedProfile`'s stations u, about SPACING m of arc apart from the line's start to its end
    (u is X or chord length, g = |c'(u)|: the next one SPACING / g further), and v_ref at them:
    v_bend (lateral = f_lat mu g), then the backward pass over the trapezoid rule's arcs (braking
    = 2 f_brake mu g). `square` is 2.0, passed at run time: v^2 is then libm's pow(v, 2), as numpy's
    `v ** 2`, where LLVM would put v * v for a constant 2.0 (the two differ in the last bit for
    about one value in 1,300)."""
    end = line.breaks[-1]
    u, g, kappa = [line.breaks[0]], [], []
    while True:
        _, _, _, metric, curvature = centre_frame(line, u[-1])
        g.append(metric)
        kappa.append(abs(curvature))
        if not u[-1] < end:
            break
        u.append(min(end, u[-1] + SPACING / metric))
    speed = np.empty(len(u))
    for i in range(len(u)):
        speed[i] = vmax if kappa[i] == 0.0 else min(vmax, math.sqrt(lateral / kappa[i]))
    for i in range(len(u) - 2, -1, -1):
        arc = (u[i + 1] - u[i]) * 0.5 * (g[i + 1] + g[i])
        speed[i] = min(speed[i], math.sqrt(speed[i + 1] ** square + braking * arc))
    return np.array(u), speed
