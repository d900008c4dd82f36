"""`lkfmu compare`: both controller kinds on one scenario, the table against the runs' own files."""

import json

import numpy as np
import pytest

from csvfiles import read_rows
from harness.cli import main
from lkfmu.scenario import resolve_scenario_path

from test_recording import stored_evaluation


def _columns(path):
    rows = read_rows(path)
    return {key: np.array([float(row[key]) for row in rows]) for key in ("time", "lateral_deviation",
                                                                          "obstacle_clearance", "lane_clearance")}


def test_compare_runs_both_kinds_and_its_table_matches_the_run_files(tmp_path, capsys):
    out, plots = tmp_path / "table.csv", tmp_path / "plots"
    assert main(["compare", "table4", "--kinds", "paper,mpc", "--csv", "--output", str(out),
                 "--plot", str(plots), "--quiet"]) == 0
    rows = read_rows(out)
    assert [(r["scenario"], r["kind"]) for r in rows] == [("table4", "paper"), ("table4", "mpc")]
    for row in rows:
        steps = _columns(plots / f"table4-{row['kind']}" / "timeseries.csv")
        d, t = steps["lateral_deviation"], steps["time"]
        rms = np.sqrt(np.sum(0.5 * (d[1:] ** 2 + d[:-1] ** 2) * np.diff(t)) / (t[-1] - t[0]))
        assert float(row["rms_deviation"]) == pytest.approx(rms, rel=1e-9)
        assert float(row["box_clearance"]) == pytest.approx(steps["obstacle_clearance"].min(), abs=1e-9)
        assert float(row["lane_exceedance"]) == pytest.approx(max(0.0, -steps["lane_clearance"].min()), abs=1e-9)
        # table4 starts with the footprint 0.095 m beyond the lane: reported, not failed, where it only shrinks
        beyond = np.maximum(0.0, -steps["lane_clearance"])
        shrinking = np.all(np.diff(beyond) <= 1e-9) and beyond[-1] < beyond[0]
        assert ("lane" in row["failed"].split(",")) is not shrinking and row["paper_table"] == "Success"
        # one recording per kind, with the layout of every run's and the kind's evaluation
        word = "Success" if row["verdict"] == "pass" else "Failure"
        assert stored_evaluation(plots / f"table4-{row['kind']}" / "run.rrd").startswith(
            f"# Verdict: {word}\n**table4** ({row['kind']})")
    assert rows[0]["verdict"] == "pass"  # the paper's controller on its own start state
    for name in ("table4_path.png", "table4_commands.png"):
        assert (plots / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_compare_prints_json_and_rejects_an_unknown_kind(tmp_path, capsys):
    assert main(["compare", "straight_3", "--kinds", "paper", "--json", "--quiet"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 1 and rows[0]["kind"] == "paper" and rows[0]["verdict"] == "pass"
    assert main(["compare", "straight_3", "--kinds", "paper,pid"]) == 2
    assert "unknown kind 'pid'" in capsys.readouterr().err


def _straight_3_with_gates(tmp_path, gates: str):
    text = resolve_scenario_path("straight_3").read_text()
    path = tmp_path / "gated.toml"
    path.write_text(text[:text.index("[evaluation]")] + f'[evaluation]\ncriterion = "iso3888"\ngates = {gates}\n')
    return path


def test_compare_fails_a_gate_never_reached_and_refuses_no_gates(tmp_path, capsys):
    """straight_3 (3 m/s for 3 s from X = 0.01 m) never reaches a gate at 500 m: the row fails on
    the gates, with no margin (no gate entered); `gates = []` is refused before any run."""
    far = _straight_3_with_gates(tmp_path, "[[500.0, 510.0, 0.0, 3.0]]")
    assert main(["compare", str(far), "--kinds", "paper", "--json", "--quiet"]) == 0
    [row] = json.loads(capsys.readouterr().out)
    assert (row["verdict"], row["failed"], row["gate_margin"]) == ("FAIL", "gates", None)
    assert main(["compare", str(_straight_3_with_gates(tmp_path, "[]")), "--kinds", "paper", "--quiet"]) == 2
    error = capsys.readouterr().err
    assert "evaluation.gates: needs at least one gate" in error and len(error.strip().splitlines()) == 1
