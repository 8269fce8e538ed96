"""A user monitor, written both ways: the LVDT's rate against the rod speed the resolver implies.

Why: the built-in LVDT/resolver monitor compares positions, so a sensor that stops (a stuck LVDT, a
lost resolver) is seen only once the positions have drifted apart by its threshold. In rate the same
fault shows as soon as the rod moves. Per EMA, every rig tick T_rig:

    v_LVDT = (x_LVDT[k] − x_LVDT[k−1]) / T_rig,   v_φ = r·ω (the resolver's speed through the screw),
    e ← e + α·(v_LVDT − v_φ − e),   α = 1 − exp(−T_rig/τ)   (a first-order low-pass of time constant τ)

and |e| above ``threshold_m_per_s`` for ``confirmation_s`` asks the rig computer to passivate the EMA
(``context.requests``, :data:`rigsim.blocks.monitors.MONITOR_REQUESTS`; acted on at its next tick). The
gearbox compliance under a changing load adds Ḟ/k_GB to the LVDT's rate: the low-pass and the threshold
keep it out (10 kN/s in k_GB = 1.9e8 N/m is 50 µm/s).

Two ways, one law (:func:`rate_tick`):

- ``compiled``: :class:`RateMonitor`, its kernels compiled into the rig loop (full speed);
- ``python``: :class:`PythonRateMonitor`, a plain Python class the loop calls every rig tick, running
  the same law as Python (``rate_tick.py_func``): the two give the same samples bit for bit.

Scenario (``rigsim examples copy rate_monitor DEST``, then ``rigsim run ... --controller-path DEST``)::

    [monitors]
    enabled = true

    [[monitors.custom]]
    object = "rate_monitor:factory"
    settings = { threshold_m_per_s = 2e-3, filter_s = 0.01, confirmation_s = 0.01, way = "compiled" }
"""

from __future__ import annotations

import math
from collections import namedtuple

from rigsim.base.errors import ScenarioError
from rigsim.base.jit import kernel
from rigsim.base.records import Record
from rigsim.engine.signals import Signal
from rigsim.simulation.controller import CompiledController, Kernels, PythonController, RigContext

RATE_PARAMETERS = Record("rate monitor parameters", {
    "threshold_m_per_s": "|e| above this raises the alarm", "confirm_ticks": "ticks above it to confirm",
    "alpha": "1 - exp(-T_rig/tau): the low-pass step", "period_s": "T_rig", "ratio_m_per_rad": "r",
}, integers=("confirm_ticks",))
RATE_STATE = Record("rate monitor state (per EMA)", {
    "previous_m": "x_LVDT of the last tick", "residual_m_per_s": "e", "ticks": "consecutive ticks above",
    "started": "1: past the first tick",
}, integers=("ticks", "started"))
RateData = namedtuple("RateData", "params state requests")  # requests: the context's, the rig computer's
SIGNALS = (Signal("ema1_residual_m_per_s", "m/s", "EMA 1's LVDT rate against r·ω, low-passed", "rate_monitor"),
           Signal("ema2_residual_m_per_s", "m/s", "EMA 2's LVDT rate against r·ω, low-passed", "rate_monitor"))


@kernel
def rate_tick(p, st, req, lvdt_m, speed_rad_s):
    """One rig tick of one EMA: the residual, and the request once it confirmed."""
    if st.started:
        v = (lvdt_m - st.previous_m) / p.period_s - p.ratio_m_per_rad * speed_rad_s
        st.residual_m_per_s += p.alpha * (v - st.residual_m_per_s)
    st.started, st.previous_m = 1, lvdt_m
    st.ticks = st.ticks + 1 if abs(st.residual_m_per_s) > p.threshold_m_per_s else 0
    if st.ticks >= p.confirm_ticks:
        req.passivate = 1


@kernel
def rate_correct(data, inputs, ema_inputs, u, c):
    """Corrects nothing: checks every EMA still driven."""
    p, st, req = data.params[0], data.state, data.requests
    for i in range(ema_inputs.shape[0]):
        if not ema_inputs[i].passivated:
            rate_tick(p, st[i], req[i], ema_inputs[i].lvdt_position_m, ema_inputs[i].motor_speed_rad_s)


@kernel
def rate_update(data, inputs, ema_inputs, u, c):
    """Nothing to learn."""


@kernel
def rate_log(data, row):
    row.ema1_residual_m_per_s = data.state[0].residual_m_per_s
    row.ema2_residual_m_per_s = data.state[1].residual_m_per_s


def _records(ctx: RigContext, settings: dict) -> RateData:
    known = {"threshold_m_per_s", "filter_s", "confirmation_s", "way"}
    unknown = sorted(set(settings) - known)
    if unknown:
        raise ScenarioError(f"monitors.custom settings: unknown {unknown[0]!r} (known: {', '.join(sorted(known))})")
    threshold = float(settings.get("threshold_m_per_s", 2e-3))
    filter_s = float(settings.get("filter_s", 0.01))
    confirm_s = float(settings.get("confirmation_s", 0.01))
    if threshold <= 0.0 or filter_s <= 0.0 or confirm_s < 0.0:
        raise ScenarioError("monitors.custom settings: threshold_m_per_s and filter_s must be positive, "
                            "confirmation_s not negative")
    if ctx.n_ema != 2:
        raise ScenarioError(f"monitors.custom: the rate monitor example logs two EMAs; the rig has {ctx.n_ema}")
    params = RATE_PARAMETERS.pack(threshold_m_per_s=threshold,
                                  confirm_ticks=1 + int(math.ceil(confirm_s / ctx.rig_period_s - 1e-9)),
                                  alpha=1.0 - math.exp(-ctx.rig_period_s / filter_s), period_s=ctx.rig_period_s,
                                  ratio_m_per_rad=ctx.rig.ema.drivetrain.ratio_m_per_rad)
    return RateData(params=params, state=RATE_STATE.zeros(ctx.n_ema), requests=ctx.requests)


class RateMonitor(CompiledController):
    name = "rate_monitor"
    signals = SIGNALS
    kernels = Kernels(correct=rate_correct, update=rate_update, log=rate_log)

    def __init__(self, ctx: RigContext, settings: dict):
        self.data = _records(ctx, settings)


class PythonRateMonitor(PythonController):
    name = "rate_monitor"
    signals = SIGNALS

    def __init__(self, ctx: RigContext, settings: dict):
        self.data = _records(ctx, settings)

    def correct(self, inputs, ema_inputs, u, c) -> None:
        p, st, req = self.data.params[0], self.data.state, self.data.requests
        for i in range(ema_inputs.shape[0]):
            if not ema_inputs[i].passivated:
                rate_tick.py_func(p, st[i], req[i], ema_inputs[i].lvdt_position_m, ema_inputs[i].motor_speed_rad_s)

    def log(self, row) -> None:
        row.ema1_residual_m_per_s = self.data.state[0].residual_m_per_s
        row.ema2_residual_m_per_s = self.data.state[1].residual_m_per_s


def factory(ctx: RigContext, settings: dict):
    way = settings.get("way", "compiled")
    if way not in ("compiled", "python"):
        raise ScenarioError(f"monitors.custom settings.way: {way!r}, expected 'compiled' or 'python'")
    return (RateMonitor if way == "compiled" else PythonRateMonitor)(ctx, settings)
