"""The reproductions of issue 18, one named test each: paths, short runs, vehicles at rest,
messages, verdicts. Each failed before its fix."""

import pytest

from lkfmu.errors import ScenarioError, clip
from lkfmu.fmu.vehicle import VehicleModel
from lkfmu.scenario import shipped_scenarios


def _balanced(text: str) -> bool:
    depth = 0
    for char in text:
        depth += {"(": 1, ")": -1}.get(char, 0)
        if depth < 0:
            return False
    return depth == 0


def test_an_fmu_error_about_an_unknown_scenario_keeps_its_start_and_cuts_the_list():
    """18.8: `scenario=nosuch` logged the last 120 characters, an unbalanced tail of the list."""
    logged = []
    model = VehicleModel(lambda message, level: logged.append(message))
    setter = next(v.setter for v in model.variables() if v.name == "scenario")
    with pytest.raises(ScenarioError):
        setter("nosuch")
    message = logged[-1]
    assert message.startswith("VehicleDynamics: scenario: cannot load 'nosuch': no shipped scenario named 'nosuch'")
    assert _balanced(message) and len(message) < 300
    shipped = list(shipped_scenarios())
    assert shipped[0] in message  # the list's start, not its end
    assert message.endswith(", ...)") or shipped[-1] in message


@pytest.mark.parametrize("text", ["a (b, c, d [e, f, g], h, i)" * 20, "x" * 500, "short (a, b)"])
def test_clip_keeps_the_start_and_closes_what_it_opened(text):
    clipped = clip(text, 100)
    assert len(clipped) <= 110 and _balanced(clipped.replace("[", "(").replace("]", ")"))
    assert text.startswith(clipped.split("...")[0].rstrip(", ")) if "..." in clipped else clipped == text
