"""Nonlinear model predictive control on the paper's vehicle model (controller.kind = "mpc").

The controller (and its kernels) is imported at its first use, not with the configuration that
every scenario's parsing needs."""

from lkfmu.control.mpc.config import MPC_FIELDS, MpcConfig

__all__ = ["MPC_FIELDS", "MpcConfig", "MpcController"]


def __getattr__(name: str):
    if name == "MpcController":
        from lkfmu.control.mpc.controller import MpcController

        return MpcController
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
