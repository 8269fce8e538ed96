"""Data of rigsim, installed as rigsim.scenarios.sweeps (read through importlib.resources)."""
