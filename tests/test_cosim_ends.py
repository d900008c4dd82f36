"""How a co-simulation's early end is reported: the FMU whose call failed, with its own
messages, and the time a run cut short (a signal, an FMU's error) reached; an in-process run
cut short reports that time too, and a signal noted in one run is not left for the next."""

import itertools
import os
import signal
from pathlib import Path

import pytest

from foreign_fmu import build_vehicle_fmu
from harness.can.loop import CanOptions
from harness.cosim import FMU_ERROR, CosimOptions, cosimulate
from harness.fmu_unit import FmuCallError, FmuUnit
from lkfmu import interrupt
from lkfmu.scenario import load_scenario, resolve_scenario
from lkfmu.simulation import INTERRUPTED, run_closed_loop

CHANNELS = itertools.count()  # a virtual bus of each test's own


def _errors(unit: FmuUnit) -> str:
    return " ".join(message for level, message in unit.messages if level in ("error", "fatal"))


@pytest.mark.parametrize("fmi", [2, 3])
def test_each_unit_keeps_its_own_messages(fmi, request, tmp_path):
    """fmpy's FMI 2 logger proxy calls one logger for the whole process: the messages of the
    controller went to the unit made last, the vehicle (FMI 3 gives each instance its own)."""
    fmus = request.getfixturevalue(f"fmi{fmi}_fmus")
    controller = FmuUnit(fmus["LaneKeepingController"], "controller", tmp_path)
    vehicle = FmuUnit(fmus["VehicleDynamics"], "vehicle", tmp_path)
    try:
        controller.start(0.0, 2.0, {})
        vehicle.start(0.0, 2.0, {})
        first = controller.get_reals(["next_sample_time"])[0]
        controller.do_step(0.0, first)  # the first sample, from the valid start values
        controller.set({"vx": -2.0})  # outside the domain: refused at the next sample
        with pytest.raises(FmuCallError) as caught:
            controller.do_step(first, 0.01)
        assert caught.value.unit is controller
        assert "vx" in _errors(controller) and _errors(vehicle) == ""
        vehicle.set({"beta": 1.0})  # eq. 13's bound
        with pytest.raises(FmuCallError) as caught:
            vehicle.do_step(0.0, 0.01)
        assert caught.value.unit is vehicle
        assert "beta" in _errors(vehicle) and "beta" not in _errors(controller)
    finally:
        for unit in (controller, vehicle):
            unit.close()


def test_a_message_without_its_environment_goes_to_the_unit_of_its_instance_name(fmi2_fmus, tmp_path):
    """An FMU that passes a componentEnvironment other than the one it was given (NULL)."""
    from harness.fmu_unit import _FMI2_LOGGER

    units = [FmuUnit(fmi2_fmus[name], instance, tmp_path)
             for name, instance in (("LaneKeepingController", "controller"), ("VehicleDynamics", "vehicle"))]
    try:
        for unit in units:
            unit.start(0.0, 2.0, {})
            unit.messages.clear()
        _FMI2_LOGGER(None, b"vehicle", 3, b"logStatusError", b"the vehicle's words")
        assert [u.messages for u in units] == [[], [("error", "the vehicle's words")]]
    finally:
        for unit in units:
            unit.close()


def test_a_controller_error_ends_the_run_naming_the_controller_fmu(fmi2_fmus, tmp_path):
    """The car 100 m off a straight road: the controller steers it to a standstill and then
    refuses the state (vx below its domain); the run was said to fail in the vehicle FMU."""
    far = Path(resolve_scenario("straight_3").source).read_text().replace("y = 0.5", "y = 100")
    assert "y = 100" in far
    (tmp_path / "y100.toml").write_text(far)
    options = CosimOptions(controller_fmu=fmi2_fmus["LaneKeepingController"],
                           vehicle_fmu=fmi2_fmus["VehicleDynamics"], cache=tmp_path / "cache")
    result = cosimulate(load_scenario(tmp_path / "y100.toml"), options)
    assert result.status == FMU_ERROR
    assert result.message.startswith("controller FMU: LaneKeepingController") and "vx" in result.message
    assert any(level == "error" and text == result.message for _, level, text in result.trace.events)


def test_a_foreign_vehicle_fmus_error_names_it_at_the_time_it_reached(fmi2_fmus, tmp_path):
    """A foreign vehicle FMU is stepped at every step: one that fails within a sample ends the
    run there, not at the sample's start."""
    vehicle = build_vehicle_fmu(tmp_path / "foreign", "ForeignBreaks", raise_at=0.0425)
    options = CosimOptions(controller_fmu=fmi2_fmus["LaneKeepingController"], vehicle_fmu=vehicle,
                           cache=tmp_path / "cache", stop_time=0.2)
    result = cosimulate(resolve_scenario("table4"), options)
    assert result.status == FMU_ERROR
    assert result.message.startswith("vehicle FMU: ") and "the foreign model broke" in result.message
    last = float(result.trace.column("time")[-1])
    assert 0.042 < last < 0.2 and last not in result.trace.column("time", "samples")
    assert [time for time, level, text in result.trace.events if text == result.message] == [last]


class _SignalAfter:
    """A sink that calls `act` once rows past `time` have reached it."""

    def __init__(self, time: float, act):
        self.time, self.act, self.done = time, act, False

    def add_steps(self, rows) -> None:
        if not self.done and rows[-1, 0] > self.time:
            self.done = True
            self.act()

    def add_samples(self, rows) -> None:
        pass

    def event(self, time, level, text) -> None:
        pass


def _sigint() -> None:
    os.kill(os.getpid(), signal.SIGINT)


def _ctrl_c() -> None:  # Ctrl-C without lkfmu's handler: KeyboardInterrupt where it falls
    raise KeyboardInterrupt


@pytest.mark.parametrize("act, bus", [(_sigint, True), (_ctrl_c, False)], ids=["signal_over_bus", "ctrl_c"])
def test_an_interrupted_run_reports_the_last_time_it_recorded(fmi2_fmus, tmp_path, act, bus):
    """The bus loop checks for a signal at each of its steps, within a sample, and Ctrl-C falls
    anywhere: the message said the sample's start while the rows went on."""
    can = CanOptions(bus=f"virtual:cosim-ends-{os.getpid()}-{next(CHANNELS)}") if bus else None
    options = CosimOptions(controller_fmu=fmi2_fmus["LaneKeepingController"],
                           vehicle_fmu=fmi2_fmus["VehicleDynamics"], cache=tmp_path / "cache",
                           stop_time=30.0, can=can, log_directory=tmp_path if bus else None)
    with interrupt.deferred_signals():
        result = cosimulate(resolve_scenario("straight_3"), options, sinks=[_SignalAfter(1.0, act)])
    assert result.status == INTERRUPTED
    last = float(result.trace.column("time")[-1])
    assert 1.0 < last < 30.0
    assert result.message == f"interrupted by SIGINT at t = {last:.3f} s"
    time, level, text = next(event for event in result.trace.events if event[2] == result.message)
    assert level == "warn" and time == last
    assert result.trace.events[-1][0] == last  # "ended: interrupted"
    samples = result.trace.column("time", "samples")
    assert last not in samples  # within a sample: its start is not the time reached


def test_an_in_process_run_cut_by_ctrl_c_reports_the_last_time_it_recorded():
    """Ctrl-C raised while the rows of a sample go to the sinks: the message said the sample's start."""
    result = run_closed_loop(resolve_scenario("straight_3"), sinks=[_SignalAfter(1.0, _ctrl_c)])
    assert result.status == INTERRUPTED
    last = float(result.trace.column("time")[-1])
    assert 1.0 < last < 3.0 and last not in result.trace.column("time", "samples")
    assert result.message == f"interrupted by SIGINT at t = {last:.3f} s"
    assert result.trace.events[-1][0] == last


def test_a_signal_noted_in_one_run_is_not_left_for_the_next():
    """A signal acted on (or noted too late) within `deferred_signals` is dropped on leaving it:
    it stayed noted, and the next run in the process was interrupted at its first check."""
    with interrupt.deferred_signals():
        result = run_closed_loop(resolve_scenario("straight_3"), sinks=[_SignalAfter(1.0, _sigint)])
    assert result.status == INTERRUPTED and interrupt.pending() is None
    with interrupt.deferred_signals():
        again = run_closed_loop(resolve_scenario("straight_3"))
    assert again.status == "completed"
