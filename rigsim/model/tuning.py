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


def design_gains(rig: RigParameters) -> CascadeGains:
    """The cascade gains for the nominal EMA of ``rig`` (the tuning rule of :mod:`rigsim.blocks.cascade`)."""
    m, c = rig.ema.motor, rig.cascade
    w_c = 2.0 * math.pi * c.current_bandwidth_Hz
    w_s = 2.0 * math.pi * c.speed_bandwidth_Hz
    w_p = 2.0 * math.pi * c.position_bandwidth_Hz
    k_ps = w_s * reflected_inertia_kg_m2(rig) / m.torque_per_amp_N_m_per_A
    return CascadeGains(
        current_p_V_per_A=m.inductance_q_H * w_c,
        current_i_V_per_A_s=m.resistance_ohm * w_c,
        speed_p_A_s_per_rad=k_ps,
        speed_i_A_per_rad=k_ps * w_s / c.speed_integral_ratio,
        position_p_rad_per_m_s=w_p / rig.ema.drivetrain.ratio_m_per_rad,
    )
