"""The FMI 2.0 co-simulation FMUs: the controller and the vehicle as FMU models.

`model.py` holds what both share (parameters from the scenario schema, variables, state
save/restore); `controller.py` and `vehicle.py` the two models; `build.py` packages them with
pythonfmu. The names of the variables follow the scenario file (`controller.vmax`,
`road.k`, ...), so a scenario file and an FMU parameter set read the same.
"""
