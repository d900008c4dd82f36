"""The co-simulation master: the controller FMU and a vehicle FMU, stepped to the samples.

At each sample's start the master reads the vehicle's state, gives it to the controller and
reads the controller's outputs (Gauss-Seidel, controller first, no delay). The controller's
outputs are held until the sample ends, so it is stepped once over the sample. The sample's
steps are `plant_substeps(duration, step)` equal ones, as the in-process simulation takes them,
with a bus also split where a cyclic frame falls due. The vehicle takes them in communication
steps as long as its input stays as it is: without a bus one doStep a sample; with the bus a
new one where a frame goes out or arrives, the actuator's rate limit acts or its stale time
ends (`CanLoop.holds`): the bus loop's command is asked there only, and the steps it holds are
recorded as one block (in doSteps of one length each). Our vehicle FMU integrates a doStep in those same RK4 steps and gives
their states (`step_states`), so the trace keeps a row per step and the run is, to the bit, the
one that steps the vehicle at every step (and without a bus the in-process run); a vehicle FMU
without `step_states` is stepped at every step.

A vehicle FMU other than ours (one without the `scenario` parameter) must have the inputs delta
and beta and the outputs X, Y, psi, vx, vy, r, by these names or others mapped to them
(`parse_vehicle_map`), in the units of `VEHICLE_UNITS` or declared ones of the same dimension.
Both controller kinds predict with the 3-DOF model from the whole state (CONTROLLER_NEEDS), so a
vehicle without vy and r (a kinematic one) is refused naming that. It gets every `initial.*`,
`vehicle.*` and `simulation.*` parameter it declares from the scenario; a warning names each
`initial.*` and `vehicle.*` it lacks, and the run warns when its state at t = 0 differs from the
scenario's.
"""

import copy
import math
import time as clock
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fmpy.fmi1 import FMICallException

from harness.can.loop import CanLoop, CanOptions
from harness.can.network import CanError
from harness.fmu_unit import FmuCallError, FmuUnit, HarnessError
from lkfmu import interrupt
from lkfmu.control import STATUS_NAMES, Decision
from lkfmu.errors import ScenarioError
from lkfmu.fmu.controller import NO_SAMPLE
from lkfmu.fmu.vehicle import STEP_STATES, decode_states
from lkfmu.offnominal import tested_under
from lkfmu.scenario import INITIAL_FIELDS, SCHEMA, Scenario, scenario_from_data
from lkfmu.simulation import (BATCH_ROWS, COMPLETED, END_TOLERANCE, INTERRUPTED, STOPPED, RunResult, VehicleAtRest,
                              interrupted_message)
from lkfmu.trace import Trace
from lkfmu.vehicle import STATE_NAMES, STATE_UNITS, VX, plant_substeps

COMMAND = ("delta", "beta")
VEHICLE_UNITS = {"delta": "rad", **dict(zip(STATE_NAMES, STATE_UNITS))}  # beta: a ratio, no unit
# what each controller kind needs from the vehicle: both predict from the whole 3-DOF state (eqs. 1-3)
CONTROLLER_NEEDS = {"paper": STATE_NAMES, "mpc": STATE_NAMES}
VEHICLE_TABLES = ("initial", "vehicle", "simulation")  # the scenario tables of a vehicle FMU's parameters
SAMPLE_REALS = ("delta", "beta", "dt", "cost", "cost_position", "cost_orientation",
                "cost_speed", "cost_slip", "alpha_front_predicted", "alpha_rear_predicted",
                "solve_time", *(f"predicted.{n}" for n in STATE_NAMES))
SAMPLE_INTEGERS = ("sample", "solver_status", "iterations", "evaluations")
SAMPLE_FLAGS = ("lane_departure_warning", "collision_warning")
SENSED_NAMES = tuple(f"sensed.{n}" for n in STATE_NAMES)  # the vehicle FMU's state through its sensors
RISK_REALS = ("tlc", "ttc", "obstacle_clearance")
FMU_ERROR = "fmu_error"  # run status: an FMU call failed while stepping (the FMU's message says why)
CAN_ERROR = "can_error"  # run status: the bus failed (frames did not arrive, a send failed)


@dataclass(frozen=True)
class CosimOptions:
    """How to co-simulate: FMU files, overrides of the scenario's step and stop time."""

    controller_fmu: Path
    vehicle_fmu: Path
    cache: Path  # where FMUs are extracted
    vehicle_map: dict | None = None  # our name -> the vehicle FMU's (parse_vehicle_map)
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
    try:
        return scenario_from_data(data, scenario.source, source.parent if source.is_file() else None)
    except ScenarioError as error:  # the override, not the file, made it invalid: say so first
        given = ", ".join(f"{name} {value:g} s" for name, value in (("step", step), ("stop time", stop_time))
                          if value is not None)
        if not given:
            raise
        raise ScenarioError(f"with {given}: {error}") from None


def vehicle_parameters(scenario: Scenario) -> dict:
    """A vehicle FMU's parameters from the scenario, by our FMU's names: initial.*, vehicle.*
    (the parameter set's values where the scenario does not override them) and simulation.*."""
    values = {f"initial.{key}": float(v) for key, v in zip(INITIAL_FIELDS, scenario.initial_state)}
    values |= {f"vehicle.{key}": float(getattr(scenario.vehicle, key))
               for key in SCHEMA["vehicle"] if hasattr(scenario.vehicle, key)}
    return values | {"simulation.step": scenario.step, "simulation.t_end": scenario.t_end}


def vehicle_units() -> dict:
    """Our units of the vehicle's signals and parameters (as their descriptions state them)."""
    from lkfmu.fmu.binding import unit_of

    units = {f"{table}.{key}": unit_of(spec.doc) for table in VEHICLE_TABLES for key, spec in SCHEMA[table].items()}
    return {name: unit for name, unit in units.items() if unit} | VEHICLE_UNITS


def parse_vehicle_map(text: str | None) -> dict:
    """`NAME=OURS,...` (a foreign vehicle FMU's names for ours) as {ours: NAME}; HarnessError
    naming a malformed item or a name of ours that the harness does not connect."""
    known = (*COMMAND, *STATE_NAMES, *(f"{table}.{key}" for table in VEHICLE_TABLES for key in SCHEMA[table]))
    mapping = {}
    for item in filter(None, (part.strip() for part in (text or "").split(","))):
        theirs, equal, ours = (part.strip() for part in item.partition("="))
        if not equal or not theirs or not ours:
            raise HarnessError(f"--vehicle-map: {item!r} is not NAME=OURS")
        if ours not in known:
            raise HarnessError(f"--vehicle-map: {ours!r} is none of ours (inputs {', '.join(COMMAND)}; outputs "
                               f"{', '.join(STATE_NAMES)}; initial.*, vehicle.*, simulation.* parameters)")
        if ours in mapping:
            raise HarnessError(f"--vehicle-map: {ours} is mapped twice ({mapping[ours]}, {theirs})")
        if theirs in mapping.values():
            other = next(o for o, t in mapping.items() if t == theirs)
            raise HarnessError(f"--vehicle-map: {theirs} is mapped to two of ours ({other}, {ours})")
        mapping[ours] = theirs
    return mapping


def start_vehicle(vehicle: FmuUnit, scenario: Scenario, step: float, warn) -> None:
    """Check a vehicle FMU against the harness and the scenario's controller kind, and start it
    at the scenario's state (see the module docstring); `warn(text)` reports what it lacks."""
    missing = vehicle.missing(inputs=COMMAND, outputs=STATE_NAMES)
    if missing:
        kind = scenario.kind
        needed = [n for n in CONTROLLER_NEEDS[kind] if not vehicle.has(n, "output")]
        why = (f"; controller kind {kind!r} predicts with the 3-DOF model from the whole state, it needs "
               f"{', '.join(needed)} (so does every kind: {', '.join(CONTROLLER_NEEDS)})" if needed else "")
        raise HarnessError(f"{vehicle.path.name} lacks what the harness connects: {', '.join(missing)}{why} "
                           "(map other names with --vehicle-map NAME=OURS,...)")
    if vehicle.has("scenario", "parameter"):  # ours: it reads the scenario itself
        parameters = {"scenario": str(Path(scenario.source).resolve()), "simulation.step": step,
                      "simulation.t_end": scenario.t_end}
    else:
        offnominal = [f"[{table}]" for table, differs in tested_under(scenario.data).items()
                      if table != "nominal" and differs]
        if offnominal:  # only our vehicle FMU models them: the run would not be what it says
            raise HarnessError(f"{vehicle.path.name} is not our vehicle FMU: it cannot apply the scenario's "
                               f"{', '.join(offnominal)} (the car's differences, sensors and actuators are "
                               f"VehicleDynamics.fmu's parameters); drop them or use VehicleDynamics.fmu")
        parameters = vehicle_parameters(scenario) | {"simulation.step": step}
        for name in parameters:
            if not vehicle.has(name, "parameter") and not name.startswith("simulation."):
                warn(f"vehicle FMU {vehicle.path.name} has no parameter {vehicle.their(name)}: "
                     f"the scenario's {name} = {parameters[name]:g} is not set")
    vehicle.start(0.0, scenario.t_end, {n: v for n, v in parameters.items() if vehicle.has(n, "parameter")})
    state = vehicle.get_reals(STATE_NAMES)
    off = [f"{n} = {v:g} (scenario {w:g})" for n, v, w in zip(STATE_NAMES, state, scenario.initial_state)
           if abs(v - w) > 1e-9 * max(1.0, abs(w))]
    if off:
        warn(f"vehicle FMU {vehicle.path.name} starts elsewhere than the scenario: {', '.join(off)}")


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
    realtime = options.can is not None and options.can.realtime
    trace = Trace(scenario, sinks, 0 if realtime else BATCH_ROWS)  # in blocks, before each event (paced: as they come)
    units = [FmuUnit(options.controller_fmu, "controller", options.cache)]
    try:
        units.append(FmuUnit(options.vehicle_fmu, "vehicle", options.cache, options.vehicle_map, vehicle_units()))
        controller, vehicle = units
        controller.require(inputs=STATE_NAMES, outputs=SAMPLE_REALS + SAMPLE_INTEGERS + SAMPLE_FLAGS + RISK_REALS)
        start_vehicle(vehicle, scenario, scenario.step, lambda text: trace.event(0.0, "warn", text))
        controller.start(0.0, scenario.t_end, parameters)
        bus = CanLoop(options.can, options.log_directory, trace.event) if options.can else None
        try:
            status, message = _step(scenario, controller, vehicle, trace, progress, bus)
        finally:
            trace.flush()  # the rows before an error that ends the run here
            extra = {"can": bus.report()} if bus else {}
            if bus:
                bus.close()
    finally:
        for unit in units:
            unit.close()
    return RunResult(scenario, trace, status, message, clock.perf_counter() - started, extra)


class NonFiniteState(Exception):
    """The vehicle FMU returned a state that is not a number: the run ends at `time`."""

    def __init__(self, message: str, time: float):
        super().__init__(message)
        self.time = time


def _check_state(vehicle: FmuUnit, state, time: float) -> None:
    """Raise NonFiniteState naming the first output of the vehicle FMU that is NaN or infinite."""
    for name, value in zip(STATE_NAMES, state):
        if not math.isfinite(value):
            raise NonFiniteState(f"{vehicle.name} FMU: output {name} = {value} at t = {time:.3f} s "
                                 f"is not a finite number", time)


def _steps(t: float, duration: float, n: int, bus) -> list[tuple[float, float]]:
    """(start, length) of a sample's steps: n equal steps of duration / n, as run_closed_loop
    takes them, split where a cyclic frame falls due in between (then every step's length the
    difference of its ends)."""
    equal = [(t + duration * i / n, duration / n) for i in range(n)]
    due = [c for c in (bus.controller.cyclic_due(t + duration) if bus else []) if c > t + 1e-9]
    if not due:
        return equal
    points = sorted({start for start, _ in equal} | set(due) | {t + duration})
    points = [p for k, p in enumerate(points) if k == 0 or p - points[k - 1] > 1e-9]
    return list(zip(points[:-1], np.diff(points)))


def _holding(steps, k: int, bus) -> int:
    """The end (exclusive) of the steps from k that the bus command of step k covers: those after
    it at whose starts the bus needs nothing (`CanLoop.holds`: no frame due, the actuator's
    command held; without a bus, all), so that `command` need not be asked there."""
    j = k + 1
    while j < len(steps) and (bus is None or bus.holds(*steps[j])):
        j += 1
    return j


def _held(steps, ends, k: int, end: int, base_step: float, duration: float) -> tuple[int, float]:
    """The communication step from the sample's step k, within the steps before `end` under one
    command: (its end index, exclusive, its length). It takes the steps after k of the same
    length, with a length that the vehicle FMU divides into exactly these steps
    (`plant_substeps`, and the same length to the bit), so that it integrates them as it would
    one by one."""
    start, h = steps[k]
    j = k + 1
    while j < end and steps[j][1] == h:
        j += 1
    for count in range(j - k, 1, -1):
        whole = count == len(steps)  # a whole sample: its duration, as the in-process loop divides it
        for span in ((duration,) if whole else ()) + (ends[k + count - 1] - start, h * count):
            for candidate in (span, math.nextafter(span, math.inf), math.nextafter(span, -math.inf)):
                if candidate / count == h and plant_substeps(candidate, base_step) == count:
                    return k + count, candidate
    return k + 1, h


def _step_states(vehicle: FmuUnit, count: int, failed: bool = False) -> np.ndarray:
    """The states after each of the `count` RK4 steps of the vehicle FMU's last doStep (after
    a failed one, those it took)."""
    states = decode_states(vehicle.get_strings((STEP_STATES,))[0] or b"")
    if len(states) > count or (len(states) < count and not failed):
        raise HarnessError(f"{vehicle.path.name}: {STEP_STATES} holds {len(states)} states for {count} steps")
    return states


def _cover(vehicle: FmuUnit, steps, ends, k: int, end: int, base_step: float, duration: float, blocks: bool,
           taken: list) -> None:
    """Step the vehicle over the sample's steps k..end-1 under one command, in as few
    communication steps as `_held` allows, appending the states after each step to `taken`
    (after a failed doStep, those it took). It stops early after a communication step that ends
    at rest or not finite (`_record` ends the run there)."""
    if not blocks:
        vehicle.do_step(*steps[k])
        taken.append(np.array(vehicle.get_reals(STATE_NAMES)).reshape(1, len(STATE_NAMES)))
        return
    i = k
    while i < end:
        j, span = _held(steps, ends, i, end, base_step, duration)
        try:
            vehicle.do_step(steps[i][0], span)
        except FMICallException:
            if not vehicle.fatal:  # the steps it took before it failed
                taken.append(_step_states(vehicle, j - i, failed=True))
            raise
        taken.append(_step_states(vehicle, j - i))
        i = j
        last = taken[-1][-1]
        if not (last[VX] > 0.0 and math.isfinite(last.sum())):
            return


def _record(trace: Trace, vehicle: FmuUnit, times, states, sample: int, delta: float, beta: float) -> None:
    """Record the vehicle's states at `times` up to the first that is not finite (NonFiniteState
    at its time) or at rest (recorded, then VehicleAtRest at its time)."""
    times = times[:len(states)]
    finite = np.isfinite(states).all(axis=1)
    stop = np.flatnonzero(~finite | (states[:, VX] <= 0.0))
    if not len(stop):
        trace.record_steps(times, sample, states, delta, beta)
        return
    end = int(stop[0]) + bool(finite[stop[0]])
    trace.record_steps(times[:end], sample, states[:end], delta, beta)
    _check_state(vehicle, states[stop[0]], float(times[stop[0]]))  # raises where not finite
    raise VehicleAtRest(float(times[stop[0]]))


def _step(scenario: Scenario, controller: FmuUnit, vehicle: FmuUnit, trace: Trace, progress, bus):
    """The stepping loop; returns (status, message)."""
    t = 0.0
    status, message = COMPLETED, f"co-simulated {scenario.t_end} s"
    trace.event(0.0, "info", f"scenario {scenario.name} started (FMU co-simulation"
                              f"{', commands over CAN' if bus else ''})")
    # the state through the vehicle's sensors where it has them (ours: where the scenario has any)
    sensed = SENSED_NAMES if all(n in vehicle.variables for n in SENSED_NAMES) else STATE_NAMES
    if vehicle.has("scenario", "parameter") and not tested_under(scenario.data)["sensors"]:
        sensed = STATE_NAMES
    blocks = vehicle.has("scenario", "parameter") and vehicle.has(STEP_STATES)  # ours: a doStep of many steps
    outputs = SAMPLE_REALS + (RISK_REALS if bus else ())  # the risk figures go out on the bus
    command = None  # the vehicle's inputs as last set
    try:
        state = vehicle.get_reals(STATE_NAMES)
        _check_state(vehicle, state, 0.0)
        trace.record_step(0.0, 0, state, 0.0, 0.0)
        if state[VX] <= 0.0:  # a vehicle FMU that starts at rest (or backwards): nothing to steer
            status, message = STOPPED, (f"the vehicle FMU starts at rest (vx = {state[VX]:.3f} m/s at t = 0): "
                                        f"no sample taken")
            trace.event(0.0, "warn", message)
        while status == COMPLETED and t < scenario.t_end - END_TOLERANCE:
            measured = vehicle.get_reals(sensed) if sensed is SENSED_NAMES else state
            seen = bus.controller_state(t, measured) if bus else measured
            controller.set_reals(STATE_NAMES, seen)
            reals = dict(zip(outputs, controller.get_reals(outputs)))
            integers = dict(zip(SAMPLE_INTEGERS, controller.get_integers(SAMPLE_INTEGERS)))
            sample = integers["sample"]
            # as run_closed_loop, to the bit; no sample yet (a state outside the model's domain):
            # the controller holds delta = beta = 0 and the vehicle moves on by the base step
            duration = min(reals["dt"] if sample != NO_SAMPLE else scenario.step, scenario.t_end - t)
            n = plant_substeps(duration, scenario.step)
            if sample != NO_SAMPLE:
                trace.record_sample(t, sample, _decision(reals, integers), duration)
            if bus:
                flags = dict(zip(SAMPLE_FLAGS, controller.get_booleans(SAMPLE_FLAGS)))
                bus.new_sample(t, {**reals, **integers, **flags})
            steps = _steps(t, duration, n, bus)
            ends = [start for start, _ in steps[1:]] + [t + duration]
            controller.do_step(t, duration)  # its outputs are held over the sample: one step covers it
            k = 0
            while k < len(steps):
                interrupt.check()
                now, h = steps[k]
                if bus:
                    bus.wait_until(now)
                delta, beta = bus.command(now, h) if bus else (reals["delta"], reals["beta"])
                end = _holding(steps, k, bus) if blocks else k + 1  # the steps under this command
                if (delta, beta) != command:  # FMI inputs keep their values: set only a new one
                    vehicle.set_reals(COMMAND, (delta, beta))
                    command = delta, beta
                taken = []  # the states after each step the vehicle took
                try:
                    _cover(vehicle, steps, ends, k, end, scenario.step, duration, blocks, taken)
                except FMICallException:
                    if taken:
                        _record(trace, vehicle, np.array(ends[k:]), np.concatenate(taken), sample, delta, beta)
                    raise
                states = taken[0] if len(taken) == 1 else np.concatenate(taken)
                state = states[-1]
                _record(trace, vehicle, np.array(ends[k:k + len(states)]), states, sample, delta, beta)
                k += len(states)
            t += duration
            if progress is not None:
                progress(t / scenario.t_end)
    except VehicleAtRest as stop:
        status, t = STOPPED, stop.time
        message = f"the vehicle came to rest at t = {t:.3f} s (the vehicle FMU's vx = {state[VX]:.3f} m/s)"
        trace.event(t, "info", message)
    except NonFiniteState as error:
        status, message, t = FMU_ERROR, str(error), error.time
        trace.event(t, "error", message)
    except KeyboardInterrupt as signal:
        t = trace.reached()
        status, message = INTERRUPTED, interrupted_message(signal, t)
        trace.event(t, "warn", message)
    except CanError as error:
        status, message, t = CAN_ERROR, str(error), trace.reached()
        trace.event(t, "error", message)
    except FmuCallError as error:  # the FMU logged why
        t = trace.reached()
        if interrupt.pending():  # a signal that reached FMU code (pythonfmu makes it an error)
            status, message = INTERRUPTED, interrupted_message(KeyboardInterrupt(interrupt.pending()), t)
            trace.event(t, "warn", message)
        else:
            status, message = FMU_ERROR, f"{error.unit.name} FMU: {error.unit.last_error()} ({error})"
            trace.event(t, "error", message)
    trace.event(t, "info", f"scenario {scenario.name} ended: {status}")
    return status, message
