"""The drivetrain's dry friction in the design model: its describing function at the excitation level.

The linear difference model (Eq. 9) has no dry friction; the rig has Coulomb friction on each rotor
whose level follows the rod load (:func:`rigsim.model.linear.friction_viscous_equivalent_N_m_s_per_rad`).
Under a sinusoidal force-fight demand of amplitude a_F about a steady rod load F_0 the rotors oscillate
at a speed amplitude A_ω(ω), and the friction's first harmonic acts as a viscous term b_eq = 2·(T_d +
T_b)/(π·A_ω) on each motor. A_ω itself follows from the loop with that term: Δx* = C/(1 + L)·a_F, each
rotor ±G_ω·Δx*/2 (G_ω the model's Δx* → Δω), so b_eq is a fixed point, solved per frequency
(:class:`QuasiLinearLoop`). The quasi-linear loop predicts the rig's measured frequency response with
friction on; the same term at the bandwidth (one number, :func:`friction_plant`) gives the design's
margins with friction, and the LQ design a plant with it (``controllers.feedback.friction_in_design``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import control
import numpy as np

from rigsim.controllers.design.robustness import Loop
from rigsim.model.linear import EMA_STATES, difference_model, friction_viscous_equivalent_N_m_s_per_rad
from rigsim.model.params import RigParameters
from rigsim.model.tuning import design_gains

SPEED = EMA_STATES.index("motor_speed_rad_s")


def friction_plant(rig: RigParameters, viscous_N_m_s_per_rad: float) -> control.StateSpace:
    """The difference model with ``viscous_N_m_s_per_rad`` more viscous friction on each motor."""
    return difference_model(rig, design_gains(rig), viscous_N_m_s_per_rad)


@dataclass(frozen=True)
class QuasiLinearLoop(Loop):
    """A :class:`~.robustness.Loop` whose plant carries the dry friction's describing function at the
    force-fight amplitude ``amplitude_N`` about the rod load ``load_N``, solved at each frequency."""

    rig: RigParameters | None = None
    amplitude_N: float = 0.0
    load_N: float = 0.0

    def __post_init__(self):
        G = difference_model(self.rig, design_gains(self.rig), speed_output=True)
        object.__setattr__(self, "_matrices", tuple(np.asarray(M, float) for M in (G.A, G.B, G.C)))

    @classmethod
    def of(cls, loop: Loop, rig: RigParameters, amplitude_N: float, load_N: float) -> "QuasiLinearLoop":
        return cls(loop.plant, loop.kp_m_per_N, loop.ki_m_per_N_s, loop.delay_s, loop.load_cell_bandwidth_Hz,
                   rig=rig, amplitude_N=amplitude_N, load_N=load_N)

    def describe(self, w):
        """(G(jω), b_eq [N·m·s/rad], the rotors' speed amplitude A_ω [rad/s]) at each ω [rad/s]."""
        w = np.atleast_1d(np.asarray(w, float))
        A0, B, C = self._matrices
        J = self.rig.ema.motor.rotor_inertia_kg_m2
        n = A0.shape[0]
        jw = 1j * w[:, None, None] * np.eye(n)[None]
        b = np.full(len(w), 1e-2)
        for _ in range(200):
            A = np.broadcast_to(A0, (len(w), n, n)).copy()
            A[:, SPEED, SPEED] -= b / J
            x = np.linalg.solve(jw - A, np.broadcast_to(B.astype(complex), (len(w), n, 1)))[:, :, 0]
            g_f, g_w = (x * C[0]).sum(axis=1), (x * C[1]).sum(axis=1)  # numpy's complex @ real is slow
            L = self.controller(w) * g_f * self.sensor(w) * np.exp(-1j * w * self.delay_s)
            speed = 0.5 * np.abs(g_w * self.controller(w) / (1.0 + L)) * self.amplitude_N
            new = friction_viscous_equivalent_N_m_s_per_rad(self.rig, speed, self.load_N)
            done = np.all(np.abs(new - b) <= 1e-9 * np.maximum(new, 1e-12))
            b = np.sqrt(b * np.maximum(new, 1e-12))  # geometric damping: the map is b -> c/b-like
            if done:
                break
        return g_f, b, speed

    def plant_response(self, w):
        return self.describe(w)[0]


def quasi_linear_bandwidth_Hz(ql: QuasiLinearLoop, f_min_Hz: float = 0.1, f_max_Hz: float = 1000.0) -> float:
    """The first frequency at which |ΔF/ΔF*| of the quasi-linear loop falls below -3 dB [Hz] (NaN: none):
    on a logarithmic grid, then on a fine one across the crossing, interpolated in dB (each evaluation
    solves the describing function at every frequency at once)."""
    f = np.logspace(math.log10(f_min_Hz), math.log10(f_max_Hz), 401)
    for fine in (False, True):
        g = 20.0 * np.log10(np.abs(ql.closed_loop(2 * math.pi * f))) + 10.0 * math.log10(2.0)  # dB above -3 dB
        idx = np.nonzero((g[:-1] >= 0) & (g[1:] < 0))[0]
        if not len(idx):
            return math.nan
        i = idx[0]
        if fine:
            return float(f[i] + (f[i + 1] - f[i]) * g[i] / (g[i] - g[i + 1]))
        f = np.linspace(f[i], f[i + 1], 201)
    return math.nan


def friction_term_at_bandwidth(loop: Loop, rig: RigParameters, amplitude_N: float, load_N: float) -> tuple[float, float]:
    """(the quasi-linear loop's -3 dB bandwidth [Hz], its b_eq there [N·m·s/rad]; NaN and 0 without one)."""
    ql = QuasiLinearLoop.of(loop, rig, amplitude_N, load_N)
    bw = quasi_linear_bandwidth_Hz(ql)
    if not math.isfinite(bw):
        return bw, 0.0
    return bw, float(ql.describe(np.array([2 * math.pi * bw]))[1][0])
