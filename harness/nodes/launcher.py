"""`lkfmu run --nodes`: `lkfmu ecu` and `lkfmu plant` as two OS processes on one bus.

The ECU starts first; once it listens, the plant starts (its first feedback set starts the
ECU's bus time; the plant builds VehicleDynamics.fmu first where it is missing or stale). Both write their run directories under one (`ecu/`, `plant/`); the launcher
waits for both, passes Ctrl-C or SIGTERM on to them (they finish their files and exit with 130),
and writes `evaluation.json` with both evaluations: the plant's (the vehicle's motion, what the
paper's table judges) at the top, the ECU's under "ecu_evaluation".
"""

import json
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

from lkfmu import interrupt
from lkfmu.errors import LkfmuError

READY_TIMEOUT = 120.0  # s for the ECU to exit once it failed to start
ECU_GRACE = 60.0  # s the ECU may run on after the plant ended (then it is stopped)
FEEDBACK_WAIT = 3600.0  # s the ECU waits for the plant's first frames (the plant loads meanwhile: slow in a guest)


def _child(args, node: str, directory: Path, scenario: str) -> list[str]:
    command = [sys.executable, "-m", "harness.cli", node, scenario, "--can", args.can, "--out", str(directory),
               "--time-scale", repr(args.time_scale), "--quiet"]
    if args.stop_time:
        command += ["--stop-time", repr(args.stop_time)]
    if args.no_recording:
        command.append("--no-recording")
    if args.actuator:
        command += ["--actuator", ",".join(f"{k}={v}" for k, v in asdict(args.actuator).items())]
    if getattr(args, "secoc_key", None):
        command += ["--secoc-key", args.secoc_key]
    if node == "plant":
        command += ["--fmu-dir", args.fmu_dir] + (["--vehicle-fmu", args.vehicle_fmu] if args.vehicle_fmu else [])
        if args.step:
            command += ["--step", repr(args.step)]
    return command


def _wait(process: subprocess.Popen, timeout: float | None = None) -> int:
    """Wait for a child process; a signal noted meanwhile (lkfmu.interrupt) raises
    KeyboardInterrupt here."""
    deadline = None if timeout is None else time.monotonic() + timeout
    while process.poll() is None:
        interrupt.check()
        if deadline is not None and time.monotonic() > deadline:
            raise subprocess.TimeoutExpired(process.args, timeout)
        time.sleep(0.05)
    return process.returncode


def _directory(args) -> Path:
    if args.out:
        return Path(args.out)
    from harness.rundir import run_directory
    from lkfmu.scenario import resolve_scenario

    return run_directory(None, resolve_scenario(args.scenario).name)[0]


def run_nodes(args) -> int:
    """Start both nodes (the ECU first: heavy imports here wait until both run), wait for them,
    combine their evaluations."""
    if args.can in ("none", "virtual") or args.can.startswith("virtual:"):
        raise LkfmuError("--nodes needs a bus two processes share: --can socketcan:vcan0, a real adapter, or "
                         "udp_multicast:239.74.163.2 inside a network namespace (python-can's virtual bus "
                         "is in-process)")
    if args.fault or args.state_over_can or args.realtime:
        raise LkfmuError("--nodes runs in real time with the state over the bus; --fault, --state-over-can "
                         "and --realtime belong to the in-process run")
    directory = _directory(args)
    source = str(Path(args.scenario).resolve()) if Path(args.scenario).is_file() else args.scenario
    ecu = subprocess.Popen(_child(args, "ecu", directory / "ecu", source) + ["--feedback-wait", repr(FEEDBACK_WAIT)],
                           stdout=subprocess.PIPE, text=True)
    plant = None
    interrupted = False
    try:
        line = ecu.stdout.readline()
        if "listening" not in line:
            ecu.wait(timeout=READY_TIMEOUT)
            raise LkfmuError(f"the ECU did not start (exit status {ecu.returncode}): {line.strip()}")
        plant = subprocess.Popen(_child(args, "plant", directory / "plant", source))
        _wait(plant)
        try:  # the ECU ends with its scenario time, soon after the plant; not if the plant never ran
            _wait(ecu, ECU_GRACE)
        except subprocess.TimeoutExpired:
            ecu.terminate()
            ecu.wait()
    except KeyboardInterrupt:
        interrupted = True
        for process in (plant, ecu):
            if process is not None and process.poll() is None:
                process.terminate()
        for process in (plant, ecu):
            if process is not None:
                process.wait()
    finally:
        if ecu.poll() is None:
            ecu.kill()
            ecu.wait()
    from lkfmu.evaluation import format_evaluation

    evaluations = {}
    for node in ("plant", "ecu"):
        path = directory / node / "evaluation.json"
        evaluations[node] = json.loads(path.read_text()) if path.is_file() else None
    combined = {**(evaluations["plant"] or {}), "ecu_evaluation": evaluations["ecu"],
                "exit_status": {"ecu": ecu.returncode, "plant": plant.returncode if plant else None}}
    (directory / "evaluation.json").write_text(json.dumps(combined, indent=2, allow_nan=False) + "\n")
    if not args.quiet and evaluations["plant"]:
        print(format_evaluation(evaluations["plant"]))
        ecu_report = (evaluations["ecu"] or {}).get("ecu")
        if ecu_report:
            print(f"ECU                 {ecu_report['samples']} samples, request drops "
                  f"{ {k: v for k, v in ecu_report['request_drops'].items() if v} or 'none'}, feedback rejected "
                  f"{ {k: v for k, v in ecu_report['feedback_rejected'].items() if v} or 'none'}")
    print(f"run directory: {directory}")
    codes = [ecu.returncode, plant.returncode if plant else 1]
    if interrupted or 130 in codes:
        return 130
    return 0 if codes == [0, 0] else 1
