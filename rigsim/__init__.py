"""rigsim: simulator of a flight-control actuator test rig, two EMAs on one aileron in active/active mode.

Library entry points (the CLI, the tests and the sweeps call these):

- :func:`load_scenario` / :func:`scenario_from_dict`: a validated :class:`Scenario`;
- :func:`run`: simulate it, returns a :class:`RunResult` (signals, metrics);
- :func:`load_rig`: the default rig parameter set with overrides.
"""

from rigsim.base.errors import DivergenceError, RigsimError, ScenarioError
from rigsim.model.params import RigParameters, load_rig
from rigsim.simulation.scenario import Scenario, load_scenario, scenario_from_dict

__version__ = "0.1.0"


def __getattr__(name: str):
    # the simulator (with numba, MuJoCo and the compiled loop) loads on first use: the CLI starts
    # without it, and the controllers import rigsim's parameter and scenario modules cheaply
    if name in ("RunResult", "Simulator", "run"):
        from rigsim.simulation import simulator as sim  # the library API, loaded on first use (import rigsim stays cheap)

        return getattr(sim, name)
    raise AttributeError(f"module 'rigsim' has no attribute {name!r}")

__all__ = ["DivergenceError", "RigsimError", "ScenarioError", "RigParameters", "load_rig", "Scenario",
           "load_scenario", "scenario_from_dict", "RunResult", "Simulator", "run", "__version__"]
