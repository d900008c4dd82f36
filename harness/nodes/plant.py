"""`lkfmu plant`: the rig as a bus node: the vehicle FMU in real time behind the actuator node.

Every `step` (1 ms) of simulated time, on absolute deadlines: the vehicle's feedback frames go
out first when their DBC cycle is due (the state at the start of the step; first, so that their
timing does not depend on how many frames are waiting), then the actuator's ActuatorStatus and,
at the camera's cycle (50 ms), the lane set of harness/can/camera.py (the road of the scenario
as a camera sees it, for an ECU without the scenario file); the frames that arrived go to the
actuator node (harness/can/actuator.py: its checks, slew limits and fallback, unchanged), the
actuator's command is set on the vehicle FMU and the FMU steps. The plant works with any
controller on the bus; it runs for the scenario's time or until stopped. The feedback carries
the state through the vehicle FMU's sensors (its `sensed.*` outputs, the scenario's [sensors]). How late each step began
is measured (`step_lateness_ms` in the evaluation).
"""

import time

from fmpy.fmi1 import FMICallException

from harness.can.actuator import ActuatorNode, acceleration_per_ratio
from harness.can.camera import CameraNode
from harness.can.codec import FrameCodec
from harness.can.network import CanError
from harness.can.nodes import VehicleNode
from harness.can.secoc import SecOcReceiver
from harness.cosim import CAN_ERROR, FMU_ERROR, SENSED_NAMES, start_vehicle, vehicle_units
from harness.fmu_unit import FmuUnit
from harness.nodes.bus import NodeBus
from harness.nodes.clock import NodeClock, no_collector_pauses, raise_priority
from harness.nodes.warm import warm_trace
from harness.timing import TimingFigures
from lkfmu import interrupt
from lkfmu.simulation import COMPLETED, INTERRUPTED, RunResult, interrupted_message
from lkfmu.trace import Trace
from lkfmu.vehicle import STATE_NAMES

FLUSH_STEPS = 200  # steps between flushes of the frame log


def _warm_up(scenario, vehicle: FmuUnit, step: float) -> None:
    """Load the compiled kernels the loop calls (the FMU's step, the trace's risk figures and the
    run files' rows) before the clock runs: one step of the FMU from a saved state, restored
    after, where it can."""
    warm_trace(scenario, scenario.initial_state)
    if vehicle.description.coSimulation.canGetAndSetFMUstate:
        saved = vehicle.fmu.getFMUstate()
        vehicle.fmu.doStep(currentCommunicationPoint=0.0, communicationStepSize=step)
        vehicle.fmu.setFMUstate(saved)
        vehicle.fmu.freeFMUstate(saved)


def run_plant(scenario, options, vehicle_fmu, sinks=(), progress=None, vehicle_map=None) -> RunResult:
    """Run the rig on `options.bus` with the vehicle FMU at `vehicle_fmu` (its names for ours
    in `vehicle_map`, as harness.cosim.parse_vehicle_map gives them)."""
    started = time.perf_counter()
    codec = FrameCodec()
    trace = Trace(scenario, sinks)
    clock = NodeClock(options.time_scale)
    vehicle = FmuUnit(vehicle_fmu, "vehicle", options.fmu_dir / ".extracted", vehicle_map, vehicle_units())
    bus = None
    lateness = TimingFigures()
    actuator = ActuatorNode(codec, options.limits, trace.event,
                            SecOcReceiver(options.secoc_key, codec) if options.secoc_key else None)
    status, message, t = COMPLETED, f"ran {scenario.t_end} s", 0.0
    try:
        start_vehicle(vehicle, scenario, options.step, lambda text: trace.event(0.0, "warn", text))
        bus = NodeBus(options.bus, options.directory, clock)
        feedback = VehicleNode(bus, codec)
        camera = CameraNode(bus, codec, scenario.road)
        status_counter, gain = 0, acceleration_per_ratio(scenario.vehicle)
        every = round(codec.cycle_time("VehicleMotion") / options.step)
        sensed = SENSED_NAMES if all(n in vehicle.variables for n in SENSED_NAMES) else None
        camera_every = round(camera.cycle / options.step)
        steps = round(scenario.t_end / options.step)
        state = vehicle.get_reals(STATE_NAMES)
        trace.record_step(0.0, 0, state, 0.0, 0.0)
        trace.event(0.0, "info", f"plant: scenario {scenario.name}, vehicle {vehicle.path.name}, "
                                 f"step {options.step * 1e3:g} ms on {options.bus}")
        _warm_up(scenario, vehicle, options.step)
        camera.warm_up(state)
        options.ready()
        if (refused := raise_priority()) is not None:
            trace.event(0.0, "warn", f"plant: {refused}")
        with no_collector_pauses():
            clock.start()
            for k in range(steps):
                t = k * options.step
                interrupt.check()
                lateness.add(clock.wait_until(t))
                if k % every == 0:
                    feedback.send_state(t, vehicle.get_reals(sensed) if sensed else state)
                    bus.transmit("actuator", "ActuatorStatus",
                                 codec.encode("ActuatorStatus", actuator.status(gain), status_counter), t)
                    status_counter += 1
                if k % camera_every == 0:
                    camera.send_lane(t, state)
                while (frame := bus.recv(0.0)) is not None:
                    actuator.receive(frame, t)
                delta, beta = actuator.command(t, options.step)
                vehicle.set({"delta": delta, "beta": beta})
                vehicle.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=options.step)
                state = vehicle.get_reals(STATE_NAMES)
                trace.record_step(t + options.step, 0, state, delta, beta)
                bus.write_log()
                if k % FLUSH_STEPS == 0:
                    bus.flush()
                    if progress is not None:
                        progress(t / scenario.t_end)
            t = steps * options.step
    except KeyboardInterrupt as signal:
        status, message = INTERRUPTED, interrupted_message(signal, t)
        trace.event(t, "warn", f"plant: {message}")
    except CanError as error:
        status, message = CAN_ERROR, str(error)
        trace.event(t, "error", message)
    except FMICallException as error:
        status, message = FMU_ERROR, f"vehicle FMU: {vehicle.last_error()} ({error})"
        trace.event(t, "error", message)
    finally:
        if bus is not None:
            bus.close()
        vehicle.close()
    trace.event(t, "info", f"plant: scenario {scenario.name} ended: {status}")
    report = actuator.report
    extra = {"can": {"bus": options.bus, "frames": (bus.sent + bus.received) if bus else 0, "frames_sent": bus.sent if bus else 0,
                     "frames_received": bus.received if bus else 0, "accepted": report.accepted,
                     "lost_frames": report.lost_frames, "rejected": dict(report.rejected),
                     "ignored": report.ignored, "fallbacks": report.fallbacks, "recoveries": report.recoveries},
             "plant": {"step": options.step, "time_scale": options.time_scale, "steps": lateness.count,
                       "step_lateness_ms": lateness.figures()}}
    return RunResult(scenario, trace, status, message, time.perf_counter() - started, extra)
