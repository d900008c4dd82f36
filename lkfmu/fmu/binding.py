"""Declares an FMU model's variables to a pythonfmu slave, with the attributes fmpy validates.

pythonfmu's defaults fail `fmpy validate`: here every parameter is fixed with initial="exact",
every output has initial="exact" and a start value (so ModelStructure needs no
InitialUnknowns), Integer and Boolean signals are discrete, Real signals continuous.
"""

from pythonfmu import Boolean, DefaultExperiment, Fmi2Causality, Fmi2Initial, Fmi2Variability, Integer, Real, String
from pythonfmu.enums import Fmi2Status

from lkfmu import __version__
from lkfmu.fmu.model import ERROR, WARNING, FmuModel

_TYPES = {"Real": Real, "Integer": Integer, "Boolean": Boolean, "String": String}
_STATUS = {ERROR: Fmi2Status.error, WARNING: Fmi2Status.warning}


def bind(slave, model_class: type[FmuModel]) -> FmuModel:
    """Create the model for a pythonfmu slave and register all its variables on the slave."""
    model = model_class(lambda message, level: slave.log(message, _STATUS[level]), slave.resources)
    slave.modelName = model.model_name
    slave.description = model.description
    slave.author = "lkfmu"
    slave.version = __version__
    slave.license = "MIT"
    slave.default_experiment = DefaultExperiment(start_time=0.0, stop_time=model.scenario.t_end,
                                                 step_size=model.scenario.step)
    for variable in model.variables():
        causality = Fmi2Causality[variable.causality]
        initial = None if causality is Fmi2Causality.input else Fmi2Initial.exact
        slave.register_variable(_TYPES[variable.kind](
            variable.name, causality=causality, variability=Fmi2Variability[variable.variability],
            initial=initial, description=variable.description, getter=variable.getter,
            setter=variable.setter))
    return model
