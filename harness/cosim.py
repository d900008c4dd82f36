"""The co-simulation master: the controller FMU and a vehicle FMU, stepped to the samples.

At each communication point the master reads the vehicle's state, gives it to the controller
and reads the controller's outputs (Gauss-Seidel, controller first, no delay). When the
controller starts a sample, the master covers it in `plant_substeps(duration, step)` equal
communication steps, as the in-process simulation does, so both runs agree to the bit; with a
bus, steps are also split where a cyclic frame falls due.
"""

import copy
import time as clock
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fmpy.fmi1 import FMICallException

from harness.can.loop import CanLoop, CanOptions
from harness.can.network import CanError
from harness.fmu_unit import FmuUnit, HarnessError
from lkfmu import interrupt
from lkfmu.control import STATUS_NAMES, Decision
from lkfmu.scenario import Scenario, scenario_from_data
from lkfmu.simulation import (COMPLETED, END_TOLERANCE, INTERRUPTED, STOPPED, RunResult, VehicleAtRest,
                              interrupted_message)
from lkfmu.trace import Trace
from lkfmu.vehicle import STATE_NAMES, VX, plant_substeps

COMMAND = ("delta", "beta")
SAMPLE_REALS = ("delta", "beta", "dt", "cost", "cost_position", "cost_orientation",
                "cost_speed", "cost_slip", "alpha_front_predicted", "alpha_rear_predicted",
                "solve_time", *(f"predicted.{n}" for n in STATE_NAMES))
SAMPLE_INTEGERS = ("sample", "solver_status", "iterations", "evaluations")
SAMPLE_FLAGS = ("lane_departure_warning", "collision_warning")
RISK_REALS = ("tlc", "ttc", "obstacle_clearance")
FMU_ERROR = "fmu_error"  # run status: an FMU call failed while stepping (the FMU's message says why)
CAN_ERROR = "can_error"  # run status: the bus failed (frames did not arrive, a send failed)


@dataclass(frozen=True)
class CosimOptions:
    """How to co-simulate: FMU files, overrides of the scenario's step and stop time."""

    controller_fmu: Path
    vehicle_fmu: Path
    cache: Path  # where FMUs are extracted
    step: float | None = None  # largest communication step [s]; default: simulation.step
    stop_time: float | None = None  # default: simulation.t_end (also sets dt_max = t_end / N_d)
    can: "CanOptions | None" = None  # None: commands go straight to the vehicle
    log_directory: Path | None = None  # where the CAN frame logs go


def with_overrides(scenario: Scenario, step=None, stop_time=None) -> Scenario:
    """The scenario with another base step or end time, validated as a file would be."""
    data = copy.deepcopy(scenario.data)
    if step is not None:
        data["simulation"]["step"] = step
    if stop_time is not None:
        data["simulation"]["t_end"] = stop_time
    source = Path(scenario.source)
    return scenario_from_data(data, scenario.source, source.parent if source.is_file() else None)


def _decision(reals: dict, integers: dict) -> Decision:
    return Decision(
        delta=reals["delta"], beta=reals["beta"], dt=reals["dt"],
        cost={"position": reals["cost_position"], "orientation": reals["cost_orientation"],
              "speed": reals["cost_speed"], "slip": reals["cost_slip"], "total": reals["cost"]},
        alpha_front=reals["alpha_front_predicted"], alpha_rear=reals["alpha_rear_predicted"],
        predicted_state=np.array([reals[f"predicted.{n}"] for n in STATE_NAMES]),
        iterations=integers["iterations"], evaluations=integers["evaluations"],
        status=STATUS_NAMES[integers["solver_status"]], wall_time=reals["solve_time"])


def cosimulate(scenario: Scenario, options: CosimOptions, sinks=(), progress=None) -> RunResult:
    """Co-simulate a scenario given as a file; same result object as the in-process run."""
    if not Path(scenario.source).is_file():
        raise HarnessError("the co-simulation needs a scenario file (the FMUs load it by path)")
    if options.step is not None or options.stop_time is not None:
        scenario = with_overrides(scenario, options.step, options.stop_time)
    parameters = {"scenario": str(Path(scenario.source).resolve()),
                  "simulation.step": scenario.step, "simulation.t_end": scenario.t_end}
    started = clock.perf_counter()
    trace = Trace(scenario, sinks)
    units = [FmuUnit(options.controller_fmu, "controller", options.cache)]
    try:
        units.append(FmuUnit(options.vehicle_fmu, "vehicle", options.cache))
        controller, vehicle = units
        controller.require(inputs=STATE_NAMES, outputs=SAMPLE_REALS + SAMPLE_INTEGERS + SAMPLE_FLAGS + RISK_REALS)
        vehicle.require(inputs=COMMAND, outputs=STATE_NAMES)
        for unit in units:
            unit.start(0.0, scenario.t_end, parameters)
        bus = CanLoop(options.can, options.log_directory, trace.event) if options.can else None
        try:
            status, message = _step(scenario, controller, vehicle, trace, progress, bus)
        finally:
            extra = {"can": bus.report()} if bus else {}
            if bus:
                bus.close()
    finally:
        for unit in units:
            unit.close()
    return RunResult(scenario, trace, status, message, clock.perf_counter() - started, extra)


def _steps(t: float, duration: float, n: int, bus) -> list[tuple[float, float]]:
    """(start, length) of a sample's communication steps: n equal steps of duration / n, as
    run_closed_loop takes them, split where a cyclic frame falls due in between."""
    equal = [(t + duration * i / n, duration / n) for i in range(n)]
    due = [c for c in (bus.controller.cyclic_due(t + duration) if bus else []) if c > t + 1e-9]
    if not due:
        return equal
    points = sorted({start for start, _ in equal} | set(due) | {t + duration})
    points = [p for k, p in enumerate(points) if k == 0 or p - points[k - 1] > 1e-9]
    return list(zip(points[:-1], np.diff(points)))


def _step(scenario: Scenario, controller: FmuUnit, vehicle: FmuUnit, trace: Trace, progress, bus):
    """The stepping loop; returns (status, message)."""
    t = 0.0
    status, message = COMPLETED, f"co-simulated {scenario.t_end} s"
    trace.event(0.0, "info", f"scenario {scenario.name} started (FMU co-simulation"
                              f"{', commands over CAN' if bus else ''})")
    try:
        state = vehicle.get_reals(STATE_NAMES)
        trace.record_step(0.0, 0, state, 0.0, 0.0)
        while t < scenario.t_end - END_TOLERANCE:
            seen = bus.controller_state(t, state) if bus else state
            controller.set(dict(zip(STATE_NAMES, seen)))
            reals = dict(zip(SAMPLE_REALS, controller.get_reals(SAMPLE_REALS)))
            integers = dict(zip(SAMPLE_INTEGERS, controller.get_integers(SAMPLE_INTEGERS)))
            sample = integers["sample"]
            duration = min(reals["dt"], scenario.t_end - t)  # as run_closed_loop, to the bit
            n = plant_substeps(duration, scenario.step)
            trace.record_sample(t, sample, _decision(reals, integers), duration)
            if bus:
                flags = dict(zip(SAMPLE_FLAGS, controller.get_booleans(SAMPLE_FLAGS)))
                risk = dict(zip(RISK_REALS, controller.get_reals(RISK_REALS)))
                bus.new_sample(t, {**reals, **integers, **flags, **risk})
            steps = _steps(t, duration, n, bus)
            for k, (now, h) in enumerate(steps):
                interrupt.check()
                if bus:
                    bus.wait_until(now)
                delta, beta = bus.command(now, h) if bus else (reals["delta"], reals["beta"])
                vehicle.set({"delta": delta, "beta": beta})
                for unit in (vehicle, controller):
                    unit.fmu.doStep(currentCommunicationPoint=now, communicationStepSize=h)
                state = vehicle.get_reals(STATE_NAMES)
                end = steps[k + 1][0] if k + 1 < len(steps) else t + duration
                trace.record_step(end, sample, state, delta, beta)
                if state[VX] <= 0.0:  # at rest (our vehicle's stopped regime), or an external one's
                    raise VehicleAtRest(end)
            t += duration
            if progress is not None:
                progress(t / scenario.t_end)
    except VehicleAtRest as stop:
        status, message, t = STOPPED, str(stop), stop.time
        trace.event(t, "info", message)
    except KeyboardInterrupt as signal:
        status, message = INTERRUPTED, interrupted_message(signal, t)
        trace.event(t, "warn", message)
    except CanError as error:
        status, message = CAN_ERROR, str(error)
        trace.event(t, "error", message)
    except FMICallException as error:  # the FMU logged why
        if interrupt.pending():  # a signal that reached FMU code (pythonfmu makes it an error)
            status, message = INTERRUPTED, interrupted_message(KeyboardInterrupt(interrupt.pending()), t)
            trace.event(t, "warn", message)
        else:
            failed = next((u for u in (vehicle, controller)
                           if any(level in ("error", "fatal") for level, _ in u.messages)), vehicle)
            status, message = FMU_ERROR, f"{failed.name} FMU: {failed.last_error()} ({error})"
            trace.event(t, "error", message)
    trace.event(t, "info", f"scenario {scenario.name} ended: {status}")
    return status, message
