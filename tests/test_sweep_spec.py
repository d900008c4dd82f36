"""Sweep SPECs: designs, dotted paths, validation before any run, the results writer."""

import itertools
import tomllib

import pyarrow.parquet as pq
import pytest

from csvfiles import read_rows
from harness.cli import main
from harness.sweep import run as sweep_run
from harness.sweep.results import ResultsWriter, read_journal, results_schema
from harness.sweep.spec import SpecError, case_id, load_spec, parse_spec, shipped_specs
from lkfmu.errors import LkfmuError
from lkfmu.scenario import resolve_scenario_path

TABLE4 = tomllib.loads(resolve_scenario_path("table4").read_text())


def spec(body: str, head: str = 'name = "s"\nscenario = "table4"\n') -> str:
    return head + body


def test_grid_is_every_combination_and_ranges_include_stop():
    sweep = parse_spec(spec('[vary]\n"initial.vx" = [8.0, 10.0]\n'
                            '"obstacles.1.epsilon" = { start = 0.1, stop = 0.5, step = 0.2 }\n'), "s.toml")
    assert sweep.fields == ("initial.vx", "obstacles.1.epsilon")
    expected = list(itertools.product([8.0, 10.0], [0.1, 0.3, 0.5]))
    assert [tuple(c.values.values()) for c in sweep.cases] == expected
    for case, (vx, epsilon) in zip(sweep.cases, expected):
        assert case.data["initial"]["vx"] == vx
        assert case.data["obstacles"][0]["epsilon"] == epsilon  # obstacle 1 is the first
        assert case.data["obstacles"][0]["x0"] == TABLE4["obstacles"][0]["x0"]
        assert case.data["controller"] == TABLE4["controller"]


def test_nested_and_quoted_paths_are_the_same_field():
    quoted = parse_spec(spec('[vary]\n"simulation.step" = [0.001, 0.002]\n'), "a.toml")
    nested = parse_spec(spec('[vary]\nsimulation.step = [0.001, 0.002]\n'), "b.toml")
    assert [c.values for c in quoted.cases] == [c.values for c in nested.cases]
    assert [c.case_id for c in quoted.cases] == [c.case_id for c in nested.cases]


def test_case_ids_are_stable_hashes_of_the_values():
    sweep = parse_spec(spec('[vary]\n"initial.vx" = [8.0, 10.0]\n'), "s.toml")
    again = parse_spec(spec('[fixed]\n"simulation.t_end" = 0.5\n[vary]\n"initial.vx" = [10.0, 8.0]\n'), "t.toml")
    assert {c.case_id for c in sweep.cases} == {c.case_id for c in again.cases}
    assert sweep.cases[0].case_id == case_id({"initial.vx": 8.0}) != sweep.cases[1].case_id
    assert sweep.context != again.context  # the fixed override changes what the cases share


def test_random_design_is_seeded_and_within_bounds():
    text = spec('[vary]\n"vehicle.mu" = { uniform = [0.4, 0.9] }\n"controller.solver" = ["lm", "lbfgsb"]\n',
                head='name = "r"\nscenario = "table4"\ndesign = "random"\nsamples = 20\nseed = 7\n')
    first, second = parse_spec(text, "r.toml"), parse_spec(text, "r.toml")
    assert [c.values for c in first.cases] == [c.values for c in second.cases]
    mus = [c.values["vehicle.mu"] for c in first.cases]
    assert len(first.cases) == 20 and all(0.4 <= mu <= 0.9 for mu in mus) and len(set(mus)) == 20
    assert {c.values["controller.solver"] for c in first.cases} == {"lm", "lbfgsb"}
    other = parse_spec(text.replace("seed = 7", "seed = 8"), "r.toml")
    assert [c.values for c in other.cases] != [c.values for c in first.cases]


def test_grid_uniform_samples_and_list_items_and_linked_fields():
    sweep = parse_spec(spec('[vary]\n"vehicle.mu" = { uniform = [0.4, 0.9], samples = 3, seed = 1 }\n'
                            '"controller.weights.2" = [0.2, 0.45]\n"initial.vx" = [7.0]\n'
                            '[linked]\n"controller.vmax" = "initial.vx"\n'), "s.toml")
    assert len(sweep.cases) == 6 and sweep.fields == ("vehicle.mu", "controller.weights.2", "initial.vx")
    for case in sweep.cases:
        weights = case.data["controller"]["weights"]
        assert weights[1] == case.values["controller.weights.2"]  # p2, numbered from 1
        assert weights[0] == TABLE4["controller"]["weights"][0]
        assert case.data["controller"]["vmax"] == 7.0 == case.data["initial"]["vx"]


@pytest.mark.parametrize("body, names", [
    ('[vary]\n"initial.vz" = [1.0]\n', "initial.vz: no scenario field initial.vz"),
    ('[vary]\n"obstacles.2.epsilon" = [0.1]\n', "obstacles.2: the base scenario's obstacles are numbered 1..1"),
    ('[vary]\n"obstacles.0.epsilon" = [0.1]\n', "obstacles.0: the base scenario's obstacles are numbered 1..1"),
    ('[vary]\n"initial.vx" = [10.0, 200.0]\n', "initial.vx = 200.0): initial.vx: 200.0 is out of range"),
    ('[vary]\n"obstacles.1.epsilon" = [0.1, 4.0]\n', "obstacles.1: smooth obstacle: |epsilon| = 4.0 m exceeds"),
    ('[vary]\n"controller.weights.5" = [1.0]\n', "controller.weights.5: items are numbered 1..4"),
    ('[vary]\n"initial" = [1.0]\n', "initial: names a table"),
    ('[vary]\n"initial.vx" = { start = 1.0, stop = 0.5, step = 0.1 }\n', "vary.initial.vx: expected step > 0"),
    ('[vary]\n"initial.vx" = { uniform = [1.0, 2.0] }\n', "vary.initial.vx.samples: a grid design needs"),
    ('[vary]\n"initial.vx" = [1.0, 1.0]\n', "vary.initial.vx: 1.0 is listed twice"),
    ('[vary]\n"initial.vx" = [1.0, "fast"]\n', "vary.initial.vx: values of one kind only"),
    ('[vary]\n', "vary: no field to vary"),
    ('[fixed]\n"initial.vx" = 5.0\n[vary]\n"initial.vx" = [1.0]\n', "initial.vx: set twice"),
    ('[vary]\n"initial.vx" = [1.0]\n[linked]\n"controller.vmax" = "initial.vy"\n', "linked.controller.vmax"),
    ('design = "latin"\n[vary]\n"initial.vx" = [1.0]\n', "design: 'latin' is not one of"),
    # numpy's seeds are >= 0 (a negative one raised numpy's ValueError), its spans finite (OverflowError)
    ('design = "random"\nsamples = 2\nseed = -1\n[vary]\n"initial.vx" = [8.0, 10.0]\n',
     "seed: expected an integer >= 0, got -1"),
    ('seed = -1\n[vary]\n"initial.vx" = { uniform = [8.0, 10.0], samples = 2 }\n', "seed: expected an integer >= 0"),
    ('[vary]\n"initial.vx" = { uniform = [8.0, 10.0], samples = 2, seed = -5 }\n',
     "vary.initial.vx.seed: expected an integer >= 0, got -5"),
    ('[vary]\n"initial.vx" = { uniform = [-1e308, 1e308], samples = 2 }\n', "vary.initial.vx.uniform: expected"),
    ('[vary]\n"initial.vx" = { start = -1e308, stop = 1e308, step = 1.0 }\n', "vary.initial.vx: more than 100000"),
    ('[vary]\n"initial.vx" = { start = 0.0, stop = 1.0, step = 1e-300 }\n', "vary.initial.vx: more than 100000"),
])
def test_bad_specs_name_the_field(body, names):
    with pytest.raises(SpecError) as raised:
        parse_spec(spec(body), "bad.toml")
    message = str(raised.value)
    assert message.startswith("bad.toml: ") and names in message, message


@pytest.fixture
def no_cluster(monkeypatch):
    """A sweep that starts a cluster fails the test: what is refused is refused before any run."""
    def connect(options):
        raise AssertionError("a cluster was started for a sweep that is refused")

    monkeypatch.setattr(sweep_run, "connect", connect)


def test_a_bad_spec_fails_before_any_run(tmp_path, no_cluster, capsys):
    bad = tmp_path / "bad.toml"
    # the last case of the grid is the bad one: no case may run before validation finds it
    bad.write_text(spec('[vary]\n"initial.vx" = [8.0, 10.0, 0.0]\n'))
    out = tmp_path / "out"
    assert main(["sweep", str(bad), "--out", str(out), "--quiet"]) == 2
    error = capsys.readouterr().err
    assert "bad.toml: case" in error and "initial.vx: 0.0 is out of range, expected a number in [0.1, 100]" in error
    assert not out.exists()


@pytest.mark.parametrize("options, words", [
    (["--x", "bogus", "--plot"], "bogus is not a varied field of this sweep (varied: initial.vx)"),
    (["--y", "initial.vx", "--plot"], "x, y and panel must be different fields"),
    (["--x", "initial.vx"], "--x: choose the map's fields, give --plot too"),
    (["--out", "{file}"], "--out {file}: is not a folder"),
    (["--out", "{file}/sweep"], "--out {file}/sweep: {file} is not a folder"),
])
def test_bad_sweep_options_fail_before_any_run(tmp_path, no_cluster, capsys, options, words):
    """--x bogus --plot ran every case before it was refused; --out a file raised FileExistsError."""
    good = tmp_path / "good.toml"
    good.write_text(spec('[vary]\n"initial.vx" = [8.0, 10.0]\n'))
    file = tmp_path / "afile"
    file.write_text("")
    options = [option.format(file=file) for option in options]
    out = [] if "--out" in options else ["--out", str(tmp_path / "out")]
    assert main(["sweep", str(good), "--quiet", *out, *options]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and words.format(file=file) in error, error
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "good.toml"]


def test_shipped_specs_validate():
    specs = shipped_specs()
    assert {"table4_obstacle", "paper_vs_mpc"} <= set(specs)
    sweep = load_spec("table4_obstacle")
    assert sweep.fields == ("obstacles.1.xe", "obstacles.1.epsilon", "initial.vx")
    assert len(sweep.cases) == 5 * 5 * 5
    for case in sweep.cases:
        assert case.data["obstacles"][0]["x0"] == 14.0
        assert case.data["controller"]["vmax"] == case.values["initial.vx"]


def test_the_mpc_spec_validates_once_the_mpc_exists():
    from lkfmu.control import CONTROLLER_KINDS

    if "mpc" in CONTROLLER_KINDS:
        sweep = load_spec("paper_vs_mpc")
        assert {case.data["controller"]["kind"] for case in sweep.cases} == {"paper", "mpc"}
        assert len(sweep.cases) == 5 * 5 * 2
    else:  # no MPC yet: the SPEC fails before any run, naming the field and the value
        with pytest.raises(SpecError, match=r"controller.kind = 'mpc'\): controller.kind: 'mpc' is not one of"):
            load_spec("paper_vs_mpc")


def _row(sweep, case, **figures):
    return {"case_id": case.case_id, **case.values, "status": "completed", "success": True, **figures}


def test_writer_keeps_one_row_per_case_and_survives_a_torn_line(tmp_path):
    sweep = parse_spec(spec('[vary]\n"initial.vx" = [8.0, 10.0, 12.0]\n'), "s.toml")
    schema = results_schema(sweep)
    first, second, third = sweep.cases
    writer = ResultsWriter(tmp_path, schema)
    assert writer.add(_row(sweep, first, rms_deviation=0.1 + 0.2))
    assert not writer.add(_row(sweep, first, rms_deviation=9.0))  # a retried task's second result
    assert writer.add(_row(sweep, second, min_clearance=None, samples=3))
    writer.close()
    rows = read_rows(tmp_path / "results.csv")
    assert [r["case_id"] for r in rows] == [first.case_id, second.case_id]
    assert float(rows[0]["rms_deviation"]) == 0.1 + 0.2  # floats round-trip exactly
    table = pq.read_table(tmp_path / "results.parquet").to_pylist()
    assert [r["case_id"] for r in table] == [first.case_id, second.case_id]
    assert table[0]["rms_deviation"] == 0.1 + 0.2 and table[1]["min_clearance"] is None
    assert table[1]["samples"] == 3 and table[1]["initial.vx"] == 10.0

    with open(tmp_path / "results.csv", "a") as handle:  # a crash in the middle of a row
        handle.write(f"{third.case_id},12.0,comp")
    resumed = ResultsWriter(tmp_path, schema, read_journal(tmp_path / "results.csv", schema))
    assert resumed.written == {first.case_id, second.case_id}
    assert resumed.add(_row(sweep, third))
    resumed.close()
    rows = read_journal(tmp_path / "results.csv", schema)
    assert [r["case_id"] for r in rows] == [first.case_id, second.case_id, third.case_id]
    assert rows[2]["status"] == "completed" and rows[0]["rms_deviation"] == 0.1 + 0.2


def test_sweep_plot_draws_a_map_per_panel_value(tmp_path):
    from PIL import Image

    from harness.sweep.plot import plot_sweep, stability_grids
    from harness.sweep.results import read_results

    sweep = parse_spec(spec('[vary]\n"obstacles.1.epsilon" = [0.1, 0.3]\n"initial.vx" = [8.0, 10.0, 12.0]\n'
                            '"controller.solver" = ["lm", "lbfgsb"]\n'), "s.toml")
    writer = ResultsWriter(tmp_path, results_schema(sweep))
    written = {}
    for k, case in enumerate(sweep.cases):
        written[tuple(case.values.values())] = (k % 3 != 0, 0.1 * k)
        writer.add(_row(sweep, case, success=k % 3 != 0, min_clearance=0.1 * k))
    writer.close()
    assert main(["sweep-plot", str(tmp_path)]) == 0
    path = tmp_path / "map-obstacles.1.epsilon-initial.vx-by-controller.solver.png"
    assert Image.open(path).size[0] > Image.open(path).size[1]  # two panels side by side
    grids = stability_grids(read_results(tmp_path)[0].to_pylist(), "obstacles.1.epsilon", "initial.vx",
                            "controller.solver")
    assert list(grids) == ["lbfgsb", "lm"]
    for solver, (x_labels, y_labels, success, clearance) in grids.items():
        assert x_labels == ["0.1", "0.3"] and y_labels == ["8", "10", "12"]
        for i, epsilon in enumerate([0.1, 0.3]):
            for j, vx in enumerate([8.0, 10.0, 12.0]):
                good, gap = written[(epsilon, vx, solver)]
                assert success[j, i] == float(good) and clearance[j, i] == gap
    with pytest.raises(LkfmuError, match="initial.vy is not a varied field of this sweep"):
        plot_sweep(tmp_path, x="initial.vy")
