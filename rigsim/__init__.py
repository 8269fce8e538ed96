"""rigsim: simulator of a flight-control actuator test rig, two EMAs on one aileron in active/active mode.

Library entry points (the CLI, the tests and the sweeps call these):

- :func:`load_scenario` / :func:`scenario_from_dict`: a validated :class:`Scenario`;
- :func:`run`: simulate it, returns a :class:`RunResult` (signals, metrics);
- :func:`load_rig`: the default rig parameter set with overrides.
"""

from pathlib import Path as _Path

# A source tree on PYTHONPATH (not installed): the repository's top-level controllers/, models/ and
# scenarios/ are rigsim's subpackages rigsim.controllers, rigsim.models, rigsim.scenarios, as an install
# makes them (pyproject.toml, package-dir).
_TREE = _Path(__file__).resolve().parent.parent
if not (_Path(__file__).resolve().parent / "controllers").exists() and (_TREE / "controllers" / "__init__.py").exists():
    __path__.append(str(_TREE))

from .errors import DivergenceError, RigsimError, ScenarioError  # noqa: E402
from .params import RigParameters, load_rig  # noqa: E402
from .scenario import Scenario, load_scenario, scenario_from_dict  # noqa: E402

__version__ = "0.1.0"


def __getattr__(name: str):
    # the simulator (with numba, MuJoCo and the compiled loop) loads on first use: the CLI starts
    # without it, and the controllers import rigsim's parameter and scenario modules cheaply
    if name in ("RunResult", "Simulator", "run"):
        from . import sim

        return getattr(sim, name)
    raise AttributeError(f"module 'rigsim' has no attribute {name!r}")

__all__ = ["DivergenceError", "RigsimError", "ScenarioError", "RigParameters", "load_rig", "Scenario",
           "load_scenario", "scenario_from_dict", "RunResult", "Simulator", "run", "__version__"]
