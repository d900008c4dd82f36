"""Controllers side by side behind one interface (`lkfmu.control.base.Controller`).

`CONTROLLER_KINDS` maps a scenario's `controller.kind` to the module and class that implement
it; a module is imported only when its kind is asked for.
"""

from importlib import import_module

from lkfmu.control.base import STATUS_NAMES, Controller, Decision

CONTROLLER_KINDS = {
    "paper": ("lkfmu.control.paper", "LaneKeepingController"),  # Algorithm 1 of the paper
    "mpc": ("lkfmu.control.mpc", "MpcController"),  # nonlinear MPC, real-time iterations
}

__all__ = ["CONTROLLER_KINDS", "STATUS_NAMES", "Controller", "Decision", "controller_class",
           "make_controller"]


def controller_class(kind: str) -> type:
    """The class of a controller kind."""
    try:
        module, name = CONTROLLER_KINDS[kind]
    except KeyError:
        raise ValueError(f"unknown controller kind {kind!r} (known: {', '.join(CONTROLLER_KINDS)})") from None
    return getattr(import_module(module), name)


def make_controller(scenario) -> Controller:
    """The controller of a validated scenario (its `controller.kind`)."""
    return controller_class(scenario.kind).from_scenario(scenario)
