"""Vehicle parameters (Table 1) as validated, immutable data.

`VehicleParams` is a NamedTuple so that the compiled kernels can take it as it is. Build it with
`paper_parameters()` (Table 1 as printed) or `static_parameters()` (vertical loads from the
static weight distribution, Assumption 2), or `vehicle_parameters(**fields)` for your own car.
"""

import math
from typing import NamedTuple

GRAVITY = 9.81  # m/s^2


class VehicleParams(NamedTuple):
    """Parameters of the 3-DOF four-wheel model, SI units."""

    m: float  # vehicle mass [kg]
    jz: float  # yaw inertia [kg m^2]
    lf: float  # CoG to front axle [m]
    lr: float  # CoG to rear axle [m]
    wt: float  # track width [m]
    mu: float  # road friction coefficient [-] (Assumption 3)
    c_alpha: float  # cornering stiffness of one tire [N/rad]
    fz_front: float  # vertical load of each front wheel [N] (Assumption 2)
    fz_rear: float  # vertical load of each rear wheel [N]
    front_overhang: float  # front axle to front bumper [m] (footprint only)
    rear_overhang: float  # rear axle to rear bumper [m] (footprint only)


VEHICLE_DOCS = {
    "m": "vehicle mass [kg]",
    "jz": "yaw inertia J_z [kg m^2]",
    "lf": "distance from the CoG to the front axle [m]",
    "lr": "distance from the CoG to the rear axle [m]",
    "wt": "track width w_t [m]",
    "mu": "road friction coefficient [-]",
    "c_alpha": "cornering stiffness of one tire [N/rad]",
    "fz_front": "vertical load of each front wheel [N]",
    "fz_rear": "vertical load of each rear wheel [N]",
    "front_overhang": "front axle to front bumper (footprint only) [m]",
    "rear_overhang": "rear axle to rear bumper (footprint only) [m]",
}

_POSITIVE = ("m", "jz", "lf", "lr", "wt", "c_alpha", "fz_front", "fz_rear")
_NON_NEGATIVE = ("front_overhang", "rear_overhang")


def vehicle_parameters(**fields: float) -> VehicleParams:
    """Build and validate a parameter set; every field must be given."""
    missing = set(VehicleParams._fields) - set(fields)
    unknown = set(fields) - set(VehicleParams._fields)
    if missing or unknown:
        raise ValueError(
            f"vehicle parameters: missing {sorted(missing)}, unknown {sorted(unknown)}"
        )
    for name, value in fields.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            raise ValueError(f"vehicle parameter {name} must be a finite number, got {value!r}")
    for name in _POSITIVE:
        if fields[name] <= 0:
            raise ValueError(f"vehicle parameter {name} must be > 0, got {fields[name]}")
    for name in _NON_NEGATIVE:
        if fields[name] < 0:
            raise ValueError(f"vehicle parameter {name} must be >= 0, got {fields[name]}")
    if not 0 < fields["mu"] <= 1:
        raise ValueError(f"vehicle parameter mu must be in (0, 1], got {fields['mu']}")
    return VehicleParams(**{name: float(fields[name]) for name in VehicleParams._fields})


_TABLE_1 = dict(m=2050.0, jz=3344.0, lf=1.43, lr=1.47, wt=1.63, mu=1.0, c_alpha=80_000.0,
                front_overhang=0.9, rear_overhang=1.0)


def paper_parameters() -> VehicleParams:
    """Table 1 as printed, including its vertical loads (which sum to 2.4 m g)."""
    return vehicle_parameters(**_TABLE_1, fz_front=26_719.0, fz_rear=21_295.0)


def static_parameters() -> VehicleParams:
    """Table 1 with the loads of the static weight distribution (Assumption 2)."""
    wheelbase = _TABLE_1["lf"] + _TABLE_1["lr"]
    weight = _TABLE_1["m"] * GRAVITY
    return vehicle_parameters(
        **_TABLE_1,
        fz_front=weight * _TABLE_1["lr"] / (2 * wheelbase),
        fz_rear=weight * _TABLE_1["lf"] / (2 * wheelbase),
    )


PARAMETER_SETS = {"paper": paper_parameters, "static": static_parameters}
