"""The project's DBC files (`lkfmu.dbc`), installed with the package."""

from pathlib import Path

LKFMU_DBC = Path(__file__).with_name("lkfmu.dbc")
