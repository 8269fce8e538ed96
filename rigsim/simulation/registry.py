"""The controllers a scenario asks for, found the way a user's installed package provides its own.

Controller classes are registered under the entry-point group ``rigsim.controllers`` (rigsim's own in
its ``pyproject.toml``: ``feedback``, the force-fight PI, and ``grnn``, the GRNN feedforward). A
registered name that is also a table of the scenario's ``[controllers]`` with ``enabled = true`` builds
that class, in the order of the scenario schema's tables; then every ``[[controllers.custom]]`` entry in
the order given. A custom entry names a factory by an importable ``module:object``; it is called as
``factory(context, settings)`` with the :class:`~rigsim.simulation.controller.RigContext` and the
entry's ``settings`` table, and must return a :class:`~rigsim.simulation.controller.Controller`.

A registered class provides ``from_settings(context, settings)``, ``kernels`` (a compiled controller's)
and ``metrics`` (the names its analysis adds to ``metrics.json``).
"""

from __future__ import annotations

import importlib.metadata
from functools import lru_cache

from rigsim.base.errors import ScenarioError
from rigsim.base.plugins import CONTROLLER_GROUP, entry_point, entry_points
from rigsim.simulation.controller import Controller, RigContext, check_controller, load_object
from rigsim.simulation.scenario import ControllerSettings


@lru_cache(maxsize=None)
def registered() -> dict[str, importlib.metadata.EntryPoint]:
    """The registered controllers by name (nothing imported yet)."""
    return entry_points(CONTROLLER_GROUP)


@lru_cache(maxsize=None)
def controller_class(name: str) -> type:
    """The class registered as ``name`` (imported on first use)."""
    return entry_point(CONTROLLER_GROUP, name)


def switchable() -> list[str]:
    """The scenario's controller tables that a registered controller runs (``controllers.<name>.enabled``)."""
    return [n for n in ControllerSettings.model_fields if n in registered()]


def _enabled(scenario) -> list[tuple[type, object]]:
    """(class, settings) of the registered controllers the scenario enables, in loop order."""
    sc = scenario.controllers
    return [(controller_class(n), getattr(sc, n)) for n in switchable() if getattr(sc, n).enabled]


def switch_metrics() -> list[tuple[str, tuple[str, ...]]]:
    """(``controllers.<name>.enabled``, the metric names that controller adds) for every switchable one."""
    return [(f"controllers.{n}.enabled", tuple(controller_class(n).metrics)) for n in switchable()]


def memory_estimates(scenario, n_ema: int) -> dict[str, float]:
    """What the scenario's registered controllers will hold over its run, by part [bytes]."""
    out = {}
    for cls, settings in _enabled(scenario):
        out.update(cls.memory_estimate_bytes(settings, scenario, n_ema))
    return out


def scenario_kernels(scenario) -> tuple | None:
    """The controllers' kernels the scenario's loop compiles, without building the controllers (for the
    compile notice); None with user controllers (unknown before they are built)."""
    if scenario.controllers.custom:
        return None
    return tuple(tuple(cls.kernels) for cls, _ in _enabled(scenario))


def scenario_controllers(ctx: RigContext) -> list[Controller]:
    """The scenario's controllers, built, in loop order."""
    sc = ctx.scenario.controllers
    out: list[Controller] = [cls.from_settings(ctx, settings) for cls, settings in _enabled(ctx.scenario)]
    for k, entry in enumerate(sc.custom):
        where = f"controllers.custom[{k}].object"
        factory = load_object(entry.object, where)
        if not callable(factory):
            raise ScenarioError(f"{where}: {entry.object} is not callable")
        out.append(check_controller(factory(ctx, dict(entry.settings)), where))
    return out
