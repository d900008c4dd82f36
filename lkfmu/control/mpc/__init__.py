"""Nonlinear model predictive control on the paper's vehicle model (controller.kind = "mpc")."""

from lkfmu.control.mpc.config import MPC_FIELDS, MpcConfig
from lkfmu.control.mpc.controller import MpcController

__all__ = ["MPC_FIELDS", "MpcConfig", "MpcController"]
