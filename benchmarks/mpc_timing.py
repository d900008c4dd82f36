"""NMPC time per sample, with a profile, and its QP solver against proxsuite and OSQP.

    python benchmarks/mpc_timing.py [--repeat N] [--core C]

Pinned to one core (default: core 1). Runs straight roads at 10, 20 and 33 m/s (1 m off the
line), the paper's scenarios with controller.kind = "mpc" and the 80 m bend beyond the friction
limit (curve_r80_30: the speed reference brakes, the slip bounds are active), at the default
horizon (1.5 s, 20 intervals); prints per scenario the controller's wall time per sample
(median, p99, max) and where it goes (linearisation: the RK4 intervals' forward-difference
Jacobians and the errors to the ideal line; condensing: building the dense QP; QP: moving it to
the measurement and the dual active-set solve; other: the Python glue, shift, projection of the
measurement, the Decision).
Then iso3888_15 back to back against 18 ms asleep before each sample (as in the ECU's loop), the
whole step and its feedback phase alone (the ECU calls `prepare()` after each sample), and
the QPs of the 20 m/s run solved again by proxsuite (dense ProxQP) and OSQP where installed, for
the solver choice.
The first run of each scenario is a warm-up (numba loads its cache).
"""

import argparse
import os
import time

import numpy as np

import lkfmu.simulation as simulation
from harness.compare import scenario_as
from lkfmu.control import make_controller
from lkfmu.control.mpc.qp import INFINITE
from lkfmu.scenario import scenario_from_data
from lkfmu.vehicle import simulate_hold

SHIPPED = ("table4", "table3", "table3_rough", "rough_obstacle", "inclined_12", "curve_r80_30")


def straight(speed):
    return scenario_from_data({
        "name": f"straight_{speed:g}_m_s", "vehicle": {"parameters": "static"},
        "road": {"type": "straight", "length": 400.0}, "initial": {"y": -1.0, "vx": speed},
        "controller": {"kind": "mpc", "vmax": speed}, "simulation": {"t_end": 6.0}})


def run(scenario, idle: float = 0.0, prepared: list | None = None):
    """The closed loop (as lkfmu.simulation runs it); per-sample wall and CPU times [s] and the
    controller (for its profile). CPU time (this thread's) leaves out the time the loaded
    machine gives to other processes. `idle`: seconds slept before each sample, as a paced loop
    waits for its next period. `prepared`: a list that receives the wall time of `prepare()`,
    called after each sample as the ECU does (the step then times only the feedback phase)."""
    controller = make_controller(scenario)
    state, t = scenario.initial_state.copy(), 0.0
    wall, cpu = [], []
    while t < scenario.t_end - simulation.END_TOLERANCE:
        if idle:
            time.sleep(idle)
        started, started_cpu = time.perf_counter(), time.thread_time()
        decision = controller.step(state)
        cpu.append(time.thread_time() - started_cpu)
        wall.append(time.perf_counter() - started)
        if prepared is not None:
            started = time.perf_counter()
            controller.prepare()
            prepared.append(time.perf_counter() - started)
        duration = min(decision.dt, scenario.t_end - t)
        state = simulate_hold(state, decision.delta, decision.beta, duration, scenario.vehicle,
                              scenario.step)
        t += duration
    return np.array(wall), np.array(cpu), controller


def compare_qp_solvers(scenario, limit=150):
    """Solve the QPs of a run again with proxsuite and OSQP (where installed)."""
    controller = make_controller(scenario)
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
    controller._qp.solve = solve
    solvers = {"dual active set (ours)": lambda h, g, c, b, lo, up: solve(h, g, c, b, lo, up)[0]}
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
    reference = [solvers["dual active set (ours)"](*qp) for qp in captured]
    print(f"\nthe {len(captured)} QPs of {scenario.name} ({len(captured[0][1])} variables, "
          f"{len(captured[0][3])} rows + box), solved again:")
    print(f"{'solver':26s}{'median ms':>11s}{'p99 ms':>9s}{'failed':>8s}{'max |dz - ours|':>17s}")
    for name, solver in solvers.items():
        times, failed, worst = [], 0, 0.0
        for qp, ours in zip(captured, reference):
            started = time.perf_counter()
            z = solver(*qp)
            times.append(time.perf_counter() - started)
            if z is None:
                failed += 1
            elif ours is not None:
                worst = max(worst, float(np.max(np.abs(z[:len(ours)] - ours))))
        times = np.array(times) * 1e3
        print(f"{name:26s}{np.median(times):11.3f}{np.percentile(times, 99):9.3f}{failed:8d}{worst:17.2e}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--core", type=int, default=1)
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        cores = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {args.core if args.core in cores else min(cores)})
    print(f"NMPC, default horizon; one core; {args.repeat} timed runs per scenario; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"{'':26s}{'wall time per sample [ms]':^27s}{'CPU time [ms]':^18s}{'share of wall time [%]':^30s}")
    print(f"{'scenario':18s}{'samples':>8s}{'median':>9s}{'p99':>9s}{'max':>9s}{'median':>9s}{'p99':>9s}"
          f"{'lin':>7s}{'cond':>7s}{'QP':>7s}{'other':>9s}")
    every, every_cpu = [], []
    for scenario in [straight(10.0), straight(20.0), straight(33.0)] + [scenario_as(n, "mpc") for n in SHIPPED]:
        run(scenario)  # warm-up
        wall, cpu, profile = [], [], {"linearisation": 0.0, "condensing": 0.0, "qp": 0.0}
        for _ in range(args.repeat):
            w, c, controller = run(scenario)
            wall.append(w)
            cpu.append(c)
            for key in profile:
                profile[key] += controller.profile[key]
        wall, cpu = np.concatenate(wall), np.concatenate(cpu)
        every.append(wall)
        every_cpu.append(cpu)
        shares = [100 * profile[k] / wall.sum() for k in ("linearisation", "condensing", "qp")]
        ms, cms = wall * 1e3, cpu * 1e3
        print(f"{scenario.name:18s}{len(ms) // args.repeat:8d}{np.median(ms):9.3f}{np.percentile(ms, 99):9.3f}"
              f"{ms.max():9.3f}{np.median(cms):9.3f}{np.percentile(cms, 99):9.3f}"
              f"{shares[0]:7.0f}{shares[1]:7.0f}{shares[2]:7.0f}{100 - sum(shares):9.0f}")
    ms, cms = np.concatenate(every) * 1e3, np.concatenate(every_cpu) * 1e3
    print(f"{'all':18s}{len(ms):8d}{np.median(ms):9.3f}{np.percentile(ms, 99):9.3f}{ms.max():9.3f}"
          f"{np.median(cms):9.3f}{np.percentile(cms, 99):9.3f}")
    print("target: median 1 ms, p99 3 ms; openpilot's acados lateral MPC (compiled C): 0.2-0.3 ms mean")
    idle_after(scenario_as("iso3888_15", "mpc"))
    compare_qp_solvers(straight(20.0))


def idle_after(scenario, idle: float = 0.018) -> None:
    """The samples back to back against each after `idle` s asleep, as in the ECU's 20 ms loop
    (a sample that starts on a cold core, caches and predictors, takes longer); the whole step,
    and the feedback phase alone with `prepare()` called after each sample, as the ECU does."""
    print(f"\n{scenario.name}, wall time per sample [ms]:{'median':>9s}{'p99':>9s}{'max':>9s}")
    for label, pause in (("back to back", 0.0), (f"after {idle * 1e3:g} ms idle", idle)):
        ms = run(scenario, pause)[0] * 1e3
        print(f"  {label + ', whole step':39s}{np.median(ms):9.3f}{np.percentile(ms, 99):9.3f}{ms.max():9.3f}")
        preparations = []
        ms, prepared = run(scenario, pause, preparations)[0] * 1e3, np.array(preparations) * 1e3
        print(f"  {label + ', feedback (prepared)':39s}{np.median(ms):9.3f}{np.percentile(ms, 99):9.3f}"
              f"{ms.max():9.3f}")
        print(f"  {label + ', prepare()':39s}{np.median(prepared):9.3f}{np.percentile(prepared, 99):9.3f}"
              f"{prepared.max():9.3f}")


if __name__ == "__main__":
    main()
