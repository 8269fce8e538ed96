"""The shipped controller sets and scenarios, run briefly: what the sweep workers preload and what the
shipped compiled-loop cache must hold (:mod:`rigsim.engine.kernel_cache`)."""

from __future__ import annotations

from rigsim.simulation.registry import switchable
from rigsim.simulation.scenario import load_scenario, shipped_scenarios
from rigsim.simulation.simulator import Simulator


def load_kernels() -> None:
    """Load (after a change: compile) the compiled loops of the shipped controller sets now, by 1 ms
    runs: the sweep workers' forkserver calls it, so that every worker starts with them in memory. The
    sets: none, then the registered controllers switched on one more at a time, in loop order (the PI,
    then the PI with the GRNN)."""
    on = [f"controllers.{n}.enabled=true" for n in switchable()]
    for k in range(len(on) + 1):
        Simulator(load_scenario("uncompensated", ["duration_s=0.001", *on[:k]])).run()


def run_shipped_loops(every_scenario: bool = True) -> None:
    """Run the shipped controller sets (:func:`load_kernels`), then, with ``every_scenario``, one
    millisecond of every stage of every shipped scenario: what the cache must hold (the build) and what a
    fresh install must run without compiling (its test)."""
    load_kernels()
    for name in shipped_scenarios() if every_scenario else []:
        sc = load_scenario(name)
        for stage in [sc.stage_scenario(i) for i in range(len(sc.stages))] if sc.stages else [sc]:
            Simulator(stage.model_copy(update={"duration_s": 0.001})).run()
