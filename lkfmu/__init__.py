"""lkfmu: the lane-keeping and collision-avoidance controller of Fahmy, Abd El Ghany and
Baumann, as a library, FMI co-simulation FMUs and a CAN-in-the-loop harness."""

__version__ = "0.1.0"
