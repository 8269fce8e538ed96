"""A user controller, written both ways: the force-fight PI with a notch filter on the measured force fight.

Why a notch: a rig (or an aircraft installation) has structural modes that the load cells see and a
force-fight PI should not feed back. A second-order notch at f_n with quality Q (bilinear transform,
frequency pre-warped at f_n; the biquad of R. Bristow-Johnson's "Audio EQ Cookbook")

    N(s) = (s² + ω_n²) / (s² + (ω_n/Q)·s + ω_n²)

filters each force-fight coordinate z_j before the PI of :mod:`rigsim.controllers.runtime.force_fight_pi`:
e_j = z*_j − N·z_j, u_j = K_P·e_j + K_I·∫e_j, clamped at ±limit. The gains are the LQ design's of
``[controllers.feedback]``; the notch costs phase below f_n (at 150 Hz and Q = 2, about 14° at the
45 Hz crossover of the default design), so check the margins when you place it.

Two ways, one law (:func:`notch_pi_tick`):

- ``compiled``: :class:`NotchPI`, its kernels compiled into the rig loop (full speed);
- ``python``: :class:`PythonNotchPI`, a plain Python class the loop calls every rig tick; it runs the
  same tick function as Python (``notch_pi_tick.py_func``), so the two give the same samples bit for bit.

Scenario (``rigsim examples copy notch_pi DEST``, then ``rigsim run ... --controller-path DEST``)::

    [[controllers.custom]]
    object = "notch_pi:factory"
    settings = { notch_frequency_Hz = 150.0, notch_quality = 2.0, way = "compiled" }   # or "python"
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np

from rigsim.simulation.controller import CompiledController, Kernels, PythonController, RigContext
from rigsim.base.errors import ScenarioError
from rigsim.base.jit import kernel
from rigsim.blocks.pi import clamped_pi_step
from rigsim.base.records import Record
from rigsim.blocks.rig_computer import measured_coordinate_N
from rigsim.engine.signals import Signal

NOTCH_PI_PARAMETERS = Record("notch PI parameters", {
    "kp_m_per_N": "K_P", "ki_m_per_N_s": "K_I", "period_s": "T_rig", "limit_m": "|u| limit",
    "b0": "notch numerator, z^0", "b1": "notch numerator, z^-1", "b2": "notch numerator, z^-2",
    "a1": "notch denominator, z^-1", "a2": "notch denominator, z^-2",
})
NOTCH_PI_STATE = Record("notch PI state (per force-fight coordinate)", {
    "s1_N": "biquad state 1", "s2_N": "biquad state 2", "filtered_N": "N·z: the notched force fight",
    "integral_N_s": "∫e", "correction_m": "u",
})
NotchData = namedtuple("NotchData", "params state S")  # the kernels' ``data``
SIGNALS = (Signal("correction_m", "m", "Δx* of the notch PI (coordinate 1)", "notch_pi"),
           Signal("filtered_force_fight_N", "N", "the notched force fight N·z_1 the PI acts on", "notch_pi"))


def notch_coefficients(frequency_Hz: float, quality: float, period_s: float) -> dict:
    """Biquad coefficients of the notch (normalised, a0 = 1)."""
    if not 0.0 < frequency_Hz < 0.5 / period_s:
        raise ScenarioError(f"notch_frequency_Hz: {frequency_Hz} Hz is not below the rig computer's Nyquist "
                            f"frequency {0.5 / period_s:.0f} Hz")
    if quality <= 0.0:
        raise ScenarioError(f"notch_quality: {quality} must be positive")
    w0 = 2.0 * math.pi * frequency_Hz * period_s
    alpha = math.sin(w0) / (2.0 * quality)
    a0 = 1.0 + alpha
    return dict(b0=1.0 / a0, b1=-2.0 * math.cos(w0) / a0, b2=1.0 / a0, a1=-2.0 * math.cos(w0) / a0,
                a2=(1.0 - alpha) / a0)


@kernel
def notch_pi_tick(p, st, z_N, ref_N):
    """One rig tick of one coordinate: notch the measured z, then the clamped PI; returns u [m]."""
    y = p.b0 * z_N + st.s1_N
    st.s1_N = p.b1 * z_N - p.a1 * y + st.s2_N
    st.s2_N = p.b2 * z_N - p.a2 * y
    st.filtered_N = y
    out, st.integral_N_s = clamped_pi_step(st.integral_N_s, p.kp_m_per_N, p.ki_m_per_N_s, ref_N - y, p.period_s,
                                           p.limit_m)
    st.correction_m = out
    return out


@kernel
def notch_pi_correct(data, inputs, ema_inputs, u, c):
    p, st, S = data.params[0], data.state, data.S
    for j in range(S.shape[0]):
        z = measured_coordinate_N(S, j, ema_inputs)
        u[j] += notch_pi_tick(p, st[j], z, inputs.force_fight_ref_N if j == 0 else 0.0)


@kernel
def notch_pi_update(data, inputs, ema_inputs, u, c):
    """Nothing to learn."""


@kernel
def notch_pi_log(data, row):
    row.correction_m = data.state[0].correction_m
    row.filtered_force_fight_N = data.state[0].filtered_N


def _records(ctx: RigContext, settings: dict):
    from rigsim.controllers.design.feedback import design

    fb = ctx.scenario.controllers.feedback
    d = design(ctx.rig, fb)
    params = NOTCH_PI_PARAMETERS.pack(
        kp_m_per_N=d.kp_m_per_N, ki_m_per_N_s=d.ki_m_per_N_s, period_s=ctx.rig_period_s,
        limit_m=float(settings.get("correction_limit_m", fb.correction_limit_m)),
        **notch_coefficients(float(settings.get("notch_frequency_Hz", 150.0)),
                             float(settings.get("notch_quality", 2.0)), ctx.rig_period_s))
    return NotchData(params=params, state=NOTCH_PI_STATE.zeros(ctx.n_coordinates), S=np.ascontiguousarray(ctx.S))


class NotchPI(CompiledController):
    name = "notch_pi"
    signals = SIGNALS
    kernels = Kernels(correct=notch_pi_correct, update=notch_pi_update, log=notch_pi_log)

    def __init__(self, ctx: RigContext, settings: dict):
        self.data = _records(ctx, settings)


class PythonNotchPI(PythonController):
    name = "notch_pi"
    signals = SIGNALS

    def __init__(self, ctx: RigContext, settings: dict):
        d = _records(ctx, settings)
        self.params, self.state, self.S = d.params, d.state, d.S

    def correct(self, inputs, ema_inputs, u, c) -> None:
        for j in range(self.S.shape[0]):
            z = measured_coordinate_N.py_func(self.S, j, ema_inputs)
            u[j] += notch_pi_tick.py_func(self.params[0], self.state[j], z,
                                          inputs.force_fight_ref_N if j == 0 else 0.0)

    def log(self, row) -> None:
        row.correction_m = self.state[0].correction_m
        row.filtered_force_fight_N = self.state[0].filtered_N


def factory(ctx: RigContext, settings: dict):
    way = settings.get("way", "compiled")
    if way not in ("compiled", "python"):
        raise ScenarioError(f"controllers.custom settings.way: {way!r}, expected 'compiled' or 'python'")
    return (NotchPI if way == "compiled" else PythonNotchPI)(ctx, settings)
