"""Fuzzing the CLI as new users drive it (issue 18, the classes behind its items): arguments and
paths, sweep SPECs and results files, foreign vehicle FMUs of every variable set, fault
combinations. Every case ends with exit 0, 1 with a one-line reason, 2 for bad input, or 130;
never a traceback, a signal death or a hang; a run directory always holds a valid
evaluation.json, and what events.log states about the vehicle holds in its timeseries.csv.

Derandomised (the same examples every run) and bounded (max_examples), so that CI takes about
a minute for the whole module on a 2-core host."""

import csv
import json
import math
import re
import shutil

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from foreign_fmu import STATE, build_vehicle_fmu
from harness.can.codec import FrameCodec
from harness.can.faults import KINDS, parse_fault
from harness.cli import main
from harness.sweep.results import ResultsWriter, read_journal, results_schema
from harness.sweep.spec import load_spec, parse_spec
from lkfmu.errors import LkfmuError
from lkfmu.scenario import resolve_scenario_path



def fuzz(examples: int):
    """Hypothesis settings of this module: derandomised, no deadline, `examples` at most."""
    return settings(derandomize=True, deadline=None, database=None, max_examples=examples,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

EXITS = {0, 1, 2, 130}
# letters a path may hold that shells, URIs or encodings treat apart
PATH_LETTERS = st.text(alphabet=st.sampled_from(list("ab+ %#&'=~@!,;é߀中")), min_size=1, max_size=12)


def _cli(argv, capsys) -> tuple[int, str]:
    """Exit code and stderr of `lkfmu argv` in this process (argparse's SystemExit counts as exit)."""
    try:
        code = main(argv)
    except SystemExit as exit_:
        code = exit_.code
    error = capsys.readouterr().err
    assert code in EXITS, (argv, code, error)
    assert "Traceback" not in error, (argv, error)
    if code in (1, 2):  # the reason, on one line (argparse prints its usage before it)
        assert error.strip() and re.match(r"^(lkfmu|usage)", error.strip().splitlines()[-1].split(":")[0] or "lkfmu")
        assert "error" in error.strip().splitlines()[-1] or code == 1, error
    return code, error


def _check_run_directory(directory) -> None:
    """A valid evaluation.json, and events.log's statements about rest held by the trace."""
    evaluation = json.loads((directory / "evaluation.json").read_text())  # strict JSON: no NaN
    json.dumps(evaluation, allow_nan=False)
    with open(directory / "timeseries.csv") as handle:
        rows = list(csv.DictReader(handle))
    events = (directory / "events.log").read_text()
    for time in re.findall(r"came to rest at t = ([0-9.]+) s", events):
        last = next(r for r in reversed(rows) if float(r["time"]) <= float(time) + 1e-3)
        assert float(last["vx"]) <= 0.3, (time, last["vx"])
    if "starts at rest" in events:
        assert float(rows[0]["vx"]) <= 0.0
    if "braked below" in events:
        assert any(float(r["beta"]) < 0 for r in rows)


@pytest.fixture(scope="module")
def short_scenario(tmp_path_factory):
    """straight_3 cut to 0.2 s: a scenario file to copy under awkward names."""
    text = resolve_scenario_path("straight_3").read_text()
    return re.sub(r"(?m)^t_end\s*=.*$", "t_end = 0.2", text)


@fuzz(40)
@given(argv=st.lists(st.one_of(st.sampled_from(["run", "simulate", "sweep", "scenarios", "plot", "view", "compare",
                                                "--stop-time", "--step", "--fault", "--out", "--can", "table4",
                                                "-1", "0", "nan", "inf", "1e400", "--resume", "--actuator",
                                                "drop:rate=2", "delay:delay=nan", "max_steering_rate=x"]),
                                st.text(max_size=8)), min_size=1, max_size=5))
def test_any_arguments_end_with_a_known_exit_and_a_one_line_reason(argv, tmp_path_factory, capsys, monkeypatch):
    """Arguments that would start a long run are cut to refusals: a run needs a scenario that
    exists, which these random words rarely name; where they do, --stop-time keeps it short."""
    monkeypatch.chdir(tmp_path_factory.mktemp("cwd"))
    if argv[0] in ("run", "simulate", "compare") and any(a in argv for a in ("table4", "")):
        argv = argv + ["--stop-time", "0.05"] if argv[0] == "run" else argv[:1] + ["no_such_scenario"]
    if argv[0] == "run":
        argv = argv + ["--fmu-dir", str(tmp_path_factory.getbasetemp() / "no fmus here"), "--can", "none"]
        if not any(a in argv for a in ("table4",)):
            argv = argv[:1] + ["no_such_scenario"] + argv[1:]
    if argv[0] == "sweep":
        argv = argv[:1] + ["no_such_spec.toml"] + argv[1:]
    _cli(argv, capsys)


@fuzz(6)
@given(folder=PATH_LETTERS, name=PATH_LETTERS, out=PATH_LETTERS)
def test_a_scenario_file_and_run_directory_under_any_name_run(folder, name, out, short_scenario, tmp_path_factory,
                                                               capsys):
    base = tmp_path_factory.mktemp("paths")
    path = base / folder / f"{name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(short_scenario)
    directory = base / f"out {out}"
    code, error = _cli(["simulate", str(path), "--out", str(directory), "--quiet"], capsys)
    assert code == 0, error
    _check_run_directory(directory)


SPEC_VALUES = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12),
                                     st.floats(allow_nan=True), st.text(max_size=6)),
                           lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner,
                                                                                         max_size=3), max_leaves=6)


@fuzz(60)
@given(design=st.sampled_from(["grid", "random", "latin", 3]), samples=st.one_of(st.none(), st.integers(-3, 10**9)),
       field=st.sampled_from(["initial.vx", "obstacles.1.epsilon", "vehicle.mu", "controller.weights.2", "nope.x",
                              "initial"]),
       values=st.one_of(SPEC_VALUES, st.fixed_dictionaries({"uniform": st.lists(st.floats(0, 2), max_size=3),
                                                           "samples": st.integers(-1, 10**9)}),
                        st.fixed_dictionaries({"start": st.floats(-1, 20), "stop": st.floats(-1, 20),
                                               "step": st.floats(-1, 5)})))
def test_a_sweep_spec_is_a_sweep_or_a_spec_error(design, samples, field, values):
    import tomli_w

    raw = {"name": "f", "scenario": "table4", "design": design, "vary": {field: values}}
    if samples is not None:
        raw["samples"] = samples
    try:
        text = tomli_w.dumps(raw)
    except (TypeError, ValueError):  # None and the like have no TOML form
        return
    try:
        sweep = parse_spec(text, "fuzz.toml")
    except LkfmuError as error:
        assert "\n" not in str(error) and str(error).startswith("fuzz.toml")
        return
    assert 1 <= len(sweep.cases) <= 100_000


@fuzz(20)
@given(data=st.binary(max_size=300))
def test_a_spec_file_of_any_bytes_is_a_sweep_or_a_one_line_error(data, tmp_path_factory):
    path = tmp_path_factory.mktemp("spec") / "spec.toml"
    path.write_bytes(data)
    try:
        load_spec(str(path))
    except LkfmuError as error:
        assert "\n" not in str(error)


@fuzz(40)
@given(cut=st.integers(0, 10**6), insert=st.binary(max_size=40), at=st.integers(0, 10**6))
def test_a_damaged_results_file_loses_no_whole_row_and_invents_none(cut, insert, at, tmp_path_factory):
    folder = tmp_path_factory.mktemp("journal")
    sweep = parse_spec('name = "s"\nscenario = "table4"\n[vary]\n"initial.vx" = [6.0, 8.0, 10.0, 12.0]\n', "s.toml")
    schema = results_schema(sweep)
    writer = ResultsWriter(folder, schema)
    for k, case in enumerate(sweep.cases):
        writer.add({"case_id": case.case_id, **case.values, "status": "completed" if k else "error",
                    "success": k % 2 == 0, "rms_deviation": 0.1 * k, "samples": k,
                    "error": None if k else "Boom, twice\nover lines"})
    writer.close()
    path = folder / "results.csv"
    content = path.read_bytes()
    written = read_journal(path, schema)
    damaged = content[:cut % (len(content) + 1)]
    position = at % (len(damaged) + 1)
    damaged = damaged[:position] + insert + damaged[position:]
    path.write_bytes(damaged)
    try:
        rows = read_journal(path, schema)
    except LkfmuError:  # the header itself is damaged: refused
        assert path.read_bytes() == damaged
        return
    assert path.read_bytes() == damaged  # read, never shortened
    def without_error(row):
        return {key: value for key, value in row.items() if key != "error"}

    for row in rows:  # every row read is a row that was written (an error text may be cut: the last cell)
        original = next(w for w in written if w["case_id"] == row["case_id"])
        assert without_error(row) == without_error(original)
        assert (original["error"] or "").startswith(row["error"] or "")
    whole_lines = damaged.split(b"\n")[:-1]
    for row, line in zip(written, content.split(b"\n")[1:]):
        if line and any(line == other for other in whole_lines):
            assert row in rows  # a row whose line survived whole is kept


@fuzz(60)
@given(kind=st.one_of(st.sampled_from(KINDS), st.text(max_size=5)),
       items=st.lists(st.tuples(st.sampled_from(["rate", "start", "end", "at", "delay", "seed", "message", "x"]),
                                st.one_of(st.sampled_from(["nan", "inf", "-1", "0", "0.5", "2", "1e308",
                                                           "VehicleMotion", "commands", "Nope"]),
                                          st.text(max_size=4))), max_size=4))
def test_a_fault_text_is_a_fault_or_a_one_line_error(kind, items):
    text = kind + (":" + ",".join(f"{k}={v}" for k, v in items) if items else "")
    try:
        fault = parse_fault(text, FrameCodec())
    except LkfmuError as error:
        assert "\n" not in str(error)
        return
    for key in ("rate", "start", "end", "at", "delay"):
        value = getattr(fault, key, None)
        assert value is None or math.isfinite(value) or (key == "end" and value == math.inf), (key, value)


@pytest.fixture(scope="module")
def fmu_dir(fmi2_fmus, tmp_path_factory):
    folder = tmp_path_factory.mktemp("fmus")
    for path in fmi2_fmus.values():
        shutil.copy(path, folder / path.name)
    return folder


FOREIGN = {  # name: build_vehicle_fmu's keywords, the exit codes the run may end with
    "extra_outputs": (dict(outputs=STATE + ("ax", "ay")), {0}),
    "missing_vy": (dict(outputs=tuple(n for n in STATE if n != "vy")), {2}),
    "renamed_delta": (dict(inputs=("steer", "beta")), {2}),
    "at_rest": (dict(vx=0.0), {0}),
    "backwards": (dict(vx=-2.0), {0}),
    "raises_in_do_step": (dict(raise_at=0.04), {1}),
}


@pytest.mark.parametrize("case", list(FOREIGN))
def test_a_foreign_vehicle_fmu_of_any_variable_set_ends_cleanly(case, fmu_dir, tmp_path, capsys):
    keywords, exits = FOREIGN[case]
    vehicle = build_vehicle_fmu(tmp_path / "foreign", "Foreign" + case.title().replace("_", ""), **keywords)
    out = tmp_path / "run"
    code, error = _cli(["run", "table4", "--fmu-dir", str(fmu_dir), "--vehicle-fmu", str(vehicle), "--out", str(out),
                        "--stop-time", "0.1", "--can", "none", "--quiet", "--no-recording"], capsys)
    assert code in exits, error
    if code == 2:
        assert not out.exists() and "lacks what the harness connects" in error
        return
    _check_run_directory(out)
    evaluation = json.loads((out / "evaluation.json").read_text())
    if case == "raises_in_do_step":
        assert evaluation["status"] == "fmu_error" and "the foreign model broke" in evaluation["message"]


@fuzz(4)
@given(faults=st.lists(st.sampled_from(["drop:rate=0.3,seed=1", "delay:message=VehicleMotion,delay=0.02",
                                        "corrupt:rate=0.2,seed=2", "replay:at=0.03", "spoof:at=0.05",
                                        "forge:at=0.04", "drop:message=commands,start=0.02,end=0.06"]),
                       min_size=1, max_size=3, unique=True), state_over_can=st.booleans())
def test_fault_combinations_end_with_a_run_and_true_words(faults, state_over_can, fmu_dir, tmp_path_factory, capsys):
    out = tmp_path_factory.mktemp("faults") / "run"
    argv = ["run", "table4_mpc", "--fmu-dir", str(fmu_dir), "--out", str(out), "--stop-time", "0.1", "--quiet",
            "--no-recording"] + [f"--fault={fault}" for fault in faults]
    code, error = _cli(argv + (["--state-over-can"] if state_over_can else []), capsys)
    assert code in (0, 1), error
    _check_run_directory(out)


SMALL_SPEC = 'name = "s"\nscenario = "straight_3"\n[vary]\n"initial.vx" = [2.0, 3.0]\n'


@pytest.mark.parametrize("argv, option, culprit", [
    (["build", "--out", "{file}"], "--out", "{file}"),
    (["build", "--out", "{file}/fmu"], "--out", "{file}"),
    (["run", "straight_3", "--fmu-dir", "{file}", "--out", "{tmp}/run"], "--fmu-dir", "{file}"),
    (["run", "straight_3", "--out", "{file}", "--fmu-dir", "{tmp}/fmu"], "--out", "{file}"),
    (["run", "straight_3", "--nodes", "--can", "socketcan:vcan9", "--out", "{file}/run"], "--out", "{file}"),
    (["simulate", "straight_3", "--out", "{file}"], "--out", "{file}"),
    (["ecu", "straight_3", "--can", "socketcan:vcan9", "--out", "{file}"], "--out", "{file}"),
    (["plant", "straight_3", "--can", "socketcan:vcan9", "--fmu-dir", "{file}"], "--fmu-dir", "{file}"),
    (["dbc", "--doc", "{tmp}"], "--doc", "{tmp}"),
    (["dbc", "--doc", "{file}/bus.md"], "--doc", "{file}"),
    (["compare", "straight_3", "--kinds", "paper", "--output", "{file}/table.txt"], "--output", "{file}"),
    (["compare", "straight_3", "--kinds", "paper", "--output", "{tmp}"], "--output", "{tmp}"),
    (["compare", "straight_3", "--kinds", "paper", "--plot", "{file}"], "--plot", "{file}"),
    (["compare", "straight_3", "--kinds", "paper", "--envelope", "--map", "{file}/map"], "--map", "{file}"),
    (["sweep", "{spec}", "--out", "{file}"], "--out", "{file}"),
])
def test_an_output_path_that_cannot_be_written_stops_the_command_before_its_work(argv, option, culprit, tmp_path,
                                                                                 capsys):
    """Each output option of each command: a plain file where a folder must be, or a folder where
    a file must be, raised FileExistsError, IsADirectoryError or FileNotFoundError (compare's after
    all its runs); now one line naming the option and the path, and nothing written."""
    file = tmp_path / "afile"
    file.write_text("")
    spec = tmp_path / "s.toml"
    spec.write_text(SMALL_SPEC)
    names = {"file": file, "tmp": tmp_path, "spec": spec}
    code, error = _cli([a.format(**names) for a in argv], capsys)
    assert code == 2 and len(error.strip().splitlines()) == 1, error
    assert f"{option} " in error and str(culprit).format(**names) in error, error
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "s.toml"]  # no run, no FMU built


def test_a_table_written_to_a_new_folder_is_written(tmp_path, capsys):
    """--output in a folder not made yet raised FileNotFoundError after the runs: the table was lost."""
    out = tmp_path / "new" / "table.csv"
    code, error = _cli(["compare", "straight_3", "--kinds", "paper", "--csv", "--output", str(out), "--quiet"],
                       capsys)
    assert code == 0, error
    assert out.read_text().startswith("scenario,condition,kind") and "straight_3" in out.read_text()


def test_a_scenario_that_is_not_there_stops_compare_before_any_run(tmp_path, capsys):
    """`compare table4 straight_3 nonexist` ran both before it was refused."""
    plots = tmp_path / "plots"
    code, error = _cli(["compare", "table4", "straight_3", "nonexist", "--plot", str(plots), "--quiet"], capsys)
    assert code == 2 and "'nonexist'" in error and not plots.exists(), error


def test_the_system_files_scenario_is_checked_before_the_build(tmp_path, capsys):
    out = tmp_path / "fmu"
    code, error = _cli(["build", "--out", str(out), "--scenario", "nonexist"], capsys)
    assert code == 2 and "'nonexist'" in error and not out.exists(), error


@pytest.mark.parametrize("options, words", [
    (["--can", "none", "--actuator", "max_steering_rate=0.001"], "--actuator would need a bus (not --can none)"),
    (["--can", "none", "--fault", "drop", "--realtime"], "--fault and --realtime would need a bus"),
    (["--time-scale", "2"], "--time-scale can pace only the nodes of --nodes"),
    (["--nodes", "--can", "socketcan:vcan9", "--plot"], "--plot cannot reach the nodes of --nodes"),
    (["--nodes", "--can", "socketcan:vcan9", "--vehicle-map", "steering_angle=delta"], "--vehicle-map cannot reach"),
    (["--fault", "drop:start=0.5,end=0.2"], "end must be after start"),
])
def test_an_option_the_run_would_ignore_is_refused_before_it(options, words, tmp_path, capsys):
    """--actuator with --can none and --time-scale without --nodes were silently ignored; a fault
    whose window ends before it starts was accepted and never fired."""
    argv = ["run", "straight_3", "--fmu-dir", str(tmp_path / "fmu"), "--out", str(tmp_path / "run"), *options]
    code, error = _cli(argv, capsys)
    assert code == 2 and words in error, error
    assert not list(tmp_path.iterdir())  # before the FMUs and the run directory


@pytest.mark.parametrize("text, message", [
    ("drop:foo=1", "fault 'drop:foo=1': unknown key 'foo' (rate, start, end, at, message, delay, seed)"),
    ("drop:seed=abc", "fault 'drop:seed=abc': seed must be an integer, got 'abc'"),
    ("drop:rate=x", "fault 'drop:rate=x': rate must be a number, got 'x'"),
    ("drop:start=0.5,end=0.2", "fault 'drop:start=0.5,end=0.2': end must be after start (the window [start, end]), "
                               "got start 0.5, end 0.2: it would never fire"),
    ("drop:end=0", "end must be after start"),
    ("spoof:at=2,end=1", "fault 'spoof:at=2,end=1': at must be at or before end, got at 2, end 1"),
])
def test_a_bad_fault_is_told_once_in_plain_words(text, message):
    """An unknown key read "foo must be fault 'drop:foo=1': unknown key ...", a bad seed "seed must
    be invalid literal for int() ..."."""
    with pytest.raises(LkfmuError) as raised:
        parse_fault(text, FrameCodec())
    assert message in str(raised.value) and str(raised.value).count("fault '") == 1


def test_a_folder_in_the_place_of_a_frame_log_is_an_error_naming_it(tmp_path):
    """A folder named frames.log or frames.asc in the run directory raised IsADirectoryError (and
    left frames.log open); the run's other files say so in one line, this does the same."""
    from harness.can.network import FrameLog
    from harness.rundir import RunFilesError

    for name in ("frames.log", "frames.asc"):
        folder = tmp_path / name.replace(".", "_")
        (folder / name).mkdir(parents=True)
        with pytest.raises(RunFilesError, match=f"{folder / name}: cannot write the run's files: Is a directory"):
            FrameLog(folder, "can0")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A whole run directory of straight_3 (no recording) to damage copies of."""
    out = tmp_path_factory.mktemp("plot") / "run"
    assert main(["simulate", "straight_3", "--out", str(out), "--quiet", "--no-recording"]) == 0
    return out


def _damaged(run_dir, tmp_path, name, change):
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    path = copy / name
    change(path)
    return copy


@pytest.mark.parametrize("name, change, words", [
    ("timeseries.csv", lambda p: p.write_text(p.read_text() + "garbage,line\n"), "timeseries.csv: line 3003: not a row"),
    ("timeseries.csv", lambda p: p.write_text(p.read_text() + "garbage"), "timeseries.csv: line 3003: not a row"),
    ("samples.csv", lambda p: p.write_bytes(p.read_bytes() + b"\xff\x00 bytes\n"), "samples.csv: line 77: not a row"),
    ("timeseries.csv", lambda p: p.write_text(p.read_text().replace("\n0.0,", "\nzero,", 1)),
     "timeseries.csv: line 2: time is not a number: 'zero'"),
    ("timeseries.csv", lambda p: p.write_text(p.read_text()[:40]), "timeseries.csv: no rows"),
    ("geometry.json", lambda p: p.write_text(p.read_text()[:100]), "geometry.json: not valid JSON"),
    ("geometry.json", lambda p: p.write_text("[1, 2]"), "geometry.json: not a run's geometry (no centre,"),
    ("path.png", lambda p: p.mkdir(), "path.png: cannot write the figure (Is a directory)"),
])
def test_plot_of_a_damaged_run_is_a_one_line_error_naming_the_file_and_line(run_dir, tmp_path, capsys, name, change,
                                                                            words):
    """A garbage line raised TypeError from float(None), a torn geometry.json JSONDecodeError."""
    code, error = _cli(["plot", str(_damaged(run_dir, tmp_path, name, change))], capsys)
    assert code == 2 and len(error.strip().splitlines()) == 1 and words in error, error


@pytest.mark.parametrize("name, rows", [("timeseries.csv", 3000), ("samples.csv", 74)])
def test_plot_of_a_run_killed_mid_write_leaves_its_cut_last_line_out_and_says_so(run_dir, tmp_path, capsys, name,
                                                                                 rows):
    """A killed run's last line may be cut mid-number (harness/rundir.py): its reader wants the
    run up to there, so the whole rows are plotted and the cut line is named on standard error."""
    copy = _damaged(run_dir, tmp_path, name, lambda p: p.write_bytes(p.read_bytes()[:-12]))
    code, error = _cli(["plot", str(copy)], capsys)
    assert code == 0, error
    assert f"{name}: line {rows + 2}, the last, is cut" in error and f"{rows} rows plotted" in error
    assert (copy / "path.png").stat().st_size > 0 and (copy / "sample_length.png").stat().st_size > 0
