"""What the bus nodes are run with (`lkfmu ecu`, `lkfmu plant`)."""

from dataclasses import dataclass, field
from pathlib import Path

from harness.can.actuator import ActuatorLimits


@dataclass(frozen=True)
class NodeOptions:
    bus: str  # python-can INTERFACE:CHANNEL (not the in-process virtual bus)
    directory: Path  # the run directory (frame logs go there)
    time_scale: float = 1.0  # wall seconds per simulated second
    limits: ActuatorLimits = field(default_factory=ActuatorLimits)  # the plant's actuator; the ECU's checks
    secoc_key: bytes | None = field(default=None, repr=False)  # authenticate the commands
    feedback_wait: float = 60.0  # ECU: wall s to wait for the first feedback set (and lane set)
    lane_from: str = "scenario"  # ECU: the road from the scenario file or the camera's lane set ("bus")
    ready: object = lambda: None  # called when the node listens (the launcher starts the plant then)
    step: float = 1e-3  # plant: the vehicle FMU's fixed step [s]
    vehicle_fmu: Path | None = None  # plant: the FMU (default: the built VehicleDynamics.fmu)
    fmu_dir: Path = Path("build") / "fmu"
