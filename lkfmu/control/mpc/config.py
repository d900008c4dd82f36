"""The MPC's settings: the `[mpc]` table of a scenario and the validated `MpcConfig`.

`MPC_FIELDS` lists the table's fields (name, type, range, default, doc); `lkfmu.scenario` turns
them into its SCHEMA's `[mpc]` table, so the FMU exposes them as `mpc.*` parameters. The bounds,
vmax and the slip limit are the scenario's `[controller]` fields, shared with Algorithm 1.
"""

from dataclasses import dataclass

from lkfmu.params import VehicleParams

# name: (type, low, high, default, doc)
MPC_FIELDS = {
    "period": (float, 1e-3, 1.0, 0.02, "control period: each command is held this long [s]"),
    "horizon": (float, 0.05, 10.0, 1.5, "prediction horizon [s]"),
    "intervals": (int, 2, 200, 20, "shooting intervals: the first one period long, the others equal [-]"),
    "predict_step": (float, 1e-4, 1.0, 0.08, "largest RK4 step of the prediction (shorter at low speed, for stability) [s]"),
    "max_iterations": (int, 1, 50, 1, "Gauss-Newton SQP iterations per sample (1: real-time iteration) [-]"),
    "w_lateral": (float, 0.0, 1e6, 1.0, "weight of the squared deviation from the ideal line [1/(m^2 s)]"),
    "w_heading": (float, 0.0, 1e6, 1.0, "weight of the squared heading error to the ideal line [1/(rad^2 s)]"),
    "w_speed": (float, 0.0, 1e6, 0.05, "weight of the squared speed error to the speed reference (vmax, less before and in bends) [s/m^2]"),
    "w_steering_rate": (float, 0.0, 1e6, 0.05, "weight of the squared steering rate [s/rad^2]"),
    "w_braking_rate": (float, 0.0, 1e6, 0.01, "weight of the squared braking-ratio rate [s]"),
    "w_terminal_lateral": (float, 0.0, 1e6, 2.0, "terminal weight of the squared deviation [1/m^2]"),
    "w_terminal_heading": (float, 0.0, 1e6, 2.0, "terminal weight of the squared heading error [1/rad^2]"),
    "lateral_acceleration_fraction": (float, 0.05, 1.0, 0.85, "the speed reference's lateral acceleration in bends, a fraction of mu g [-]"),
    "braking_fraction": (float, 0.0, 1.0, 0.3, "the speed reference's deceleration before bends, a fraction of mu g (0: no preview) [-]"),
    "slack_linear": (float, 0.0, 1e9, 10.0, "L1 weight of each soft constraint's slack [1/m or 1/rad]"),
    "slack_quadratic": (float, 1e-6, 1e9, 1e3, "L2 weight of each soft constraint's slack [1/m^2 or 1/rad^2]"),
    "lane_margin": (float, 0.0, 5.0, 0.05, "footprint margin kept to the lane edges [m]"),
    "obstacle_margin": (float, 0.0, 5.0, 0.2, "footprint margin kept to obstacle boxes [m]"),
    "steering_rate_limit": (float, 1e-3, 1e4, 10.0, "hard bound on the steering rate [rad/s] (the actuator's slew limit)"),
    "braking_rate_limit": (float, 1e-3, 1e5, 100.0, "hard bound on the braking-ratio rate [1/s] (the actuator's slew limit)"),
    "stop_trigger": (float, 0.05, 1.0, 0.5, "no passage: braking to a stop begins when it needs this fraction of the largest deceleration [-]"),
}


def _with_mpc_fields(cls):
    """`cls` with one field per MPC_FIELDS entry (its type and default), after its own: the
    table is the one source of the settings, their defaults and (checked when a scenario is
    loaded) their ranges."""
    cls.__annotations__.update({name: kind for name, (kind, *_) in MPC_FIELDS.items()})
    for name, (_, _, _, default, _) in MPC_FIELDS.items():
        setattr(cls, name, default)
    return dataclass(frozen=True)(cls)


@_with_mpc_fields
class MpcConfig:
    """Everything the MPC needs besides the road: the shared [controller] fields below, then the
    MPC_FIELDS (validated by `lkfmu.scenario`)."""

    vehicle: VehicleParams
    vmax: float  # m/s
    slip_limit: float  # soft bound on |alpha| [rad] (the 4 deg penalty limit)
    delta_bounds: tuple[float, float]  # rad (Table 2)
    beta_bounds: tuple[float, float]  # (Sec. II-C)

    def __post_init__(self):  # the one check across fields (each field's range is the scenario's)
        if not self.horizon > self.period:
            raise ValueError(f"mpc.horizon ({self.horizon} s) must exceed mpc.period ({self.period} s)")

    @property
    def interval_lengths(self) -> tuple[float, ...]:
        """The shooting grid: one period, then equal intervals to the horizon [s]."""
        rest = (self.horizon - self.period) / (self.intervals - 1)
        return (self.period,) + (rest,) * (self.intervals - 1)
