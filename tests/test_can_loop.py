"""The co-simulated loop through the bus: same evaluation within the DBC's quantisation, logs
that python-can and can-utils read back, faults that act on the vehicle."""

import json
import subprocess
from pathlib import Path

import can
import numpy as np
import pytest

from conftest import require_tool
from harness.can.actuator import ActuatorLimits
from harness.can.codec import FrameCodec
from harness.can.loop import CanLoop, CanOptions
from harness.cli import main
from harness.cosim import CosimOptions, cosimulate
from harness.fmu_unit import FmuUnit
from lkfmu.evaluation import evaluate
from lkfmu.scenario import resolve_scenario
from lkfmu.trace import Trace

NO_SLEW = ActuatorLimits(max_steering_rate=1e6, max_braking_rate=1e6)  # only the DBC acts


@pytest.fixture(scope="module")
def fmus(fmi2_fmus, tmp_path_factory):
    return fmi2_fmus, tmp_path_factory.mktemp("cache")


def _options(fmus, **kw):
    built, cache = fmus
    return CosimOptions(built["LaneKeepingController"], built["VehicleDynamics"], cache, **kw)


@pytest.mark.parametrize("state_over_can", [False, True])
def test_through_the_bus_the_evaluation_is_the_same_within_quantisation(fmus, tmp_path, state_over_can):
    scenario = resolve_scenario("table4")
    direct = evaluate(cosimulate(scenario, _options(fmus)))
    bus = evaluate(cosimulate(scenario, _options(fmus, can=CanOptions(limits=NO_SLEW, state_over_can=state_over_can),
                                                 log_directory=tmp_path)))
    codec = FrameCodec()
    lsb = codec.message("SteeringCommand").get_signal_by_name("SteeringAngle").scale
    assert [r["success"] for r in bus["paper_table"]] == [r["success"] for r in direct["paper_table"]]
    assert bus["paper_table"][1]["value"] == pytest.approx(direct["paper_table"][1]["value"], abs=lsb / 2 + 1e-12)
    for key, tolerance in (("rms_lateral_deviation", 1e-3), ("max_lateral_deviation", 1e-3),
                           ("min_obstacle_clearance", 1e-3), ("final_speed", 1e-3), ("max_heading_error", 1e-3)):
        assert bus["metrics"][key] == pytest.approx(direct["metrics"][key], abs=tolerance), key
    assert sum(bus["can"]["rejected"].values()) == 0 and bus["can"]["fallbacks"] == 0


def _stepped(monkeypatch, run):
    """`run()`'s result and the vehicle FMU's doSteps [(time, step)]."""
    calls = []
    do_step = FmuUnit.do_step

    def recorded(unit, time, step):
        if unit.name == "vehicle":
            calls.append((time, step))
        do_step(unit, time, step)

    monkeypatch.setattr(FmuUnit, "do_step", recorded)
    result = run()
    monkeypatch.setattr(FmuUnit, "do_step", do_step)
    return result, calls


def test_without_a_bus_the_vehicle_fmu_takes_one_step_a_sample_and_the_trace_every_ms(fmus, monkeypatch):
    result, calls = _stepped(monkeypatch, lambda: cosimulate(resolve_scenario("table4"), _options(fmus, stop_time=0.5)))
    samples = result.trace.samples
    assert calls == [(s["time"], s["dt_applied"]) for s in samples]  # the held command: one doStep
    times = result.trace.column("time")
    assert len(times) == 1 + sum(round(s["dt_applied"] / 0.001) for s in samples)
    assert np.max(np.diff(times)) <= 0.001 + 1e-12


BUS_CASES = {"clean": CanOptions(), "state over the bus": CanOptions(state_over_can=True),
             "dropped frames: fallback and recovery": CanOptions(faults=("drop:start=0.2,end=0.3",)),
             "delayed frames": CanOptions(faults=("delay:start=0.1,end=0.4,delay=0.0137",)),
             "slow rate limits": CanOptions(limits=ActuatorLimits(max_steering_rate=0.5, max_braking_rate=5.0))}


@pytest.mark.parametrize("case", BUS_CASES)
def test_with_a_bus_the_vehicle_steps_to_every_frame_instant_as_step_by_step(fmus, tmp_path, monkeypatch, case):
    """The master's communication points take in every instant a frame goes on the bus (and where
    the actuator's rate limits act), and the run is bit for bit the one that steps the vehicle at
    every step (as a vehicle FMU without `step_states` is stepped): same rows, events and frames."""
    scenario = resolve_scenario("table4")
    runs, points = [], []
    for name, vehicle_map in (("blocks", None), ("steps", {"step_states": "absent"})):
        options = _options(fmus, stop_time=0.5, can=BUS_CASES[case], log_directory=tmp_path / name,
                           vehicle_map=vehicle_map)
        (tmp_path / name).mkdir()
        result, calls = _stepped(monkeypatch, lambda: cosimulate(scenario, options))
        runs.append(result)
        points.append(calls)
    blocks, steps = runs
    for column in blocks.trace.steps.columns:
        assert np.array_equal(blocks.trace.column(column), steps.trace.column(column), equal_nan=True), column
    assert blocks.trace.events == steps.trace.events and blocks.extra["can"] == steps.extra["can"]
    logs = [(tmp_path / name / "frames.log").read_text() for name in ("blocks", "steps")]
    assert logs[0] == logs[1]
    starts = {time for time, _ in points[0]}
    frames = {f.timestamp for f in can.LogReader(str(tmp_path / "blocks" / "frames.log"))}
    assert frames and all(any(abs(t - s) < 5e-7 for s in starts) for t in frames)  # the log: microseconds
    assert len(points[1]) == len(steps.trace.steps) - 1
    assert len(points[0]) < len(points[1]) / (1 if case == "slow rate limits" else 2)  # those slew most of the time


def test_the_bus_is_asked_for_the_command_only_where_it_does_not_hold_and_each_command_is_one_block(
        fmus, tmp_path, monkeypatch):
    """The master asks `CanLoop.command` at a sample's first step and at each step where `holds`
    said no, nowhere else; the steps under one command go to the trace as one block, however many
    doSteps their lengths take."""
    asked, refused, blocks = [], [], []
    command, holds, record = CanLoop.command, CanLoop.holds, Trace.record_steps

    def commanded(loop, t, h):
        asked.append(t)
        return command(loop, t, h)

    def held(loop, t, h):
        if not holds(loop, t, h):
            refused.append(t)
            return False
        return True

    def recorded(trace, times, *rest):
        blocks.append(len(times))
        return record(trace, times, *rest)

    monkeypatch.setattr(CanLoop, "command", commanded)
    monkeypatch.setattr(CanLoop, "holds", held)
    monkeypatch.setattr(Trace, "record_steps", recorded)
    options = _options(fmus, can=CanOptions(), log_directory=tmp_path)  # the whole run: samples split by frames
    result, calls = _stepped(monkeypatch, lambda: cosimulate(resolve_scenario("table4"), options))
    starts = [s["time"] for s in result.trace.samples]
    assert sorted(asked) == sorted(starts + refused)  # each refusal is followed by a command there
    assert len(set(asked)) == len(asked)
    assert blocks[0] == 1 and len(blocks) == 1 + len(asked)  # the first row, then one block a command
    assert sum(blocks) == len(result.trace.steps)
    assert len(asked) < len(calls)  # steps of lengths that differ in the last bits: doSteps of their own


def test_the_mpc_through_the_bus_agrees_with_the_direct_run_and_sends_bounded_commands(fmus, tmp_path):
    scenario = resolve_scenario(str(Path(__file__).parent / "data" / "mpc_table4.toml"))
    direct = cosimulate(scenario, _options(fmus))
    bus = cosimulate(scenario, _options(fmus, can=CanOptions(limits=NO_SLEW), log_directory=tmp_path))
    codec = FrameCodec()
    lsb = codec.message("SteeringCommand").get_signal_by_name("SteeringAngle").scale
    steering = [codec.decode(f).signals["SteeringAngle"] for f in can.LogReader(str(tmp_path / "frames.log"))
                if f.arbitration_id == codec.message("SteeringCommand").frame_id]
    assert len(steering) >= 100 and max(abs(v) for v in steering) <= 0.06 + lsb / 2
    assert max(abs(v) for v in steering) >= 0.05  # the start needs the bound: the check bites
    a, b = (np.array([[row[k] for k in ("X", "Y", "psi", "vx", "vy", "r")] for row in run.trace.steps])
            for run in (direct, bus))
    assert a.shape == b.shape and np.max(np.abs(a - b)) < 2e-3  # the DBC's quantisation only
    assert sum(bus.extra["can"]["rejected"].values()) == 0 and bus.extra["can"]["fallbacks"] == 0


def test_the_frame_logs_read_back_with_python_can_and_can_utils(fmus, tmp_path):
    result = cosimulate(resolve_scenario("straight_6"), _options(fmus, can=CanOptions(), log_directory=tmp_path))
    frames = list(can.LogReader(str(tmp_path / "frames.log")))
    asc = list(can.LogReader(str(tmp_path / "frames.asc")))
    assert len(frames) == len(asc) == result.extra["can"]["frames"] > 0
    assert [bytes(f.data) for f in frames] == [bytes(f.data) for f in asc]
    assert [f.arbitration_id for f in frames] == [f.arbitration_id for f in asc]
    times = [f.timestamp for f in frames]
    assert times == sorted(times) and times[-1] <= 3.0  # simulation time
    codec = FrameCodec()
    assert all(codec.decode(f).checksum_ok for f in frames)
    log2long = require_tool("log2long", "can-utils decodes the candump log")
    done = subprocess.run([log2long], stdin=open(tmp_path / "frames.log"), capture_output=True, text=True, check=True)
    assert len(done.stdout.splitlines()) == len(frames)
    assert "110" in done.stdout.split("\n")[0]


def test_faults_act_on_the_vehicle_and_are_reported(fmus, tmp_path):
    scenario = resolve_scenario("table4")
    options = _options(fmus, can=CanOptions(limits=NO_SLEW, faults=("drop:start=0.5,end=0.6",)),
                       log_directory=tmp_path)
    result = cosimulate(scenario, options)
    report = result.extra["can"]
    assert report["faults_injected"]["drop"] > 0 and report["fallbacks"] == 1 and report["recoveries"] == 1
    events = [text for _, _, text in result.trace.events]
    assert any("actuator fallback" in text for text in events)
    assert any("actuator recovered" in text for text in events)
    steps = {k: result.trace.column(k) for k in ("time", "beta")}
    during = (steps["time"] > 0.54) & (steps["time"] < 0.6)
    assert np.allclose(steps["beta"][during], -0.2)  # the fallback brake reached the vehicle


def test_cli_run_over_can_writes_logs_and_reports(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", "straight_3", "--out", str(out), "--fmu-dir", str(tmp_path / "fmu"), "--quiet",
                 "--fault", "corrupt:at=1.0", "--actuator", "stale_cycles=4"])
    assert code == 0
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert evaluation["can"]["rejected"]["bad_checksum"] == 1
    assert (out / "frames.log").stat().st_size > 0 and (out / "frames.asc").stat().st_size > 0
    assert "bad_checksum" in (out / "events.log").read_text()
    assert main(["run", "--can", "none", "--fault", "drop", "--out", str(tmp_path / "x")]) == 2
    assert "need a bus" in capsys.readouterr().err


def test_with_secoc_forged_commands_change_nothing(fmus, tmp_path):
    """The forge fault (valid CRC, next counter and freshness, guessed MAC) after every command
    frame for 1 s: with SecOC all are rejected and the vehicle gets the commands of a clean run."""
    scenario = resolve_scenario("table4")
    key = bytes(range(16))
    clean = cosimulate(scenario, _options(fmus, stop_time=1.5, can=CanOptions()))
    attacked = cosimulate(scenario, _options(fmus, stop_time=1.5, log_directory=tmp_path, can=CanOptions(
        secoc_key=key, faults=("forge:start=0.2,end=1.2",))))
    report = attacked.extra["can"]
    assert report["faults_injected"]["forge"] > 100 and report["rejected"]["bad_mac"] == report["faults_injected"]["forge"]
    assert sum(report["rejected"].values()) == report["rejected"]["bad_mac"] and report["fallbacks"] == 0
    for column in ("time", "delta", "beta", "X", "Y"):
        assert np.array_equal(attacked.trace.column(column), clean.trace.column(column)), column
    assert report["secoc"].startswith("SecOC profile 1") and repr(key) not in repr(CanOptions(secoc_key=key))


def test_cli_secoc_key_errors_name_the_file(tmp_path, capsys):
    short = tmp_path / "short.key"
    short.write_text("0011")
    for path, words in ((tmp_path / "none.key", "cannot be read"), (short, "32 hex digits")):
        assert main(["run", "straight_3", "--secoc-key", str(path), "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err
        assert str(path) in err and words in err
    assert not (tmp_path / "x").exists()
