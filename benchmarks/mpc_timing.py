"""NMPC time per sample, the reference QP solver beside the one the MPC uses, with a profile,
and the QP solvers against proxsuite and OSQP.

    python benchmarks/mpc_timing.py [--repeat N] [--core C] [--scenarios NAME ...] [--baseline DIR]

Pinned to one core (default: core 1). Runs every shipped scenario with controller.kind = "mpc"
(the paper's with the MPC, the protocols', the 80 m bends beyond the friction limit, the
straights at 10, 20 and 33 m/s) in the closed loop, each with the reference solver
(`MpcController(reference=True)`: H factorised in the feedback, the bounds as dense rows, as
before the preparation split) and with the MPC's own (H factorised in the preparation, bounds as
bounds), the runs taking turns; with `--baseline DIR` also an older checkout of lkfmu (its
MpcController, run by this script in a child process with PYTHONPATH=DIR on the same core, the
same loop), so that code before and after a change is timed under the same load. Prints per
scenario the controller's wall time per sample (median, p99) of each, the commands' largest
difference to the MPC's (per sample, each run driving its own plant), and where the MPC's time
goes (preparation: `rti.condense`, the linearisation, the errors to the ideal line and the
condensed QP with its factor; feedback: `rti.command_in` and `rti.complete_in`, the measurement
projected, the QP moved to it and solved, the command, then the step taken and `rti.finish`;
other: Python between the kernels, the no-passage check, the Decision). Then every scenario
with 18 ms asleep before each sample and `prepare()` called after it, as the ECU's loop does:
the feedback phase alone after idle, up to the Decision `step` returns (whose cost, slip
angles and predicted state the controller computes after the command, in `prepare()`); the
MPC's and the baseline's each in a child process of its own, the same loop. Then
the QPs of the 20 m/s run solved again by both and by proxsuite (dense ProxQP) and OSQP where
installed; last, what small pieces of work and the feedback kernel cost hot and
after 18 ms on the core (`cold_costs`). The first run of each scenario and path is a warm-up
(numba loads its cache).
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import lkfmu
import lkfmu.simulation as simulation
from lkfmu._jit import kernel
from lkfmu.control.mpc import MpcController
from lkfmu.control.mpc.qp import INFINITE, PreparedQpSolver, QpSolver
from lkfmu.scenario import resolve_scenario, shipped_scenarios
from lkfmu.vehicle import at_rest, simulate_hold

PATHS = (("reference", True), ("MPC", False))
TREE = Path(lkfmu.__file__).resolve().parents[1]  # the checkout this script's lkfmu is imported from


def mpc_scenarios():
    """The shipped scenarios with controller.kind = "mpc"."""
    return [name for name in shipped_scenarios() if resolve_scenario(name).kind == "mpc"]


def run(scenario, idle: float = 0.0, prepared: list | None = None, reference: bool = False):
    """The closed loop (as lkfmu.simulation runs it, the plant by `simulate_hold`); per-sample
    wall and CPU times [s], the commands and the controller (for its profile). CPU time (this
    thread's) leaves out the time the loaded machine gives to other processes. `idle`: seconds
    slept before each sample, as a paced loop waits for its next period. `prepared`: a list that
    receives the wall time of `prepare()`, called after each sample as the ECU does (the step
    then times only the feedback phase). `reference`: the reference QP solver."""
    controller = MpcController(scenario.mpc, scenario.road, reference=reference)
    state, t = scenario.initial_state.copy(), 0.0
    wall, cpu, commands = [], [], []
    while t < scenario.t_end - simulation.END_TOLERANCE:
        if idle:
            time.sleep(idle)
        started_cpu = time.thread_time()  # a system call (14 us after 18 ms asleep): outside the wall time
        started = time.perf_counter()
        decision = controller.step(state)
        ended = time.perf_counter()
        cpu.append(time.thread_time() - started_cpu)
        wall.append(ended - started)
        commands.append((decision.delta, decision.beta))
        if prepared is not None:
            started = time.perf_counter()
            controller.prepare()
            prepared.append(time.perf_counter() - started)
        duration = min(decision.dt, scenario.t_end - t)
        state = simulate_hold(state, decision.delta, decision.beta, duration, scenario.vehicle,
                              scenario.step)
        t += duration
        if at_rest(state):  # braked to rest: the run ends
            break
    return np.array(wall), np.array(cpu), np.array(commands), controller


def compare_qp_solvers(scenario, limit=150):
    """Solve the QPs of a run again with both of ours, proxsuite and OSQP (where installed)."""
    controller = MpcController(scenario.mpc, scenario.road, reference=True)
    controller._one_call = False  # phase by phase: each QP passes `_solved`
    captured = []
    solved = controller._solved

    def capture(*args):  # the QP as the feedback solved it: moved to the measurement
        result = solved(*args)
        captured.append(tuple(controller._arrays[key].copy() for key in ("h", "g", "c", "rhs", "lower", "upper")))
        return result
    controller._solved = capture
    state = scenario.initial_state.copy()
    for _ in range(limit):
        decision = controller.step(state)
        state = simulate_hold(state, decision.delta, decision.beta, decision.dt, scenario.vehicle)
    reference = QpSolver()
    prepared = PreparedQpSolver(len(captured[0][1]), len(captured[0][3]))
    solvers = {"reference (dense rows)": lambda h, g, c, b, lo, up: reference.solve(h, g, c, b, lo, up)[0],
               "MPC's (H prepared)": lambda h, g, c, b, lo, up: prepared.solve(h, g, c, b, lo, up)[0]}
    try:
        import proxsuite

        def prox(h, g, c, b, lo, up):
            qp = proxsuite.proxqp.dense.QP(len(g), 0, len(b), True)
            qp.settings.eps_abs, qp.settings.eps_rel, qp.settings.verbose = 1e-9, 0.0, False
            qp.init(h, g, None, None, c, np.full(len(b), -INFINITE), b, lo, up)
            qp.solve()
            return np.array(qp.results.x) if qp.results.info.status.name == "PROXQP_SOLVED" else None
        solvers["proxsuite dense (1e-9)"] = prox
    except ImportError:
        pass
    try:
        import osqp
        import scipy.sparse as sp

        def osqp_solve(h, g, c, b, lo, up):
            a = sp.csc_matrix(np.vstack([c, np.eye(len(g))]))
            problem = osqp.OSQP()
            problem.setup(sp.csc_matrix(np.triu(h)), g, a, np.r_[np.full(len(b), -np.inf), lo],
                          np.r_[np.minimum(b, 1e30), np.minimum(up, 1e30)], verbose=False,
                          eps_abs=1e-6, eps_rel=1e-6, polish=True)
            result = problem.solve()
            return result.x if result.info.status == "solved" else None
        solvers["OSQP (1e-6, polished)"] = osqp_solve
    except ImportError:
        pass
    ours = [reference.solve(*qp)[0] for qp in captured]
    print(f"\nthe {len(captured)} QPs of {scenario.name} ({len(captured[0][1])} variables, "
          f"{len(captured[0][3])} rows + box), solved again (the MPC's: H factorised before the clock starts):")
    print(f"{'solver':26s}{'median ms':>11s}{'p99 ms':>9s}{'failed':>8s}{'max |dz - ours|':>17s}")
    for name, solver in solvers.items():
        times, failed, worst = [], 0, 0.0
        for qp, z_ref in zip(captured, ours):
            prepared.prepare(qp[0])
            started = time.perf_counter()
            z = solver(*qp)
            times.append(time.perf_counter() - started)
            if z is None:
                failed += 1
            elif z_ref is not None:
                worst = max(worst, float(np.max(np.abs(z[:len(z_ref)] - z_ref))))
        times = np.array(times) * 1e3
        print(f"{name:26s}{np.median(times):11.3f}{np.percentile(times, 99):9.3f}{failed:8d}{worst:17.2e}")


def cold_costs(name: str = "straight_highway_20", wait: float = 0.018, repeat: int = 200) -> None:
    """What the same small pieces of work cost right after the previous one (hot) and after
    `wait` s of busy-waiting on the same core (no sleep: the core never idles), [us] medians: a
    Python call, np.empty, a compiled kernel through numba's dispatcher and through its entry
    point, arithmetic in registers, and the feedback kernel up to the command (`rti.command_in`) on a
    prepared sample, alone and with
    the controller's arrays read just before. Where pieces cost the same hot and cold the clock
    is not it; where they cost more, what they touch (code, data) has left the caches."""
    from lkfmu._jit import entry_point  # here: a --baseline checkout's worker imports this script with its own lkfmu
    from lkfmu.control.mpc import rti

    scenario = resolve_scenario(name)
    controller = MpcController(scenario.mpc, scenario.road)
    state = scenario.initial_state.copy()
    for _ in range(50):
        decision = controller.step(state)
        state = simulate_hold(state, decision.delta, decision.beta, decision.dt, scenario.vehicle, scenario.step)
    controller.prepare()
    saved = {}
    args = (state, controller._buffer)
    arrays = [a for a in controller._arrays.values() if a.dtype == np.float64]
    for key in ("g", "rhs", "work"):  # the feedback changes these in place: each call starts from the prepared ones
        saved[key] = controller._arrays[key].copy()

    def restore():
        for key, value in saved.items():
            controller._arrays[key][:] = value
    entry = entry_point(rti.steerable, (state,))
    _arithmetic(10)
    arithmetic = entry_point(_arithmetic, (10,))
    kernel = entry_point(rti.command_in, args)
    pieces = {"a Python function call": lambda: _nothing(state),
              "np.empty(6)": lambda: np.empty(6),
              "a kernel (1 argument), numba's dispatcher": lambda: rti.steerable(state),
              "the same, its compiled entry point": lambda: entry(state),
              "20,000 multiply-adds in registers": lambda: arithmetic(20000),
              "rti.command_in on a prepared sample": lambda: kernel(*args),
              "the same, its arrays read just before": lambda: kernel(*args)}
    print(f"\ncold costs [us], {name}: hot (back to back) and after {wait * 1e3:g} ms busy-waiting on the core")
    for label, piece in pieces.items():
        figures = []
        for spin in (0.0, wait):
            times = []
            for _ in range(repeat):
                restore()
                until = time.perf_counter() + spin
                while time.perf_counter() < until:
                    pass
                if label.endswith("just before"):
                    for a in arrays:
                        a.sum()
                started = time.perf_counter_ns()
                piece()
                times.append(time.perf_counter_ns() - started)
            figures.append(np.median(times) / 1e3)
        print(f"{label:44s}{figures[0]:9.1f}{figures[1]:9.1f}")


def _nothing(value):
    return value


@kernel
def _arithmetic(n):
    x = 1.0
    for _ in range(n):
        x = x * 1.0000001 + 1e-9
    return x


def baseline_run(directory: str, name: str, core: int, repeat: int, idle: float = 0.0):
    """`run` of the checkout at `directory` (its MpcController), in a child process on `core`:
    per run the wall times [s], the commands and, after idle, the preparations' wall times."""
    done = subprocess.run([sys.executable, __file__, "--worker", name, "--core", str(core), "--repeat", str(repeat),
                           "--idle", str(idle)], env={**os.environ, "PYTHONPATH": directory}, capture_output=True,
                          text=True, check=True)
    return [{key: np.array(value) for key, value in result.items()} for result in json.loads(done.stdout)]


def worker(name: str, repeat: int, idle: float) -> None:
    """The child process of `baseline_run`: a warm-up, then `repeat` runs, as JSON on stdout."""
    scenario = resolve_scenario(name)
    run(scenario)
    results = []
    for _ in range(repeat):
        prepared = [] if idle else None
        wall, _, commands, _ = run(scenario, idle, prepared)
        results.append({"wall": wall.tolist(), "commands": commands.tolist(), "prepared": prepared or []})
    print(json.dumps(results))


def _difference(a, b) -> float:
    """Largest difference of two runs' commands over the samples both have."""
    n = min(len(a), len(b))
    return float(np.max(np.abs(a[:n] - b[:n]))) if n else 0.0


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--core", type=int, default=1)
    parser.add_argument("--scenarios", nargs="+", help="shipped MPC scenarios (default: all)")
    parser.add_argument("--baseline", help="an older lkfmu checkout to time beside (its directory)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--idle", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        cores = os.sched_getaffinity(0)
        args.core = args.core if args.core in cores else min(cores)
        os.sched_setaffinity(0, {args.core})
    if args.worker:
        return worker(args.worker, args.repeat, args.idle)
    names = args.scenarios or mpc_scenarios()
    labels = (["baseline"] if args.baseline else []) + [label for label, _ in PATHS]
    print(f"NMPC; one core; {args.repeat} timed runs per scenario and path; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
          + (f"; baseline: {args.baseline}" if args.baseline else ""))
    print(f"{'':28s}{'wall time per sample [ms]':^{18 * len(labels)}s}"
          f"{'max |d command|':^{11 * (len(labels) - 1)}s}{'MPC: share of wall [%]':^22s}")
    print(f"{'':28s}" + "".join(f"{label:^18s}" for label in labels) + f"{'to the MPC':^{11 * (len(labels) - 1)}s}")
    print(f"{'scenario':20s}{'samples':>8s}" + f"{'median':>9s}{'p99':>9s}" * len(labels)
          + "".join(f"{label[:10]:>11s}" for label in labels if label != "MPC")
          + f"{'prep':>7s}{'fb':>7s}{'other':>8s}")
    every = {label: [] for label in labels}
    for name in names:
        scenario = resolve_scenario(name)
        for _, reference in PATHS:
            run(scenario, reference=reference)  # warm-up
        wall = {label: [] for label in labels}
        commands, profile = {label: [] for label in labels}, {"preparation": 0.0, "feedback": 0.0}
        for _ in range(args.repeat):
            if args.baseline:
                result = baseline_run(args.baseline, name, args.core, 1)[0]
                wall["baseline"].append(result["wall"])
                commands["baseline"].append(result["commands"])
            for label, reference in PATHS:
                w, _, c, controller = run(scenario, reference=reference)
                wall[label].append(w)
                commands[label].append(c)
                if not reference:
                    for key in profile:
                        profile[key] += controller.profile[key]
        ms = {label: np.concatenate(w) * 1e3 for label, w in wall.items()}
        for label in ms:
            every[label].append(ms[label])
        shares = [100 * profile[k] / ms["MPC"].sum() * 1e3 for k in ("preparation", "feedback")]
        differences = [max(_difference(a, b) for a, b in zip(commands[label], commands["MPC"]))
                       for label in labels if label != "MPC"]
        print(f"{name:20s}{len(ms['MPC']) // args.repeat:8d}"
              + "".join(f"{np.median(ms[label]):9.3f}{np.percentile(ms[label], 99):9.3f}" for label in labels)
              + "".join(f"{d:11.1e}" for d in differences)
              + f"{shares[0]:7.0f}{shares[1]:7.0f}{100 - sum(shares):8.0f}")
    every = {label: np.concatenate(ms) for label, ms in every.items()}
    print(f"{'all':20s}{len(every['MPC']):8d}"
          + "".join(f"{np.median(every[label]):9.3f}{np.percentile(every[label], 99):9.3f}" for label in labels))
    print("target (issue 21): median 0.2 ms, p99 0.6 ms; openpilot's acados lateral MPC (compiled C): 0.2-0.3 ms mean")
    idle_after(names, args.baseline, args.core)
    compare_qp_solvers(resolve_scenario("straight_highway_20"))
    cold_costs()


def idle_after(names, baseline: str | None, core: int, idle: float = 0.018) -> None:
    """Each scenario with `idle` s asleep before each sample, as in the ECU's 20 ms loop (a
    sample that starts on a cold core, caches and predictors, takes longer), and `prepare()`
    called after each sample as the ECU does: the feedback phase's wall time, every path; the
    MPC's, as the baseline's, in a child process of its own (`baseline_run` of this checkout),
    where the same code took 10-15 % less than in this process."""
    labels = (["baseline"] if baseline else []) + [label for label, _ in PATHS]
    print(f"\nafter {idle * 1e3:g} ms idle, prepared: wall time per sample [ms]; target: feedback median 0.1 ms")
    print(f"{'':20s}" + "".join(f"{label + ' feedback':^18s}" for label in labels) + f"{'MPC prepare()':^18s}")
    print(f"{'scenario':20s}" + f"{'median':>9s}{'p99':>9s}" * (len(labels) + 1))
    every = {label: [] for label in labels}
    for name in names:
        scenario = resolve_scenario(name)
        row = ""
        if baseline:
            ms = baseline_run(baseline, name, core, 1, idle)[0]["wall"] * 1e3
            every["baseline"].append(ms)
            row += f"{np.median(ms):9.3f}{np.percentile(ms, 99):9.3f}"
        for label, reference in PATHS:
            if reference:
                ms = run(scenario, idle, [], reference)[0] * 1e3
            else:  # in a child process, as the baseline's: in this one (bigger, other controllers run) 10-15 % slower
                result = baseline_run(str(TREE), name, core, 1, idle)[0]
                ms, prepared = result["wall"] * 1e3, result["prepared"] * 1e3
            every[label].append(ms)
            row += f"{np.median(ms):9.3f}{np.percentile(ms, 99):9.3f}"
        print(f"{name:20s}{row}{np.median(prepared):9.3f}{np.percentile(prepared, 99):9.3f}")
    print(f"{'all':20s}" + "".join(f"{np.median(np.concatenate(every[label])):9.3f}"
                                   f"{np.percentile(np.concatenate(every[label]), 99):9.3f}" for label in labels))


if __name__ == "__main__":
    main()
