"""The closed loop in-process: Algorithm 1 driving the vehicle model on the scenario's road.

Each sample's command is held for exactly the chosen dt (the last one ends at t_end), the plant
integrating it in `plant_substeps(dt, step)` equal RK4 steps no longer than the scenario's base
step; one trace row per substep. A sample's substeps are integrated in one compiled call and
recorded as one block of rows (`PlantModel.timed_steps`, `Trace.record_steps`). The co-simulation harness steps its FMUs to the same instants.
The plant is the scenario's simulated car and the controller sees it through its sensors
(lkfmu/offnominal.py: [plant], [sensors], [actuators]); without those tables, the car is the
controller's model and the controller sees the state itself.
"""

import time as clock
from dataclasses import dataclass, field

from lkfmu import interrupt
from lkfmu.control import make_controller
from lkfmu.errors import ModelDomainError
from lkfmu.offnominal import PlantModel, SensorModel
from lkfmu.scenario import Scenario
from lkfmu.trace import Trace
from lkfmu.vehicle import V_STOP, at_rest, plant_substeps

COMPLETED, DOMAIN_ERROR, INTERRUPTED = "completed", "model_domain_error", "interrupted"
STOPPED = "stopped"  # the vehicle came to rest (the plant's stopped regime): a run that ended well
END_TOLERANCE = 1e-9  # s: a remainder shorter than this does not start another sample
BATCH_ROWS = 512  # step rows the trace gathers before handing them to its sinks


@dataclass
class RunResult:
    scenario: Scenario
    trace: Trace
    status: str  # COMPLETED, STOPPED, DOMAIN_ERROR or INTERRUPTED (or a harness's own)
    message: str
    wall_time: float  # s
    extra: dict = field(default_factory=dict)  # what a harness adds, e.g. the CAN report


class VehicleAtRest(Exception):
    """Raised by a loop when the plant has come to rest at `time`: the run ends there."""

    def __init__(self, time: float):
        super().__init__(f"the vehicle came to rest at t = {time:.3f} s (braked below {V_STOP} m/s)")
        self.time = time


def interrupted_message(signal: KeyboardInterrupt, t: float) -> str:
    """What ended a run cut short by a signal (or Ctrl-C) at time t."""
    return f"interrupted by {signal.args[0] if signal.args else 'SIGINT'} at t = {t:.3f} s"


def run_closed_loop(scenario: Scenario, sinks=(), progress=None) -> RunResult:
    """Simulate a scenario; `progress(fraction)` is called after each sample when given.

    A vehicle braked to rest ends the run as STOPPED (the plant's stopped regime, see
    `lkfmu.vehicle.plant_step`). A model-domain error or Ctrl-C (or a signal noted by `lkfmu.interrupt`, checked before
    every sample's plant steps) ends the run early with its status set; what was recorded until then
    stays in the trace and its sinks (which take the rows in blocks of `BATCH_ROWS`, and before
    each event).
    """
    started = clock.perf_counter()
    trace = Trace(scenario, sinks, BATCH_ROWS)
    controller = make_controller(scenario)
    plant, sensors = PlantModel(scenario), SensorModel(scenario.data)
    state = scenario.initial_state.copy()
    t, sample = 0.0, 0
    status, message = COMPLETED, f"simulated {scenario.t_end} s"
    trace.event(0.0, "info", f"scenario {scenario.name} started")
    try:
        trace.record_step(0.0, 0, state, 0.0, 0.0)
        sensors.observe(0.0, state)
        while t < scenario.t_end - END_TOLERANCE:
            decision = controller.step(state if sensors.nominal else sensors.measure(t))
            duration = min(decision.dt, scenario.t_end - t)
            n = plant_substeps(duration, scenario.step)
            trace.record_sample(t, sample, decision, duration)
            interrupt.check()
            times, states, error = plant.timed_steps(t, state, decision.delta, decision.beta, duration, n)
            trace.record_steps(times, sample, states, decision.delta, decision.beta)
            if not sensors.nominal:
                for now, row in zip(times.tolist(), states):
                    sensors.observe(now, row)
            if error is not None:
                raise error
            if len(states):
                state = states[-1]
                if at_rest(state):
                    raise VehicleAtRest(float(times[-1]))
            t += duration
            sample += 1
            if progress is not None:
                progress(t / scenario.t_end)
    except VehicleAtRest as stop:
        status, message, t = STOPPED, str(stop), stop.time
        trace.event(t, "info", message)
    except ModelDomainError as error:
        status, message = DOMAIN_ERROR, str(error)
        trace.event(t, "error", message)
    except KeyboardInterrupt as signal:
        t = trace.reached()
        status, message = INTERRUPTED, interrupted_message(signal, t)
        trace.event(t, "warn", message)
    finally:
        trace.flush()  # the rows before an error that ends the run here
    trace.event(t, "info", f"scenario {scenario.name} ended: {status}")
    return RunResult(scenario, trace, status, message, clock.perf_counter() - started)
