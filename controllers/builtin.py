"""The controllers a scenario asks for: the built-in PI feedback and GRNN feedforward, then the user's own.

Loop order: ``controllers.feedback`` (when enabled), ``controllers.grnn`` (when enabled), then every
``[[controllers.custom]]`` entry in the order given. A custom entry names a factory by an importable
``module:object``; it is called as ``factory(context, settings)`` with the
:class:`~rigsim.controllers.interface.RigContext` and the entry's ``settings`` table, and must return a
:class:`~rigsim.controllers.interface.Controller`.
"""

from __future__ import annotations

from .interface import Controller, RigContext, check_controller, load_object


def _builtin(scenario) -> list[tuple]:
    """(class, settings) of the built-in controllers the scenario enables, in loop order."""
    sc = scenario.controllers
    out = []
    if sc.feedback.enabled:
        from .force_fight_pi import ForceFightPI

        out.append((ForceFightPI, sc.feedback))
    if sc.grnn.enabled:
        from .feedforward import GrnnFeedforward

        out.append((GrnnFeedforward, sc.grnn))
    return out


def scenario_kernels(scenario) -> tuple | None:
    """The controllers' kernels the scenario's loop compiles, without building the controllers (for the
    compile notice); None with user controllers (unknown before they are built)."""
    if scenario.controllers.custom:
        return None
    return tuple(tuple(cls.kernels) for cls, _ in _builtin(scenario))


def scenario_controllers(ctx: RigContext) -> list[Controller]:
    sc = ctx.scenario.controllers
    out: list[Controller] = [cls.from_settings(ctx, settings) for cls, settings in _builtin(ctx.scenario)]
    for k, entry in enumerate(sc.custom):
        where = f"controllers.custom[{k}].object"
        factory = load_object(entry.object, where)
        if not callable(factory):
            raise_field(where, f"{entry.object} is not callable")
        out.append(check_controller(factory(ctx, dict(entry.settings)), where))
    return out


def raise_field(field_name: str, message: str):
    from rigsim.errors import ScenarioError

    raise ScenarioError(f"{field_name}: {message}")
