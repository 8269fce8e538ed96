"""Injected faults for the sweep tests (the workers import this module by name): a point function that
makes the worker running a given point die, as a crash or an out-of-memory kill would."""

import os
from pathlib import Path

from rigsim.apps.sweep import run_point


def dying_point(target: str, marker: str, scenario: dict) -> dict:
    """Die (os._exit) on point ``target``: every time, or only while the file ``marker`` does not
    exist (then create it: the retry succeeds). Use as ``functools.partial(dying_point, target, marker)``."""
    if scenario.get("name") == target and not (marker and Path(marker).exists()):
        if marker:
            Path(marker).write_text("killed once\n")
        os._exit(9)
    return run_point(scenario)
