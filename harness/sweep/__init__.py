"""Scenario sweeps on Dask: SPECs (spec), running them (run), their results (results), maps (plot)."""
