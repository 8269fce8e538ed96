"""Frequency-domain analysis of the force-fight loop with the exact bus delay (Fig. 4, Fig. 10).

The loop, broken at the controller output:

    L(jω) = C_PI(jω) · G(jω) · H_lc(jω) · e^(-jωτ),   C_PI = K_P + K_I/(jω)

- G: the difference model ΔF/Δx*_rod (Eq. 9), or the differential channel of the coupled rig model;
- H_lc: the load cells' first-order amplifier, 1/(1 + jω/ω_lc);
- τ: the bus latency plus half a rig-computer period (the zero-order hold of the sampled PI).

The delay enters as the exact e^(-jωτ) (no Padé approximant), so margins hold for any delay.
Closed loop from the reference: T = C_PI·G / (1 + L) (the reference is generated in the rig
computer, the delay is in the measurement path only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np
from scipy.optimize import brentq


def frequency_response(sys: control.StateSpace, w_rad_s: np.ndarray) -> np.ndarray:
    """G(jω) of a SISO state-space system, batched (one complex value per frequency)."""
    A, B, C, D = (np.asarray(M, float) for M in (sys.A, sys.B, sys.C, sys.D))
    w = np.atleast_1d(np.asarray(w_rad_s, float))
    n = A.shape[0]
    M = 1j * w[:, None, None] * np.eye(n)[None] - A[None]
    x = np.linalg.solve(M, np.broadcast_to(B[None].astype(complex), (len(w), n, B.shape[1])))
    return (C[None] @ x)[:, 0, 0] + D[0, 0]


@dataclass(frozen=True)
class Loop:
    """The force-fight loop: plant, PI gains [m/N, m/(N*s)], loop delay [s], load-cell bandwidth [Hz]."""

    plant: control.StateSpace
    kp_m_per_N: float
    ki_m_per_N_s: float
    delay_s: float
    load_cell_bandwidth_Hz: float = math.inf

    def controller(self, w):
        return self.kp_m_per_N + self.ki_m_per_N_s / (1j * w)

    def sensor(self, w):
        if math.isinf(self.load_cell_bandwidth_Hz):
            return np.ones_like(w, dtype=complex)
        return 1.0 / (1.0 + 1j * w / (2 * math.pi * self.load_cell_bandwidth_Hz))

    def plant_response(self, w):
        """G(jω) of the plant, Δx* [m] to ΔF [N]."""
        return frequency_response(self.plant, w)

    def open_loop(self, w):
        w = np.atleast_1d(np.asarray(w, float))
        return self.controller(w) * self.plant_response(w) * self.sensor(w) * np.exp(-1j * w * self.delay_s)

    def closed_loop(self, w):
        w = np.atleast_1d(np.asarray(w, float))
        return self.controller(w) * self.plant_response(w) / (1.0 + self.open_loop(w))


DEFAULT_GRID_HZ = np.logspace(-2, 4, 6001)


def _crossings(values):
    """Indices i where values changes sign between i and i + 1."""
    s = np.sign(values)
    return np.nonzero(s[:-1] * s[1:] < 0)[0]


@dataclass(frozen=True)
class Margins:
    gain_margin_dB: float           # +inf when the phase never crosses -180 deg
    phase_crossover_Hz: float
    phase_margin_deg: float         # +inf when |L| never crosses 1
    gain_crossover_Hz: float
    delay_margin_s: float           # extra delay that brings the loop to the stability limit
    stable: bool                    # closed loop with the exact delay

    def as_dict(self) -> dict[str, float | bool]:
        return dict(self.__dict__)


def margins(loop: Loop, f_Hz: np.ndarray = DEFAULT_GRID_HZ) -> Margins:
    """Gain, phase and delay margins of ``loop`` with its exact delay (crossings refined by root finding)."""
    w = 2 * math.pi * f_Hz
    Lw = loop.open_loop(w)
    mag = np.log(np.abs(Lw))
    gm, f_pc = math.inf, math.nan
    # phase crossovers: Im L changes sign with Re L < 0
    for i in _crossings(Lw.imag):
        if Lw[i].real >= 0 and Lw[i + 1].real >= 0:
            continue
        wc = brentq(lambda x: loop.open_loop(x)[0].imag, w[i], w[i + 1], xtol=1e-12)
        Lc = loop.open_loop(wc)[0]
        if Lc.real < 0:
            g = -20 * math.log10(abs(Lc))
            if g < gm:
                gm, f_pc = g, wc / (2 * math.pi)
    pm, f_gc, dm = math.inf, math.nan, math.inf
    for i in _crossings(mag):
        wc = brentq(lambda x: math.log(abs(loop.open_loop(x)[0])), w[i], w[i + 1], xtol=1e-12)
        ph = math.degrees(np.angle(loop.open_loop(wc)[0]))  # (-180, 180]
        p = 180.0 + ph if ph <= 0 else ph - 180.0
        if p < pm:
            pm, f_gc = p, wc / (2 * math.pi)
        # the extra delay that rotates this crossing onto -1 (negative: the loop is already past it)
        dm = min(dm, math.radians(p) / wc)
    return Margins(gm, f_pc, pm, f_gc, dm, stable=is_stable(loop))


def is_stable(loop: Loop, pade_order: int = 8) -> bool:
    """Closed-loop stability with the delay as a Padé approximant in state space (the exact margins above
    locate the limit; this decides the side). The Padé realisation is well conditioned at order 8 for
    ωτ up to ~10 at the relevant crossovers."""
    pi = control.ss(control.tf([loop.kp_m_per_N, loop.ki_m_per_N_s], [1.0, 0.0]))
    chain = loop.plant * pi
    if not math.isinf(loop.load_cell_bandwidth_Hz):
        wl = 2 * math.pi * loop.load_cell_bandwidth_Hz
        chain = control.ss(control.tf([wl], [1.0, wl])) * chain
    if loop.delay_s > 0:
        num, den = control.pade(loop.delay_s, pade_order)
        chain = control.ss(control.tf(num, den)) * chain
    cl = control.feedback(chain, 1)
    return bool(np.max(np.linalg.eigvals(np.asarray(cl.A)).real) < 0)


def bandwidth_3db_Hz(loop: Loop, f_Hz: np.ndarray = DEFAULT_GRID_HZ) -> float:
    """First frequency at which |ΔF/ΔF*| falls below -3 dB (refined by root finding)."""
    w = 2 * math.pi * f_Hz
    g = np.abs(loop.closed_loop(w)) - 1 / math.sqrt(2)
    idx = np.nonzero((g[:-1] >= 0) & (g[1:] < 0))[0]
    if not len(idx):
        return math.nan
    i = idx[0]
    wc = brentq(lambda x: abs(loop.closed_loop(x)[0]) - 1 / math.sqrt(2), w[i], w[i + 1], xtol=1e-12)
    return wc / (2 * math.pi)
