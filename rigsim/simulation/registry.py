"""The controllers a scenario asks for, found the way a user's installed package provides its own.

An entry point ``<name>`` of the group ``rigsim.controllers`` names the model of the scenario table
``[controllers.<name>]``: a :class:`~rigsim.simulation.controller.SettingsTable` subclass, whose
``controller`` names the class it builds (``module:Class``). rigsim registers its own in its
``pyproject.toml``: ``feedback``, the force-fight PI, and ``grnn``, the GRNN feedforward. A scenario is
validated with the tables alone (the controller modules, and numba, load only to run). A table with
``enabled = true`` builds its class, ``from_settings(context, table)``. The registered controllers run
in the order of their names, then every ``[[controllers.custom]]`` entry in the order given. A custom
entry names a factory by an importable ``module:object``; it is called as ``factory(context,
settings)`` with the :class:`~rigsim.simulation.controller.RigContext` and the entry's ``settings``
table, and must return a :class:`~rigsim.simulation.controller.Controller`.

A registered class provides ``from_settings(context, settings)``, ``kernels`` (a compiled controller's)
and ``metrics`` (the names its analysis adds to ``metrics.json``).
"""

from __future__ import annotations

from dataclasses import replace

import importlib.metadata
from functools import lru_cache

from rigsim.base.errors import ScenarioError, UserCodeError
from rigsim.base.plugins import CONTROLLER_GROUP, entry_point, entry_points
from rigsim.simulation.controller import Controller, RigContext, SettingsTable, check_controller, load_object


@lru_cache(maxsize=None)
def registered() -> dict[str, importlib.metadata.EntryPoint]:
    """The registered controllers by name (nothing imported yet)."""
    return entry_points(CONTROLLER_GROUP)


@lru_cache(maxsize=None)
def settings_model(name: str) -> type[SettingsTable]:
    """The model of the scenario table ``[controllers.<name>]`` (imported on first use)."""
    model = entry_point(CONTROLLER_GROUP, name)
    if not (isinstance(model, type) and issubclass(model, SettingsTable) and model.controller):
        raise ScenarioError(f"the entry point {name} = {registered()[name].value!r} of {CONTROLLER_GROUP} is not a "
                            "rigsim.simulation.controller.SettingsTable subclass naming its controller class")
    return model


@lru_cache(maxsize=None)
def controller_class(name: str) -> type:
    """The class the table ``[controllers.<name>]`` builds (imported on first use)."""
    return load_object(settings_model(name).controller, f"the controller of [controllers.{name}]")


def switchable() -> list[str]:
    """The registered controllers' names in loop order: the scenario tables ``controllers.<name>``."""
    return sorted(registered())


def path_fields() -> list[str]:
    """The dotted scenario fields of every registered controller's table that name a file."""
    return [f"controllers.{n}.{f}" for n in switchable() for f in settings_model(n).path_fields]


def _enabled(scenario) -> list[tuple[type, object]]:
    """(class, settings) of the registered controllers the scenario enables, in loop order."""
    tables = scenario.controllers.tables()
    return [(controller_class(n), tables[n]) for n in switchable() if tables[n].enabled]


def switch_metrics() -> list[tuple[str, tuple[str, ...]]]:
    """(``controllers.<name>.enabled``, the metric names that controller adds) for every switchable one."""
    return [(f"controllers.{n}.enabled", tuple(controller_class(n).metrics)) for n in switchable()]


def summary_clauses(metrics: dict) -> list[str]:
    """What the registered controllers add to a run's one-line summary, from its metrics."""
    return [c for n in switchable() for c in controller_class(n).summary(metrics)]


def memory_estimates(scenario, n_ema: int) -> dict[str, float]:
    """What the scenario's registered controllers will hold over its run, by part [bytes]."""
    out = {}
    for cls, settings in _enabled(scenario):
        out.update(cls.memory_estimate_bytes(settings, scenario, n_ema))
    return out


def scenario_kernels(scenario) -> tuple | None:
    """The controllers' kernels the scenario's loop compiles, without building the controllers (for the
    compile notice); None with user controllers (unknown before they are built)."""
    if scenario.controllers.custom or scenario.monitors.custom:
        return None
    return tuple(tuple(cls.kernels) for cls, _ in _enabled(scenario))


def scenario_monitors(ctx: RigContext, requests) -> list[Controller]:
    """The scenario's user monitors (``[[monitors.custom]]``), built, each with its own rows of ``requests``
    (one per monitor: :data:`rigsim.blocks.monitors.MONITOR_REQUESTS` rows, one per EMA) in its context."""
    out: list[Controller] = []
    for k, entry in enumerate(ctx.scenario.monitors.custom):
        where = f"monitors.custom[{k}].object"
        factory = load_object(entry.object, where)
        if not callable(factory):
            raise ScenarioError(f"{where}: {entry.object} is not callable")
        out.append(check_controller(_built(factory, replace(ctx, requests=requests[k]), entry, where), where))
    return out


def _built(factory, ctx: RigContext, entry, where: str):
    """``factory(ctx, settings)``, whatever it raises said as a scenario error naming ``where``."""
    try:
        return factory(ctx, dict(entry.settings))
    except ScenarioError as exc:
        raise UserCodeError(f"{where} ({entry.object}): {exc}") from None
    except Exception as exc:  # noqa: BLE001 - a user's factory may raise anything: it is the scenario's code
        raise UserCodeError(f"{where} ({entry.object}): the factory raised {type(exc).__name__}: {exc}") from exc


def scenario_controllers(ctx: RigContext) -> list[Controller]:
    """The scenario's controllers, built, in loop order."""
    sc = ctx.scenario.controllers
    out: list[Controller] = [cls.from_settings(ctx, settings) for cls, settings in _enabled(ctx.scenario)]
    for k, entry in enumerate(sc.custom):
        where = f"controllers.custom[{k}].object"
        factory = load_object(entry.object, where)
        if not callable(factory):
            raise ScenarioError(f"{where}: {entry.object} is not callable")
        out.append(check_controller(_built(factory, ctx, entry, where), where))
    return out
