"""A sample's 1 ms steps as one block (issue 21): the plant's substeps in one call, the trace's
rows of a block and the CSV lines of the run files equal what the one-step paths give."""

import csv
import io
import math

import numpy as np
import orjson
import pytest

from harness.rundir import _repr_lines, csv_lines, csv_text
from lkfmu._jit import FREE, bind
from lkfmu.errors import ModelDomainError
from lkfmu.geometry import footprint_corners, vehicle_footprint
from lkfmu.reprtext import csv_layout
from lkfmu.risk import FIGURES, RiskMonitor, figures_of
from lkfmu.scenario import resolve_scenario
from lkfmu.simulation import run_closed_loop
from lkfmu.trace import STEP_COLUMNS, Trace, _remainder
from lkfmu.vehicle import (at_rest, params_of, params_vector, plant_step, plant_steps, substep_times,
                           timed_plant_steps)


def _one_at_a_time(state, delta, beta, duration, n, p):
    """plant_step n times, as the loop did: the states until one raises or comes to rest."""
    states = []
    try:
        for _ in range(n):
            state = plant_step(state, delta, beta, duration / n, p)
            states.append(state)
            if at_rest(state):
                break
    except ModelDomainError as error:
        return np.array(states).reshape(-1, 6), str(error)
    return np.array(states), None


@pytest.mark.parametrize("start, delta, beta, ends", [
    ([0.0, 0.0, 0.1, 10.0, 0.5, 0.1], 0.05, -0.2, "all"),  # driving on: all 20 steps
    ([0.0, 0.0, 0.0, 0.35, 0.0, 0.0], 0.0, -0.9, "rest"),  # braked to rest within the block
    ([1e6 - 0.05, 0.0, 0.0, 10.0, 0.0, 0.0], 0.0, 0.0, "error"),  # beyond the state's bound after 5 steps
    ([0.0, 0.0, 0.0, 10.0, 0.0, 0.0], 0.0, 1.0, "error"),  # beta outside (-1, 1): rejected before the first step
])
def test_a_block_of_plant_steps_is_plant_step_repeated_stopping_where_it_stops(params, start, delta, beta, ends):
    block, error = plant_steps(np.array(start), delta, beta, 0.02, 20, params)
    states, message = _one_at_a_time(np.array(start), delta, beta, 0.02, 20, params)
    assert block.tobytes() == states.tobytes()
    assert (error is None and message is None) or str(error) == message
    assert {"all": len(block) == 20 and error is None, "rest": 0 < len(block) < 20 and at_rest(block[-1]),
            "error": len(block) < 20 and error is not None}[ends]


def test_the_footprints_corners_of_many_poses_are_each_pose_s_box_corners(params):
    rng = np.random.default_rng(7)
    states = np.column_stack([rng.uniform(-300, 300, 5000), rng.uniform(-30, 30, 5000), rng.uniform(-7, 7, 5000)])
    expected = np.array([vehicle_footprint(x, y, psi, params).corners() for x, y, psi in states])
    assert footprint_corners(states, params).tobytes() == expected.tobytes()


def test_a_trace_s_blocks_record_what_its_single_steps_record():
    """table4 (obstacle, lane departure, slip events) as blocks of 12 rows and row by row: the
    same rows, events and least clearances."""
    scenario = resolve_scenario("table4")
    run = run_closed_loop(scenario).trace
    rows = np.array([[row[name] for name in STEP_COLUMNS] for row in run.steps], dtype=float)
    blocks, single = Trace(scenario), Trace(scenario)
    for start in range(0, len(rows), 12):
        part = rows[start:start + 12]
        sample, delta, beta = int(part[0, 1]), part[0, 9], part[0, 10]
        same = (part[:, 1] == sample) & (part[:, 9] == delta) & (part[:, 10] == beta)
        part = part[:np.argmin(same) if not same.all() else len(part)]
        blocks.record_steps(part[:, 0], sample, part[:, 2:8], delta, beta)
        for row in part:
            single.record_step(row[0], sample, row[2:8], delta, beta)
    recorded = [blocks.column(name).tobytes() for name in STEP_COLUMNS]
    assert recorded == [single.column(name).tobytes() for name in STEP_COLUMNS]
    assert blocks.events == single.events and blocks.box_clearances == single.box_clearances
    assert any("collision" in text or "lane departure" in text or "slip" in text for _, _, text in blocks.events)


def test_a_bound_kernel_gives_what_the_kernel_called_with_all_its_arguments_gives():
    """`bind`: figures_of with a monitor's fixed arguments bound (the road's arrays, the box
    clearances it lowers in place), on table4's states in blocks, gives the rows and least
    clearances of figures_of called with all its arguments each time."""
    scenario = resolve_scenario("table4")
    states = np.column_stack([run_closed_loop(scenario).trace.column(name) for name in ("X", "Y", "psi", "vx", "vy", "r")])
    bound_monitor, whole_monitor = (RiskMonitor(scenario.road, scenario.vehicle, scenario.tlc_warning,
                                                scenario.ttc_warning) for _ in range(2))
    bound = bind(figures_of, *bound_monitor.fixed_arguments(), FREE, FREE, FREE, FREE)
    for block in np.array_split(states, 37):
        by_bound, by_whole = np.empty((len(block), len(FIGURES))), np.empty((len(block), len(FIGURES)))
        bound_monitor.advance(bound(*bound_monitor.state_arguments(block), by_bound))
        whole_monitor.advance(figures_of(*whole_monitor.fixed_arguments(), *whole_monitor.state_arguments(block),
                                         by_whole))
        assert by_bound.tobytes() == by_whole.tobytes()
    assert bound_monitor.box_clearances.tolist() == whole_monitor.box_clearances.tolist()
    assert min(bound_monitor.box_clearances) < 5.0  # the obstacle was passed


def _special_values(rng, n):
    values = rng.normal(0, 1, n) * 10.0 ** rng.integers(-8, 18, n)
    values[rng.random(n) < 0.05] = 0.0
    values[rng.random(n) < 0.02] = -0.0
    values[rng.random(n) < 0.03] = math.inf
    values[rng.random(n) < 0.01] = -math.inf
    values[rng.random(n) < 0.01] = math.nan
    edges = [1e-4, np.nextafter(1e-4, 0), -1e-4, 1e16, np.nextafter(1e16, 0), -1e16, 5e-324, 1.7976931348623157e308]
    values[:len(edges)] = edges
    return values


@pytest.mark.parametrize("lines", [csv_lines, _repr_lines], ids=["compiled", "python"])
def test_csv_lines_are_csv_writer_s_lines_of_the_row_dicts(lines):
    """Many random and edge values (exponents from 1e-8 to 1e18, zeros, inf, nan): the lines
    equal csv.writer's of the cells as the rows' dicts give them (Python floats, the sample
    an int, the warnings bools), with compiled code and without; also where every non-finite
    value is inf."""
    rng = np.random.default_rng(11)
    rows = _special_values(rng, 5000 * len(STEP_COLUMNS)).reshape(-1, len(STEP_COLUMNS))
    rows[:, 1] = rng.integers(0, 10**6, len(rows))
    rows[:, -2:] = rng.integers(0, 2, (len(rows), 2))
    only_inf = np.where(np.isfinite(rows), rows, math.inf)  # the common block: no nan, no -inf
    for block in (rows, only_inf):
        expected = io.StringIO()
        writer = csv.writer(expected)
        for row in block.tolist():
            writer.writerow([int(v) if j == 1 else int(bool(v)) if j >= len(row) - 2 else v for j, v in enumerate(row)])
        assert lines(block) == expected.getvalue()
    assert csv_lines(rows[:0]) == ""


def _doubles(rng, n: int) -> np.ndarray:
    """Doubles of every kind: random bit patterns (subnormals among them), log-uniform
    magnitudes around repr's switches to an exponent (1e-4, 1e16) and the ends of the range,
    powers of ten and their neighbours, short decimals (values near halfway between two
    neighbours' digits), both signs; finite only."""
    signs = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    powers = 10.0 ** np.arange(-323, 309)
    values = np.concatenate([
        rng.integers(0, 2**64, n, dtype=np.uint64).view(np.float64),
        rng.integers(0, 2**52, n // 4, dtype=np.uint64).view(np.float64),  # subnormals
        *(signs * 10.0 ** rng.uniform(low, high, n) for low, high in ((-7, -3), (14, 18), (-323, -300), (300, 308))),
        powers, np.nextafter(powers, 0), np.nextafter(powers, np.inf), -powers,
        signs * rng.integers(1, 10**6, n) * 10.0 ** rng.integers(-300, 300, n),
        [0.0, -0.0, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, 9.999999999999999e-05],
    ])
    return values[np.isfinite(values)]


def test_csv_layout_writes_repr_s_text_of_every_kind_of_double():
    """orjson's text of an array relaid by the compiled pass is `repr`'s text of each value
    (row by row, comma-separated), on 1.25 million doubles of every kind."""
    values = _doubles(np.random.default_rng(3), 200_000)
    columns = 22
    rows = values[:len(values) // columns * columns].reshape(-1, columns)
    text = csv_layout(orjson.dumps(rows, option=orjson.OPT_SERIALIZE_NUMPY), np.zeros(columns, dtype=bool))
    assert text == "".join(",".join(map(repr, row)) + "\r\n" for row in rows.tolist())


def test_sample_blocks_column_by_column_are_csv_writer_s_lines():
    """Blocks of cells whose columns hold one kind each (floats of every magnitude with nan and
    inf, integers near the end of the exact range and beyond, booleans, words) and blocks that
    mix kinds in a column: `csv_text` writes csv.writer's lines of each."""
    rng = np.random.default_rng(11)
    for k in range(400):
        n = int(rng.integers(8, 30))  # `_special_values` puts its 8 edges first
        floats = _special_values(rng, n).tolist()
        integers = rng.integers(-10**6, 10**6, n).tolist()
        if k % 4 == 0:  # about the largest integers the float array holds exactly, and beyond
            integers[0] = int(rng.choice([10**15 - 1, -(10**15) + 1, 10**15, 2**53 + 1, 10**17]))
        flags = (rng.random(n) < 0.5).tolist()
        words = rng.choice(["converged", "max_iterations", "a.b-c_1"], n).tolist()
        cells = [list(row) for row in zip(floats, integers, words, flags, rng.random(n).tolist())]
        if k % 5 == 0:  # a column of floats and integers, one of words and a number
            cells[-1][0 if k % 10 else 2] = int(rng.integers(0, 9))
        expected = io.StringIO()
        csv.writer(expected).writerows([[int(v) if isinstance(v, bool) else v for v in row] for row in cells])
        assert csv_text([list(row) for row in cells]) == expected.getvalue()


def test_run_files_written_in_blocks_hold_csv_writer_s_lines_of_every_row(tmp_path, monkeypatch):
    """Step rows in blocks of 1-40 and sample rows (floats of all magnitudes, integers, a
    status word, a boolean, and cells csv.writer must quote or spell itself), written whenever
    the interval passes or an event comes: the files are csv.writer's lines of the rows one by
    one, in order, and the events follow the rows before them."""
    from harness import rundir
    from lkfmu.trace import SAMPLE_COLUMNS

    rng = np.random.default_rng(5)
    clock = iter(np.cumsum(rng.exponential(rundir.WRITE_INTERVAL / 3, 10**6)))
    monkeypatch.setattr(rundir.clock, "monotonic", lambda: next(clock))
    files = rundir.RunFiles(tmp_path, "")
    steps, samples = io.StringIO(), io.StringIO()
    step_writer, sample_writer = csv.writer(steps), csv.writer(samples)
    step_writer.writerow(STEP_COLUMNS)
    sample_writer.writerow(SAMPLE_COLUMNS)
    odd = ["a, b", 'say "x"', np.float64(1e-7), None, True, "line\nbreak"]
    for k in range(300):
        rows = _special_values(rng, rng.integers(1, 41) * len(STEP_COLUMNS)).reshape(-1, len(STEP_COLUMNS))
        rows[:, 1] = k
        rows[:, -2:] = rng.integers(0, 2, (len(rows), 2))
        files.add_steps(rows)
        for row in rows.tolist():
            step_writer.writerow([int(v) if j == 1 else int(bool(v)) if j >= len(row) - 2 else v
                                  for j, v in enumerate(row)])
        cells = [*_special_values(rng, len(SAMPLE_COLUMNS)).tolist()]
        cells[1], cells[13], cells[15] = k, bool(k % 2), "converged" if k % 7 else odd[k // 7 % len(odd)]
        files.add_samples([dict(zip(SAMPLE_COLUMNS, cells)), {**dict(zip(SAMPLE_COLUMNS, cells)), "step": k}])
        sample_writer.writerows([[int(v) if isinstance(v, bool) else v for v in cells]] * 2)
        if k % 50 == 0:
            files.event(float(k), "info", f"event {k}")
            assert (tmp_path / "timeseries.csv").read_bytes() == steps.getvalue().encode()
    files.close()
    assert (tmp_path / "timeseries.csv").read_bytes() == steps.getvalue().encode()
    assert (tmp_path / "samples.csv").read_bytes() == samples.getvalue().encode()
    assert (tmp_path / "events.log").read_text().splitlines()[-1].split() == ["250.000000", "INFO", "event", "250"]


def test_the_plant_s_block_gives_substep_times_instants_and_the_heading_error_is_math_remainder_s(params):
    """The instants `timed_plant_steps` gives with its states are `substep_times`' (also where
    the block stops early); the trace kernel's wrap of the heading error is `math.remainder`'s
    bit for bit, on random angles, multiples of pi (the half-way cases) and signed zeros."""
    for start, beta in (([0.0, 0.0, 0.1, 10.0, 0.5, 0.1], -0.2), ([0.0, 0.0, 0.0, 0.35, 0.0, 0.0], -0.9)):
        times, states, error = timed_plant_steps(3.25, np.array(start), 0.05, beta, 0.02, 20, params)
        assert error is None and 0 < len(states) == len(times)
        assert times.tobytes() == substep_times(3.25, 0.02, 20, len(states)).tobytes()
        assert states.tobytes() == plant_steps(np.array(start), 0.05, beta, 0.02, 20, params)[0].tobytes()
    rng = np.random.default_rng(5)
    angles = np.concatenate([rng.uniform(-60, 60, 20000), rng.normal(0, 1e-3, 2000), np.arange(-40, 41) * math.pi,
                             [0.0, -0.0, 5e-324, -5e-324]]).tolist()
    wrapped = [_remainder(x, 2 * math.pi) for x in angles]
    expected = [math.remainder(x, 2 * math.pi) for x in angles]
    assert np.array(wrapped).tobytes() == np.array(expected).tobytes()


def test_substep_times_are_numpy_s_instants_and_parameters_pass_as_an_array():
    """The compiled instants equal numpy's t + duration * arange(1, m + 1) / n bit for bit (the
    loop's former expression); the parameter array gives back the same VehicleParams."""
    rng = np.random.default_rng(8)
    for _ in range(5000):
        t, duration, n = rng.uniform(0.0, 60.0), rng.uniform(1e-4, 0.2), int(rng.integers(1, 200))
        m = int(rng.integers(1, n + 1))
        assert np.array_equal(substep_times(t, duration, n, m), t + duration * np.arange(1, m + 1) / n)
    p = resolve_scenario("table4").vehicle
    assert tuple(params_of(params_vector(p))) == tuple(p)
