"""One point of a sweep, run in a worker: the resolved scenario in, its metrics out."""

from __future__ import annotations

import time

import numpy as np

from rigsim.simulation.scenario import scenario_from_dict
from rigsim.base.errors import DivergenceError, RigsimError


def run_point(scenario: dict) -> dict:
    """Run one resolved scenario headless; never raises for a simulation failure (it is a result)."""
    from rigsim.simulation.simulator import run  # MuJoCo, numba, scipy: loaded only where needed

    t0 = time.perf_counter()
    try:
        result = run(scenario_from_dict(scenario, source=scenario.get("name", "point")))
        return {"status": result.status, "error": "", "metrics": _jsonable(result.metrics),
                "wall_time_s": time.perf_counter() - t0}
    except DivergenceError as exc:
        return {"status": "diverged", "error": str(exc), "metrics": {}, "wall_time_s": time.perf_counter() - t0}
    except RigsimError as exc:
        return {"status": "failed", "error": str(exc), "metrics": {}, "wall_time_s": time.perf_counter() - t0}
    except Exception as exc:  # a bug in a point is recorded, the sweep goes on
        return {"status": "failed", "error": f"{type(exc).__name__}: {exc}", "metrics": {},
                "wall_time_s": time.perf_counter() - t0}


def _jsonable(m: dict) -> dict:
    out = {}
    for k, v in m.items():
        if isinstance(v, (np.floating, np.integer)):
            v = v.item()
        out[k] = v
    return out
