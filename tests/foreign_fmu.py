"""Tiny foreign vehicle FMUs (pythonfmu), built in the tests: a kinematic point that drives
straight at its start speed and integrates its own inputs, with its variable set chosen by the
test (names missing, renamed or extra, a start at rest, an exception in doStep)."""

import textwrap
from pathlib import Path

STATE = ("X", "Y", "psi", "vx", "vy", "r")

TEMPLATE = '''
import math

from pythonfmu import Fmi2Causality, Fmi2Slave, Real


class {name}(Fmi2Slave):
    author = "lkfmu tests"
    description = "a foreign vehicle FMU for the tests"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.delta = 0.0
        self.beta = 0.0
        self.X, self.Y, self.psi, self.vx, self.vy, self.r = -5.0, 0.0, 0.0, {vx}, 0.0, 0.0
        self.extra = 0.0
        self.time = 0.0
        for name in {inputs!r} + {outputs!r}:  # a renamed or extra variable starts at 0
            if not hasattr(self, name):
                setattr(self, name, 0.0)
        for name in {inputs!r}:
            self.register_variable(Real(name, causality=Fmi2Causality.input))
        for name in {outputs!r}:
            self.register_variable(Real(name, causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        if current_time >= {raise_at}:
            raise RuntimeError("the foreign model broke at t = %.3f s" % current_time)
        self.X += self.vx * step_size
        self.time = current_time + step_size
        return True
'''


def build_vehicle_fmu(directory: Path, name: str = "ForeignVehicle", vx: float = 10.0, inputs=("delta", "beta"),
                      outputs=STATE, raise_at: float | None = None) -> Path:
    """Build a foreign vehicle FMU into `directory`; its path."""
    from pythonfmu import FmuBuilder

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    script = directory / f"{name}.py"
    script.write_text(textwrap.dedent(TEMPLATE.format(name=name, vx=float(vx), inputs=tuple(inputs),
                                                      outputs=tuple(outputs),
                                                      raise_at="math.inf" if raise_at is None else repr(float(raise_at)))))
    return Path(FmuBuilder.build_FMU(script, dest=directory, needsExecutionTool=False))
