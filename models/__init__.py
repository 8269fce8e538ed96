"""Data of rigsim, installed as rigsim.models (read through importlib.resources)."""
