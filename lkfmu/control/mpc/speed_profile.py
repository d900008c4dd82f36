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

import numpy as np

from lkfmu._jit import kernel
from lkfmu.control.mpc.frenet import U, centre_frame
from lkfmu.params import GRAVITY

SPACING = 0.5  # m between the profile's stations along the centre line


class SpeedProfile:
    """v_ref along a centre line (its `LineArrays`), tabulated at its parameter u; `at(u)`
    interpolates."""

    def __init__(self, line, vmax: float, mu: float, lateral_fraction: float, braking_fraction: float):
        breaks = line.breaks
        start, end = float(breaks[0]), float(breaks[-1])
        frames = [centre_frame(line, start)]
        u = [start]
        while u[-1] < end:  # about SPACING m of arc apart (u is X or chord length, g = |c'(u)|)
            u.append(min(end, u[-1] + SPACING / frames[-1][3]))
            frames.append(centre_frame(line, u[-1]))
        self.u = np.array(u)
        g = np.array([frame[3] for frame in frames])
        kappa = np.abs(np.array([frame[4] for frame in frames]))
        lateral = lateral_fraction * mu * GRAVITY
        with np.errstate(divide="ignore"):
            bend = np.minimum(vmax, np.sqrt(lateral / kappa))
        arc = np.diff(self.u) * 0.5 * (g[1:] + g[:-1])
        braking = 2.0 * braking_fraction * mu * GRAVITY
        speed = bend.copy()
        for i in range(len(speed) - 2, -1, -1):
            speed[i] = min(speed[i], np.sqrt(speed[i + 1] ** 2 + braking * arc[i]))
        self.speed = speed

    def at(self, u) -> np.ndarray:
        """v_ref at centre-line parameters u (the ends' values beyond them)."""
        return np.interp(u, self.u, self.speed)


@kernel
def speeds_at(xs, stations, speeds, out):
    """`SpeedProfile.at` of the plan's nodes xs (N+1, 6) into out, from its `u` and `speed`."""
    out[:] = np.interp(xs[:, U], stations, speeds)
