"""The exceptions lkfmu raises; each names what was wrong."""


class LkfmuError(Exception):
    """Base class of every error raised by lkfmu."""


class ModelDomainError(LkfmuError, ValueError):
    """A state or input lies outside the vehicle model's domain (Assumption 4, eq. 13)."""


class RoadError(LkfmuError, ValueError):
    """A road, track or obstacle definition is invalid (e.g. eq. 15 violated)."""


class ScenarioError(LkfmuError, ValueError):
    """A scenario file is invalid; the message names the file, the field and the allowed range."""
