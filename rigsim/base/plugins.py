"""Entry points: how rigsim finds the controllers and design tools it runs, its own and a user's package's."""

from __future__ import annotations

import importlib.metadata

from rigsim.base.errors import ScenarioError

CONTROLLER_GROUP = "rigsim.controllers"  # the controllers a scenario's [controllers.<name>] table runs
DESIGN_GROUP = "rigsim.designs"          # the design tools: what `rigsim design` runs, the loop model compare fits


def entry_points(group: str) -> dict[str, importlib.metadata.EntryPoint]:
    """The entry points of ``group`` by name (nothing imported)."""
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=group)}


def entry_point(group: str, name: str):
    """The object registered as ``name`` in ``group``, imported."""
    found = entry_points(group)
    if name not in found:
        raise ScenarioError(f"no {name!r} is registered in the entry-point group {group} (registered: "
                            f"{sorted(found)}); is rigsim installed (pip install -e .)?")
    return found[name].load()
