"""NMPC time per sample, the reference QP solver beside the one the MPC uses, with a profile,
and the QP solvers against proxsuite and OSQP.

    python benchmarks/mpc_timing.py [--repeat N] [--core C] [--scenarios NAME ...]

Pinned to one core (default: core 1). Runs every shipped scenario with controller.kind = "mpc"
(the paper's with the MPC, the protocols', the 80 m bends beyond the friction limit, the
straights at 10, 20 and 33 m/s) in the closed loop, each with the reference solver
(`MpcController(reference=True)`: H factorised in the feedback, the bounds as dense rows, as
before the preparation split) and with the MPC's own (H factorised in the preparation, bounds as
bounds), the two runs taking turns; prints per scenario the controller's wall time per sample
(median, p99) of both, the commands' largest difference, and where the MPC's time goes
(linearisation: the RK4 intervals' sensitivities and the errors to the ideal line; condensing:
building the dense QP and factorising its H; QP: moving it to the measurement and the dual
active-set solve; other: the Python glue, shift, projection of the measurement, the Decision).
Then every scenario with 18 ms asleep before each sample and `prepare()` called after it, as the
ECU's loop does: the feedback phase alone after idle, both solvers. Then the QPs of the 20 m/s
run solved again by both and by proxsuite (dense ProxQP) and OSQP where installed.
The first run of each scenario is a warm-up (numba loads its cache).
"""

import argparse
import os
import time

import numpy as np

import lkfmu.simulation as simulation
from lkfmu.control.mpc import MpcController
from lkfmu.control.mpc.qp import INFINITE, PreparedQpSolver, QpSolver
from lkfmu.scenario import resolve_scenario, shipped_scenarios
from lkfmu.vehicle import at_rest, simulate_hold

PATHS = (("reference", True), ("MPC", False))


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
        started, started_cpu = time.perf_counter(), time.thread_time()
        decision = controller.step(state)
        cpu.append(time.thread_time() - started_cpu)
        wall.append(time.perf_counter() - started)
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
    captured = []
    solve = controller._qp.solve

    def capture(*args):
        captured.append(tuple(np.array(a) for a in args))
        return solve(*args)
    controller._qp.solve = capture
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


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--core", type=int, default=1)
    parser.add_argument("--scenarios", nargs="+", help="shipped MPC scenarios (default: all)")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        cores = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {args.core if args.core in cores else min(cores)})
    names = args.scenarios or mpc_scenarios()
    print(f"NMPC; one core; {args.repeat} timed runs per scenario and solver; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'':28s}{'wall time per sample [ms]':^36s}{'':10s}{'MPC: share of wall time [%]':^30s}")
    print(f"{'':28s}{'reference':^18s}{'MPC':^18s}{'max |d':>10s}")
    print(f"{'scenario':20s}{'samples':>8s}" + f"{'median':>9s}{'p99':>9s}" * 2 + f"{'command|':>10s}"
          f"{'lin':>7s}{'cond':>7s}{'QP':>7s}{'other':>9s}")
    every = {label: [] for label, _ in PATHS}
    for name in names:
        scenario = resolve_scenario(name)
        run(scenario)  # warm-up
        wall = {label: [] for label, _ in PATHS}
        commands, profile = {}, {"linearisation": 0.0, "condensing": 0.0, "qp": 0.0}
        for _ in range(args.repeat):
            for label, reference in PATHS:
                w, _, commands[label], controller = run(scenario, reference=reference)
                wall[label].append(w)
                if not reference:
                    for key in profile:
                        profile[key] += controller.profile[key]
        ms = {label: np.concatenate(w) * 1e3 for label, w in wall.items()}
        for label in ms:
            every[label].append(ms[label])
        shares = [100 * profile[k] / ms["MPC"].sum() * 1e3 for k in ("linearisation", "condensing", "qp")]
        difference = np.max(np.abs(commands["MPC"] - commands["reference"]))
        print(f"{name:20s}{len(ms['MPC']) // args.repeat:8d}"
              + "".join(f"{np.median(ms[label]):9.3f}{np.percentile(ms[label], 99):9.3f}" for label, _ in PATHS)
              + f"{difference:10.1e}{shares[0]:7.0f}{shares[1]:7.0f}{shares[2]:7.0f}{100 - sum(shares):9.0f}")
    every = {label: np.concatenate(ms) for label, ms in every.items()}
    print(f"{'all':20s}{len(every['MPC']):8d}"
          + "".join(f"{np.median(every[label]):9.3f}{np.percentile(every[label], 99):9.3f}" for label, _ in PATHS))
    print("target (issue 21): median 0.2 ms, p99 0.6 ms; openpilot's acados lateral MPC (compiled C): 0.2-0.3 ms mean")
    idle_after(names)
    compare_qp_solvers(resolve_scenario("straight_highway_20"))


def idle_after(names, idle: float = 0.018) -> None:
    """Each scenario with `idle` s asleep before each sample, as in the ECU's 20 ms loop (a
    sample that starts on a cold core, caches and predictors, takes longer), and `prepare()`
    called after each sample as the ECU does: the feedback phase's wall time, both solvers."""
    print(f"\nafter {idle * 1e3:g} ms idle, prepared: wall time per sample [ms]; target: feedback median 0.1 ms")
    print(f"{'':20s}" + "".join(f"{label + ' feedback':^18s}" for label, _ in PATHS) + f"{'MPC prepare()':^18s}")
    print(f"{'scenario':20s}" + f"{'median':>9s}{'p99':>9s}" * 3)
    every = {label: [] for label, _ in PATHS}
    for name in names:
        scenario = resolve_scenario(name)
        row = ""
        for label, reference in PATHS:
            preparations = []
            ms = run(scenario, idle, preparations, reference)[0] * 1e3
            every[label].append(ms)
            row += f"{np.median(ms):9.3f}{np.percentile(ms, 99):9.3f}"
        prepared = np.array(preparations) * 1e3
        print(f"{name:20s}{row}{np.median(prepared):9.3f}{np.percentile(prepared, 99):9.3f}")
    print(f"{'all':20s}" + "".join(f"{np.median(np.concatenate(every[label])):9.3f}"
                                   f"{np.percentile(np.concatenate(every[label]), 99):9.3f}" for label, _ in PATHS))


if __name__ == "__main__":
    main()
