"""Data of rigsim, installed as rigsim.scenarios (read through importlib.resources)."""
