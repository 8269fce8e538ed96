"""The rig computer's force-fight controller interface: what a controller receives, returns, owns and reports.

Every rig tick (``rig.rates.rig_rate_Hz``) the rig computer (:mod:`rigsim.blocks.rig_computer`) samples the
sensors and calls each controller of the scenario, in order, twice:

1. ``correct(inputs, ema_inputs, u, c)``: add this controller's position-reference corrections [m] —
   to ``u`` in the force-fight coordinates (N−1 values; the rig computer distributes them with D so
   that they sum to zero over the EMAs and leave the surface alone) and/or to ``c`` per EMA (applied as
   they are). Both arrays arrive holding the previous controllers' corrections (and ``c`` the stepping
   API's external correction): add to them, never overwrite.
2. ``update(inputs, ema_inputs, u, c)``: once every controller has corrected, the totals that will be
   applied this tick (a learning law needs the applied input, not its own share).

and, for every log sample during the tick, ``log(row)``: write its signals into ``row`` (a record with a
field per signal of :attr:`Controller.signals`).

``inputs`` is a :data:`~rigsim.blocks.rig_computer.RIG_INPUTS` record (tick, time, ΔF*, T_h*, and
``compensation_on``: 0 while the rig computer's monitors have the compensation stopped and corrections do not
reach the EMAs; ``reconfigured``: 1 at the tick the coordinates change to a reduced set's), ``ema_inputs`` an array of :data:`~rigsim.blocks.rig_computer.EMA_INPUTS` records,
one per EMA (LVDT, the position its loop measures, its load cell through the bus latency, motor speed and
current, ``passivated``). A controller owns its state
and parameters; it is built from the rig and its settings (:class:`RigContext`) and analyses the run
afterwards (metrics, figures).

Two ways to write one:

- **compiled** (:class:`CompiledController`): ``kernels = Kernels(correct=..., update=..., log=...)``, numba kernels
  (:func:`rigsim.base.jit.kernel`) defined at module level of an importable module, each taking the
  controller's ``data`` (a tuple of numpy arrays and records: its state and parameters) as first
  argument. They are compiled into the rig loop (:mod:`rigsim.engine.loopgen`): full speed.
- **plain Python** (:class:`PythonController`): methods ``correct``, ``update``, ``log`` called by the
  loop every rig tick (the compiled loop hands over to Python every tick: simple, slower).

At the equilibrium start (:mod:`rigsim.model.equilibrium`) the rig begins at the static state of its first
references. A controller that integrates the force-fight error (``integrating = True``: zero static
force fight) holds there the correction the static mismatch needs: the simulator solves the rig with the
force fight on its reference, asks every other controller for its correction at that state
(:meth:`Controller.static_correction`, default none) and gives the rest to the first integrating
controller (:meth:`Controller.hold`). Without one the rig starts at the uncompensated equilibrium.

A registered controller owns its scenario table ``[controllers.<name>]``: the entry point ``<name>``
of the group ``rigsim.controllers`` names a :class:`SettingsTable` subclass, which names the controller
class (:mod:`rigsim.simulation.registry`). A scenario names a user controller by an importable ``module:object``
(``[[controllers.custom]]``), a factory called as ``object(context, settings)`` that returns a
:class:`Controller`.

A **monitor** of the user (``[[monitors.custom]]``, :mod:`rigsim.blocks.monitors`) is a controller that
corrects nothing: built the same way, run first every tick, it writes its requests into
``RigContext.requests`` (passivate an EMA, stop the compensation); the rig computer acts on them at its
next tick.

A controller reads S and D from :class:`RigContext` and keeps those arrays (not copies): on a rig of three
or more EMAs the rig computer switches them in place once an EMA is passivated, to the coordinates of the
EMAs still driven. At that tick (``inputs.reconfigured``) a controller with state per coordinate maps it
with ``RigContext.T`` (z_new = T·z_old): the force-fight PI maps its integrals, the GRNN its weights and
observer, so what they hold for the driven EMAs' differences carries over; the rig computer keeps the
commanded positions continuous whatever a controller does.

What a controller learns is its own: it hands it over to the same controller of a staged scenario's
next stage (:meth:`Controller.handover`, :attr:`RigContext.handover`), writes it into the run folder
(:meth:`Controller.save`) and, when it learns the rig's position mismatch over stroke and force, shows
it against the injected truth in the viewer (:meth:`Controller.mismatch_map`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any, Callable, ClassVar, NamedTuple

import numpy as np

from rigsim.base.errors import ScenarioError
from rigsim.base.records import Record
from rigsim.base.schema import Strict
from rigsim.engine.signals import Signal


class SettingsTable(Strict):
    """The base of a registered controller's scenario table ``[controllers.<name>]``: switched on by
    ``enabled``. ``controller`` names the class it builds (``module:Class``, imported only to run it);
    ``path_fields`` the fields that name a file (resolved against the scenario file that sets them,
    copied into a run's folder)."""

    controller: ClassVar[str] = ""
    path_fields: ClassVar[tuple[str, ...]] = ()

    enabled: bool = False


@dataclass(frozen=True)
class RigContext:
    """What a controller is built from."""

    rig: Any                   # rigsim.model.params.RigParameters
    scenario: Any              # rigsim.simulation.scenario.Scenario
    n_ema: int
    rig_period_s: float        # T_rig
    latency_ticks: int         # bus latency of the load cells, in rig ticks
    n_rig_ticks: int           # rig ticks of the run
    S: np.ndarray              # force-fight coordinates z = S·F (N−1 × N)
    D: np.ndarray              # distribution of u to the EMAs (N × N−1)
    # z_new = T·z_old at a reconfiguration (N−1 × N−1). S, D and T are the loop's own arrays: once the
    # monitors passivate an EMA of three or more, the rig computer switches S and D in place to the
    # driven set's and sets T, and RIG_INPUTS.reconfigured is 1 for that tick (rigsim.blocks.rig_computer)
    T: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    # what the previous stage's controllers handed over (staged scenarios), by controller name
    handover: dict[str, Any] = field(default_factory=dict)
    # a user monitor's requests to the rig computer, one rigsim.blocks.monitors.MONITOR_REQUESTS row per
    # EMA (set passivate or stop_compensation to 1; acted on at the next rig tick); empty for a controller
    requests: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_coordinates(self) -> int:
        return self.S.shape[0]


@dataclass(frozen=True)
class MismatchMap:
    """A controller's learnt map of the position mismatch over (rod stroke [m], rod force [N]) of
    force-fight coordinate 1, drawn by the viewer against the mismatch the scenario injected.

    ``evaluate(parameters, stroke_m, force_N)``: the map [m] at these points (arrays of one shape) with
    the parameters of the last sample of series ``series`` (``n_parameters`` values a sample)."""

    series: str
    n_parameters: int
    force_range_N: float
    stroke_range_m: float
    evaluate: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


class Controller:
    """Base of every force-fight controller (see the module docstring for the protocol).

    ``name``: the prefix of its signals (``feedback`` -> ``feedback/correction_m``), unique in a run.
    ``signals``: what it logs; its log record has one field per signal (``Signal.field`` without the prefix).
    ``series``: what it records on its own time base (``Signal.rate_Hz``; full names, e.g. the GRNN's
    ``grnn/weights_m``, one array a sample): :meth:`series_samples` gives them to the sinks while the
    run goes on (MCAP topic and field :func:`rigsim.engine.signals.channel_of`), :meth:`arrays` to the result.
    """

    name: str = "controller"
    integrating: bool = False  # it integrates the force-fight error: at a static equilibrium it holds ΔF = ΔF*
    signals: tuple[Signal, ...] = ()
    series: tuple[Signal, ...] = ()
    # what analyse() adds to metrics.json (the metric catalogue, sweeps): numbers (null: not computed), but
    # a name ending in _stable is a boolean (false: the loop is unstable, marked in sweeps) and one ending
    # in _warnings a list of messages (printed as warnings under the run's summary)
    metrics: tuple[Signal, ...] = ()
    compiled: bool = False

    @property
    def log_record(self) -> Record:
        return Record(f"{self.name} log row", {s.field: f"{s.description} [{s.unit}]" for s in self.signals})

    def signal_names(self) -> tuple[str, ...]:
        return tuple(f"{self.name}/{s.name}" for s in self.signals)

    # ---- at the equilibrium start (see the module docstring)
    def static_correction(self, inputs, ema_inputs) -> np.ndarray | None:
        """Its correction u [m] (force-fight coordinates) at these inputs, without advancing its state;
        None: it does not say (taken as zero). Called once, before the first tick."""
        return None

    def hold(self, u_m: np.ndarray) -> bool:
        """An integrating controller: set its state so that at zero force-fight error it gives ``u_m`` [m]
        (force-fight coordinates). False: it cannot (beyond its limit); the rig then starts uncompensated."""
        return False

    def series_samples(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(time_s (n,), values (n, width)) of series ``name`` recorded so far."""
        raise KeyError(name)

    def mismatch_map(self) -> MismatchMap | None:
        """Its learnt map of the position mismatch, for the viewer; None: it learns none."""
        return None

    @classmethod
    def summary(cls, metrics: dict) -> list[str]:
        """Clauses it adds to the one-line summary of a run from the run's metrics (a registered
        controller's, after the force fight): what a user reads first."""
        return []

    @classmethod
    def memory_estimate_bytes(cls, settings, scenario, n_ema: int) -> dict[str, float]:
        """What it will hold over a run of ``scenario`` with these settings, by part [bytes], estimated
        before it is built (the run refuses what cannot fit)."""
        return {}

    # ---- after the run
    def arrays(self) -> dict[str, np.ndarray]:
        """Lower-rate series it recorded (e.g. weights), by name."""
        return {}

    def handover(self) -> Any:
        """What it learnt, for the controller of the same name in a staged scenario's next stage (which
        finds it in :attr:`RigContext.handover`); None: nothing."""
        return None

    def save(self, folder: Path) -> list[Path]:
        """Write what it learnt into the run folder ``folder`` (files a later run can start from)."""
        return []

    def analyse(self, result) -> tuple[dict, dict]:
        """(metrics added to metrics.json, data for its figures)."""
        return {}, {}

    def figures(self, result, data: dict, folder: Path) -> list[Path]:
        """Its figures of the run, written into ``folder``."""
        return []

    @classmethod
    def stage_figures(cls, results: list, folder: Path) -> list[Path]:
        """Its figures over the stages of a staged run (``results``: (stage name, result) pairs, every
        stage that ran, in order), written into ``folder``; called once per controller class."""
        return []


class Kernels(NamedTuple):
    """A compiled controller's three kernels, by role (a plain 3-tuple in this order is accepted too)."""

    correct: Any
    update: Any
    log: Any


class CompiledController(Controller):
    """A controller whose ``kernels = Kernels(correct=..., update=..., log=...)`` are compiled into the
    rig loop. Each kernel takes ``data`` first: ``correct(data, inputs, ema_inputs, u, c)``, likewise
    ``update``, ``log(data, row)``."""

    compiled = True
    kernels: tuple = ()
    data: tuple = ()

    @cached_property
    def _kernels(self) -> Kernels:
        return Kernels(*self.kernels)  # by role, once (a plain 3-tuple is accepted)

    # the loop's Python path calls the same kernels (a mix with plain Python controllers)
    def correct(self, inputs, ema_inputs, u, c) -> None:
        self._kernels.correct(self.data, inputs, ema_inputs, u, c)

    def update(self, inputs, ema_inputs, u, c) -> None:
        self._kernels.update(self.data, inputs, ema_inputs, u, c)

    def log(self, row) -> None:
        self._kernels.log(self.data, row)


class PythonController(Controller):
    """A controller in plain Python: override :meth:`correct` (and :meth:`update`, :meth:`log` as needed)."""

    def correct(self, inputs, ema_inputs, u, c) -> None:
        raise NotImplementedError

    def update(self, inputs, ema_inputs, u, c) -> None:
        pass

    def log(self, row) -> None:
        pass


def load_object(spec: str, field_name: str):
    """The object named ``module:attribute`` (importable, or on a path the caller added to sys.path)."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ScenarioError(f"{field_name}: {spec!r} is not 'module:object'")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # noqa: BLE001 - any import failure of user code is a bad scenario
        raise ScenarioError(f"{field_name}: cannot import {module_name!r}: {type(exc).__name__}: {exc}") from None
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ScenarioError(f"{field_name}: module {module_name!r} has no {attr!r}")
        obj = getattr(obj, part)
    return obj


def check_controller(ctl, field_name: str) -> Controller:
    """``ctl`` if it satisfies the protocol; a ScenarioError naming ``field_name`` otherwise."""
    if not isinstance(ctl, Controller):
        raise ScenarioError(f"{field_name}: the factory returned {type(ctl).__name__}, not a "
                            "rigsim.simulation.controller.Controller")
    if ctl.compiled:
        if len(ctl.kernels) != 3 or not all(hasattr(k, "py_func") for k in ctl.kernels):
            raise ScenarioError(f"{field_name}: a compiled controller needs kernels = (correct, update, log), "
                                "each a rigsim.base.jit.kernel")
        if not isinstance(ctl.data, tuple):
            raise ScenarioError(f"{field_name}: a compiled controller's data must be a tuple")
    else:
        for m in ("correct", "update", "log"):
            if not callable(getattr(ctl, m, None)):
                raise ScenarioError(f"{field_name}: the controller has no method {m}()")
    return ctl
