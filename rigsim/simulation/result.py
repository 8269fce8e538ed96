"""What a run produced (:class:`RunResult`) and the catalogue of its signals: importable without the
simulator (figures, run folders and exports read results, they do not run them)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rigsim.engine.signals import EMA_SIGNALS, HEALTH_EMA_SIGNALS, HEALTH_RIG_SIGNALS, RIG_SIGNALS, TRUTH_SIGNALS
from rigsim.model.mjcf import EmaBuild
from rigsim.model.params import RigParameters
from rigsim.simulation.scenario import Scenario


@dataclass
class RunResult:
    """Everything a run produced. ``signals`` maps each signal name to its samples at the log rate."""

    scenario: Scenario
    rig: RigParameters
    signals: dict[str, np.ndarray]
    metrics: dict[str, float | str]
    status: str
    wall_time_s: float
    mjcf_xml: str
    builds: dict[str, EmaBuild] = field(default_factory=dict)
    analysis: dict = field(default_factory=dict)  # controller name -> its analysis data for figures (e.g. the H1 estimate)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)  # lower-rate vector series (GRNN weights)
    controllers: list = field(default_factory=list)  # the controllers that ran (rigsim.simulation.controller)
    events: list = field(default_factory=list)  # faults applied, alarms, passivations (rigsim.simulation.fault_metrics)

    @property
    def time_s(self) -> np.ndarray:
        return self.signals["time_s"]

    def controller(self, name: str):
        """The controller named ``name`` (its signals' prefix) that ran; None: none of that name ran."""
        return next((c for c in self.controllers if c.name == name), None)


def signal_catalogue(ema_names, controllers, log_rate_Hz: float, health: bool = False) -> list[dict]:
    """The signals of a run with these EMAs and controllers (``health``: and the rig's health signals, a
    run with faults or monitors): name, unit, description, rate, block (the run folder's ``signals.json``,
    ``rigsim signals``, the exports' units)."""
    def row(prefix, s):
        return dict(name=prefix + s.name, unit=s.unit, description=s.description, block=s.block, rate_Hz=log_rate_Hz)

    rows = ([row("", s) for s in RIG_SIGNALS] + [row(f"{e}/", s) for e in ema_names for s in EMA_SIGNALS]
            + [row(f"{c.name}/", s) for c in controllers for s in c.signals]
            + [row("", s) for s in TRUTH_SIGNALS])
    if health:
        rows += [row("", s) for s in HEALTH_RIG_SIGNALS] + [row(f"{e}/", s) for e in ema_names for s in HEALTH_EMA_SIGNALS]
    rows += [dict(name=s.name, unit=s.unit, description=s.description, block=s.block, rate_Hz=s.rate_Hz)
             for c in controllers for s in c.series]
    return rows
