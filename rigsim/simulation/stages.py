"""Staged scenarios: one scenario run as a sequence of stages, each the base with its own overrides.

Used for learning campaigns: learn, then play the trained network back frozen, then compare with the
feedback alone (``learning_trajectory``); or re-adapt the network over a series of clearances
(``artificial_backlash``). A stage's controllers start from what the previous stages' controllers of
the same name handed over (:meth:`~rigsim.simulation.controller.Controller.handover`: the GRNN its
final weights) unless the stage says ``weights = "scenario"``: then from the scenario's own.
"""

from __future__ import annotations

from typing import Callable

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
    handover: dict = {}  # the latest a controller of each name handed over (a stage without it keeps it)
    for i, st in enumerate(scenario.stages):
        sc = scenario.stage_scenario(i)
        cb = (lambda t, w, i=i, n=st.name: progress(i, n, t, w)) if progress is not None else None
        sim = Simulator(sc, handover=handover if st.weights == "previous" else None)
        try:
            r = sim.run(cb, sinks=sinks_for(i, st.name, sim) if sinks_for is not None else None)
        except DivergenceError as exc:  # the later stages do not run; what ran (this stage to the divergence) is kept
            if getattr(exc, "result", None) is not None:
                results.append((st.name, exc.result))
                if on_stage is not None:
                    on_stage(st.name, exc.result)
            exc.stage_results, exc.stage = results, st.name
            raise
        handover.update(handed_over(r))
        results.append((st.name, r))
        if on_stage is not None:
            on_stage(st.name, r)
        if r.status == "interrupted":  # the user stopped the run, not a stage: the later stages do not run
            break
    return results


def handed_over(result: RunResult) -> dict:
    """What the run's controllers hand over to the next stage, by controller name."""
    return {c.name: h for c in result.controllers if (h := c.handover()) is not None}


def stage_metrics(results: list[tuple[str, RunResult]]) -> dict:
    statuses = [r.status for _, r in results]
    status = ("interrupted" if "interrupted" in statuses else "diverged" if "diverged" in statuses
              else "completed" if all(s == "completed" for s in statuses) else "failed")
    return {"stages": {name: r.metrics for name, r in results}, "status": status}
