"""Staged scenarios: one scenario run as a sequence of stages, each the base with its own overrides.

Used for learning campaigns: learn, then play the trained network back frozen, then compare with the
feedback alone (``learning_trajectory``); or re-adapt the network over a series of clearances
(``artificial_backlash``). A stage's GRNN starts from the previous stage's final weights unless the
stage says ``weights = "scenario"``.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from rigsim.base.errors import DivergenceError
from rigsim.simulation.scenario import Scenario
from rigsim.simulation.simulator import RunResult, Simulator


def run_stages(scenario: Scenario,
               progress: Callable[[int, str, float, float], None] | None = None,
               sinks_for: Callable[[int, str, Simulator], list] | None = None,
               on_stage: Callable[[str, RunResult], None] | None = None) -> list[tuple[str, RunResult]]:
    """Run every stage in order; ``progress(stage_index, name, sim_time_s, wall_time_s)``;
    ``sinks_for(stage_index, name, simulator)`` gives each stage's sinks (its MCAP log, a Rerun stream);
    ``on_stage(name, result)`` is called as each stage ends (the diverged one too), before the next starts."""
    results: list[tuple[str, RunResult]] = []
    weights: np.ndarray | None = None
    for i, st in enumerate(scenario.stages):
        sc = scenario.stage_scenario(i)
        init = weights if (st.weights == "previous" and sc.controllers.grnn.enabled) else None
        cb = (lambda t, w, i=i, n=st.name: progress(i, n, t, w)) if progress is not None else None
        sim = Simulator(sc, initial_weights_m=init)
        try:
            r = sim.run(cb, sinks=sinks_for(i, st.name, sim) if sinks_for is not None else None)
        except DivergenceError as exc:  # the later stages do not run; what ran (this stage to the divergence) is kept
            if getattr(exc, "result", None) is not None:
                results.append((st.name, exc.result))
                if on_stage is not None:
                    on_stage(st.name, exc.result)
            exc.stage_results, exc.stage = results, st.name
            raise
        if "grnn/final_weights_m" in r.arrays:
            weights = r.arrays["grnn/final_weights_m"].copy()
        results.append((st.name, r))
        if on_stage is not None:
            on_stage(st.name, r)
        if r.status == "interrupted":  # the user stopped the run, not a stage: the later stages do not run
            break
    return results


def stage_metrics(results: list[tuple[str, RunResult]]) -> dict:
    statuses = [r.status for _, r in results]
    status = ("interrupted" if "interrupted" in statuses else "diverged" if "diverged" in statuses
              else "completed" if all(s == "completed" for s in statuses) else "failed")
    return {"stages": {name: r.metrics for name, r in results}, "status": status}
