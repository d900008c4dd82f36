"""Property-based fuzzing of what a user hands lkfmu (issue 9): scenario files (TOML text and
bytes mutated: types, magnitudes, encodings, nesting, names, sizes), track CSV files, and the
FMU models' parameters and inputs as an FMI host can set them.

Properties: no exception but lkfmu's own errors (no traceback), each error short and naming the
file (and for values, the field or variable), and every example within a deadline (no hang:
what validates also builds its road). The budget is fixed (derandomized, a fixed number of
examples), so CI runs the same cases every time.
"""

import json
import math
import re
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from lkfmu.errors import LkfmuError, ScenarioError
from lkfmu.fmu.controller import ControllerModel
from lkfmu.fmu.vehicle import VehicleModel
from lkfmu.scenario import SHIPPED_DIR, load_scenario, shipped_scenarios
from test_scenario import MINIMAL

MAX_MESSAGE = 300
BUDGET = settings(derandomize=True, deadline=20_000, database=None,  # ms: a hang, not a slow case
                  suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                         HealthCheck.data_too_large])
SHIPPED = [path.read_text() for path in shipped_scenarios().values()]
KEYS = ["name", "x0", "xe", "epsilon", "vx", "m", "mu", "n_divisions", "t_end", "step", "track",
        "length", "weights", "obstacles", "box", "predict_step", "dt_min_fraction", "kind"]
FIELD = re.compile(r"(^|: )\[?[a-z_][a-z_0-9]*(\[\d+\])?(\.[a-z_0-9]+(\[\d+\])?)*\]?:? ")
outcomes = Counter()  # reported at the end of each test (pytest -s shows them)


def _literals():
    """TOML values as text: numbers of every magnitude, strings, dates, lists, nesting."""
    floats = st.floats(allow_nan=True, allow_infinity=True).map(
        lambda v: "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v)))
    return st.one_of(
        st.integers(-2**70, 2**70).map(str),
        st.integers(0, 500).map(lambda k: "1" + "0" * k),
        floats,
        st.sampled_from(["1e400", "-1e400", "1e-300", "0", "-0.0", "true", "1979-05-27", "07:32:00",
                         "0x7fffffffffffffff", '""', '"../../x"', '"/etc/passwd"', '"a\\u0000b"',
                         '"paper"', '"track"', '"smooth"', '"lbfgsb"']),
        st.text(max_size=400).map(json.dumps),
        st.sampled_from([0, 1, 4, 65, 100_000]).map(lambda n: "[" + ", ".join(["1.5"] * n) + "]"),
        st.sampled_from([1, 2, 50, 5000]).map(lambda n: "[" * n + "]" * n),
        st.sampled_from([1, 3, 3000]).map(lambda n: "{a = " * n + "1" + "}" * n),
    )


@st.composite
def _mutated_file(draw) -> bytes:
    lines = draw(st.sampled_from(SHIPPED + [MINIMAL])).splitlines()
    for _ in range(draw(st.integers(1, 2))):
        kind = draw(st.sampled_from(["value", "delete", "insert", "duplicate", "nest"]))
        at = draw(st.integers(0, len(lines) - 1))
        if kind == "value":
            values = [i for i, line in enumerate(lines) if re.match(r"\s*[a-z_0-9]+\s*=", line)]
            i = draw(st.sampled_from(values))
            lines[i] = lines[i].split("=")[0] + "= " + draw(_literals())
        elif kind == "delete":
            del lines[at]
        elif kind == "insert":
            lines.insert(at, f"{draw(st.sampled_from(KEYS))} = {draw(_literals())}")
        elif kind == "duplicate":
            lines.insert(at, lines[draw(st.integers(0, len(lines) - 1))])
        else:
            lines.insert(at, f"[{'.'.join(['t'] * draw(st.sampled_from([1, 2, 2000])))}]")
    data = "\n".join(lines).encode()
    edit = draw(st.sampled_from(["none"] * 5 + ["bytes", "truncate", "latin-1", "utf-16"]))
    if edit == "bytes":
        at = draw(st.integers(0, len(data)))
        data = data[:at] + draw(st.binary(min_size=1, max_size=8)) + data[at:]
    elif edit == "truncate":
        data = data[:draw(st.integers(0, len(data)))]
    elif edit == "latin-1":
        data = data.replace(b'name = "', 'name = "é'.encode("latin-1"))
    elif edit == "utf-16":
        data = data.decode().encode("utf-16")
    return data


def _check_error(message: str, path: Path) -> None:
    assert len(message) < MAX_MESSAGE, message
    assert "\n" not in message, message
    assert message.startswith(str(path)), message
    rest = message[len(str(path)):]
    if not any(word in rest for word in ("not valid TOML", "UTF-8", "nested too deeply", "larger than")):
        assert FIELD.search(rest), f"no field named: {message}"


def _load(path: Path, record: str) -> None:
    """Load, and where it validates, build what a run builds first: the road and its samples."""
    try:
        scenario = load_scenario(path)
    except ScenarioError as error:
        outcomes[f"{record}: clean error"] += 1
        message = str(error)
        track = message.split(": ")[0] if message.endswith(f"(road.track of {path})") else None
        _check_error(message, Path(track) if track else path)
        return
    scenario.road.ideal_line.sample(0.25)
    scenario.road.lane_edges(0.25)
    outcomes[f"{record}: valid"] += 1


@settings(BUDGET, max_examples=200)
@given(data=_mutated_file())
def test_mutated_scenario_files_validate_or_fail_cleanly(tmp_path, data):
    if not (tmp_path / "tracks").exists():  # the shipped tracks, where the shipped files find them
        (tmp_path / "tracks").symlink_to(SHIPPED_DIR / "tracks")
    path = tmp_path / "s.toml"
    path.write_bytes(data)
    _load(path, "toml")


@st.composite
def _track(draw) -> bytes:
    number = st.one_of(st.floats(-1e6, 1e6), st.floats(allow_nan=True, allow_infinity=True),
                       st.integers(-10**30, 10**30))
    rows = draw(st.lists(st.tuples(number, number), max_size=60))
    text = "X,Y\n" + "".join(f"{x},{y}\n" for x, y in rows)
    kind = draw(st.sampled_from(["rows", "rows", "road", "road", "text", "bytes", "utf-16", "long", "columns"]))
    if kind == "road":  # a plausible track, X rising: mostly valid
        ys = draw(st.lists(st.floats(-5, 5), min_size=2, max_size=40))
        text = "X,Y\n" + "".join(f"{10 * i},{y}\n" for i, y in enumerate(ys))
    elif kind == "text":
        text += draw(st.text(max_size=200))
    elif kind == "columns":
        text += ",".join(["1"] * draw(st.integers(0, 5))) + "\n"
    elif kind == "long":
        rows = draw(st.sampled_from([10, 1000, 100_001]))  # the last one above MAX_WAYPOINTS
        text += "".join(f"{i * 0.5},{math.sin(i)}\n" for i in range(rows))
    data = text.encode("utf-16" if kind == "utf-16" else "utf-8")
    if kind == "bytes":
        at = draw(st.integers(0, len(data)))
        data = data[:at] + draw(st.binary(min_size=1, max_size=16)) + data[at:]
    return data


@settings(BUDGET, max_examples=100)
@given(data=_track())
def test_mutated_track_files_are_blamed_on_the_track(tmp_path, data):
    (tmp_path / "t.csv").write_bytes(data)
    path = tmp_path / "s.toml"
    path.write_text(MINIMAL.replace('type = "straight"', 'type = "track"\ntrack = "t.csv"'))
    try:
        load_scenario(path).road.ideal_line.sample(0.25)
        outcomes["track: valid"] += 1
    except ScenarioError as error:
        outcomes["track: clean error"] += 1
        message = str(error)
        assert len(message) < MAX_MESSAGE and message.startswith(str(tmp_path / "t.csv")), message


def _host_value(kind: str):
    """What an FMI host can pass for a variable of this type (C strings hold no NUL)."""
    return {"Real": st.floats(allow_nan=True, allow_infinity=True),
            "Integer": st.integers(-2**31, 2**31 - 1),
            "Boolean": st.booleans(),
            "String": st.text(st.characters(blacklist_characters="\0"), max_size=300)}[kind]


@st.composite
def _fmu_session(draw):
    model_class = draw(st.sampled_from([ControllerModel, VehicleModel]))
    probe = model_class(lambda message, level: None)
    variables = {v.name: v for v in probe.variables()}
    parameters = [n for n, v in variables.items() if v.causality == "parameter"]
    inputs = [n for n, v in variables.items() if v.causality == "input"]
    chosen = draw(st.lists(st.sampled_from(parameters), max_size=4, unique=True))
    settings_ = [(name, draw(_host_value(variables[name].kind))) for name in chosen]
    steps = draw(st.lists(st.tuples(st.floats(1e-6, 0.05),
                                    st.dictionaries(st.sampled_from(inputs),
                                                    st.floats(allow_nan=True, allow_infinity=True),
                                                    max_size=3)), max_size=4))
    return model_class, settings_, steps


@settings(BUDGET, max_examples=100)
@given(session=_fmu_session())
@example(session=(ControllerModel, [], [(0.03125, {"vx": 9.279435693112295e-265})]))  # found by the fuzz
@example(session=(ControllerModel, [("controller.kind", "mpc")], [(0.02, {"vx": 5e-324})]))
@example(session=(ControllerModel, [("obstacle[1].epsilon", 2.2250738585072014e-308)], []))  # a 1e-308 m box
def test_fmu_parameters_and_inputs_never_raise_but_lkfmu_errors(session):
    """As a host would: set parameters (each refused with an error naming it, or kept), leave
    initialisation (a combination that does not validate is an error), then step with any
    inputs: doStep returns True or False (fmi2Discard), every output stays readable."""
    model_class, parameter_values, steps = session
    outcomes["fmu: sessions"] += 1
    logged = []
    model = model_class(lambda message, level: logged.append(message))
    variables = {v.name: v for v in model.variables()}
    for name, value in parameter_values:
        try:
            variables[name].setter(value)
        except LkfmuError as error:
            outcomes["fmu: parameter refused"] += 1
            assert name in str(error) and len(str(error)) < MAX_MESSAGE, str(error)
    try:
        model.exit_initialization_mode()
    except LkfmuError as error:
        outcomes["fmu: initialisation refused"] += 1
        assert len(str(error)) < MAX_MESSAGE and "parameters" in str(error), str(error)
        return
    t = 0.0
    for step, values in steps:
        for name, value in values.items():
            variables[name].setter(value)
        ok = model.do_step(t, step)
        assert ok in (True, False)
        outcomes["fmu: step ok" if ok else "fmu: step discarded"] += 1
        for variable in variables.values():
            if variable.causality == "output":
                variable.getter()
        t += step
    assert all(len(message) < 2 * MAX_MESSAGE for message in logged), logged


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    print("\nfuzz outcomes:", dict(sorted(outcomes.items())), "total", sum(outcomes.values()))
