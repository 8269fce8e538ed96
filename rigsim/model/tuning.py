"""The cascade's gains from the rig's parameters: the tuning rule of :mod:`rigsim.blocks.cascade`
applied to the nominal EMA (pole placement at the current, speed and position bandwidths of
``rig.cascade``, on the inertia reflected to the motor)."""

from __future__ import annotations

import math

from rigsim.blocks.cascade import CascadeGains
from rigsim.model.params import RigParameters


def reflected_inertia_kg_m2(rig: RigParameters) -> float:
    """J_eq at the motor: rotor + rod mass and half the surface inertia through r and l."""
    r = rig.ema.drivetrain.ratio_m_per_rad
    l = rig.surface.lever_arm_m
    return (rig.ema.motor.rotor_inertia_kg_m2
            + (rig.ema.rod_mass_kg + rig.surface.inertia_kg_m2 / (2.0 * l * l)) * r * r)


# the damping the current loop is designed to with the ECU's computation delay (about 4 % overshoot)
DELAYED_CURRENT_LOOP_DAMPING = 1.0 / math.sqrt(2.0)


def delayed_current_loop_gain(damping: float = DELAYED_CURRENT_LOOP_DAMPING) -> float:
    """K = K_PC·(1 − a)/R of the current loop with one ECU period of computation delay, for its damping.

    With the PI's zero on the plant's discrete pole a = exp(−R·T/L) (exact ZOH), the loop is K/(z·(z − 1))
    and the closed loop's poles solve z² − z + K = 0: r·e^{±jθ} with 2·r·cos θ = 1 and K = r². A damping ζ of
    the equivalent continuous poles sets ln r = −θ·ζ/√(1 − ζ²); the root θ of 2·e^{−θ·ζ/√(1−ζ²)}·cos θ = 1
    gives K (0.3397 at ζ = 1/√2: 60.7 deg of phase margin, a crossover at 0.34/T)."""
    from scipy.optimize import brentq  # scipy: loaded only for the delay-aware design

    c = damping / math.sqrt(1.0 - damping * damping)
    theta = brentq(lambda th: 2.0 * math.exp(-c * th) * math.cos(th) - 1.0, 1e-9, 0.5 * math.pi)
    return math.exp(-2.0 * c * theta)


def design_gains(rig: RigParameters) -> CascadeGains:
    """The cascade gains for the nominal EMA of ``rig`` (the tuning rule of :mod:`rigsim.blocks.cascade`).

    Without the computation delay the current loop crosses over at ``current_bandwidth_Hz`` (K_PC = L·ω_c,
    K_IC = R·ω_c). With it the loop is designed on its discrete model, the PI's zero on the plant's pole
    a = exp(−R·T/L) (K_IC = K_PC·(1 − a)/T) and its gain the lower of the bandwidth's (K = ω_c·T) and the
    one that leaves the delayed loop a damping of 1/√2 (:func:`delayed_current_loop_gain`)."""
    m, c = rig.ema.motor, rig.cascade
    w_c = 2.0 * math.pi * c.current_bandwidth_Hz
    w_s = 2.0 * math.pi * c.speed_bandwidth_Hz
    w_p = 2.0 * math.pi * c.position_bandwidth_Hz
    k_ps = w_s * reflected_inertia_kg_m2(rig) / m.torque_per_amp_N_m_per_A
    k_pc, k_ic = m.inductance_q_H * w_c, m.resistance_ohm * w_c
    if c.computation_delay_samples:
        T = 1.0 / rig.rates.ecu_rate_Hz
        a = math.exp(-m.resistance_ohm * T / m.inductance_q_H)
        k_loop = min(w_c * T, delayed_current_loop_gain())
        k_pc = k_loop * m.resistance_ohm / (1.0 - a)
        k_ic = k_pc * (1.0 - a) / T
    return CascadeGains(
        current_p_V_per_A=k_pc,
        current_i_V_per_A_s=k_ic,
        speed_p_A_s_per_rad=k_ps,
        speed_i_A_per_rad=k_ps * w_s / c.speed_integral_ratio,
        position_p_rad_per_m_s=w_p / rig.ema.drivetrain.ratio_m_per_rad,
    )
