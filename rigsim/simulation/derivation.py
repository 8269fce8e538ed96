"""Each block's parameter record of one EMA, derived from the rig and that EMA's imperfections.

Pure functions, one per block, built by keyword (the field names of the blocks' records): the
simulator packs their rows, and each is tested alone against the parameters it reads.
"""

from __future__ import annotations

import math

import numpy as np

from rigsim.blocks.cascade import CascadeGains, cascade_parameters
from rigsim.blocks.faults import (KIND_CODES, MOTOR_OPEN, MOTOR_SHORT, SENSOR_MODES, TRIGGER_DEFLECTION, TRIGGER_HINGE_MOMENT,
                                  TRIGGER_TIME, WINDINGS)
from rigsim.blocks.drivetrain import friction_losses
from rigsim.blocks.monitors import tracking_alpha
from rigsim.blocks.motor import pmsm_parameters
from rigsim.model.faults import Monitors
from rigsim.model.imperfections import EmaImperfections
from rigsim.model.mjcf import EmaBuild
from rigsim.model.params import RigParameters


def ema_build(rig: RigParameters, imp: EmaImperfections, index: int = 0) -> EmaBuild:
    """The MJCF build of EMA ``index`` (0-based): the nominal stiffnesses and inertia scaled, its
    clearances, its lever arm."""
    nominal = EmaBuild.nominal(rig)
    return EmaBuild(
        structure_stiffness_N_per_m=nominal.structure_stiffness_N_per_m * imp.structure_stiffness_scale,
        surface_stiffness_N_per_m=nominal.surface_stiffness_N_per_m * imp.surface_stiffness_scale,
        gearbox_stiffness_N_per_m=nominal.gearbox_stiffness_N_per_m * imp.gearbox_stiffness_scale,
        rotor_inertia_kg_m2=nominal.rotor_inertia_kg_m2 * imp.rotor_inertia_scale,
        structure_clearance_m=imp.structure_clearance_m,
        surface_clearance_m=imp.surface_clearance_m,
        lever_arm_m=rig.lever_arms_m[index],
    )


def sensor_row(rig: RigParameters, imp: EmaImperfections, physics_step_s: float, quantization: bool) -> dict:
    """The sensors' parameters (:data:`rigsim.blocks.sensors.SENSOR_PARAMETERS`): LVDT and load-cell gain
    and offset errors, resolutions when quantised, the load cell's first-order filter per physics step."""
    sens, dr = rig.sensors, rig.ema.drivetrain
    return dict(
        lvdt_gain=1.0 + imp.lvdt_gain_error, lvdt_offset_m=imp.lvdt_offset_m,
        lvdt_resolution_m=sens.lvdt_resolution_m if quantization else 0.0,
        position_from_resolver=int(sens.position_feedback == "resolver"),
        resolver_resolution_rad=sens.resolver_resolution_rad if quantization else 0.0,
        ratio_m_per_rad=dr.ratio_m_per_rad, load_cell_gain=1.0 + imp.load_cell_gain_error,
        load_cell_offset_N=imp.load_cell_offset_N,
        load_cell_alpha=1.0 - math.exp(-2.0 * math.pi * sens.load_cell_bandwidth_Hz * physics_step_s))


def drivetrain_row(rig: RigParameters, imp: EmaImperfections, *, gearbox_stiffness_N_per_m: float,
                   link_stiffness_N_per_m: float, link_damping_N_s_per_m: float, link_low_m: float,
                   link_high_m: float) -> dict:
    """The drivetrain's parameters (:data:`rigsim.blocks.drivetrain.DRIVETRAIN_PARAMETERS`): the stiffnesses
    and the dead band as the compiled model has them, the lead error, dry friction scaled by the EMA's
    friction factor (its Coulomb drag and its efficiency losses 1/η_d − 1, 1 − η_b)."""
    dr = rig.ema.drivetrain
    coulomb, drive, back = friction_losses(dr)
    return dict(
        ratio_m_per_rad=dr.ratio_m_per_rad, gearbox_stiffness_N_per_m=gearbox_stiffness_N_per_m,
        lead_error_per_m=imp.lead_error_per_m, lead_error_periodic_m=imp.lead_error_periodic_m,
        lead_wavenumber_rad_per_m=2.0 * math.pi / dr.screw_lead_m,
        link_stiffness_N_per_m=link_stiffness_N_per_m, link_damping_N_s_per_m=link_damping_N_s_per_m,
        link_low_m=link_low_m, link_high_m=link_high_m,
        friction_on=int(dr.friction and imp.friction_scale > 0.0),
        coulomb_torque_N_m=coulomb * imp.friction_scale, drive_loss=drive * imp.friction_scale,
        back_loss=back * imp.friction_scale,
        stiction_ratio=dr.stiction_ratio, stiction_speed_rad_s=dr.stiction_speed_rad_s)


def motor_row(rig: RigParameters, imp: EmaImperfections, physics_step_s: float, damping: bool = False,
              fault=None) -> dict:
    """The PMSM's parameters (:func:`rigsim.blocks.motor.pmsm_parameters`): R, L_q and k_t scaled by the
    EMA's factors, cogging, the inverter's dead-time voltage, saturation at the current limit. ``damping``:
    in damping mode, the windings' circuit closed through the damping resistor (R + R_d); ``fault``: a
    :class:`rigsim.model.faults.MotorFault`'s scales on R, L and ψ_PM (k_t)."""
    mot = rig.ema.motor
    r_f, l_f, k_f = ((fault.resistance_scale, fault.inductance_scale, fault.flux_scale) if fault is not None
                     else (1.0, 1.0, 1.0))
    return pmsm_parameters(
        resistance_ohm=mot.resistance_ohm * imp.resistance_scale * r_f + (mot.damping_resistance_ohm if damping else 0.0),
        inductance_q_H=mot.inductance_q_H * imp.inductance_scale * l_f,
        torque_constant_V_s_per_rad=mot.torque_constant_V_s_per_rad * imp.torque_constant_scale * k_f,
        step_s=physics_step_s,
        pole_pairs=mot.pole_pairs, d_axis=mot.d_axis,
        cogging_torque_N_m=mot.cogging_torque_N_m * imp.cogging_scale, cogging_periods=mot.cogging_periods_per_rev,
        cogging_phase_rad=imp.cogging_phase_rad,
        dead_time_voltage_V=mot.bus_voltage_V * mot.dead_time_s * mot.pwm_frequency_Hz,
        saturation_knee_A=mot.saturation_knee_A, saturation_span_A=max(mot.current_max_A - mot.saturation_knee_A, 1e-9),
        flux_drop_at_max=min(mot.torque_constant_drop_at_max * imp.saturation_scale, 0.9),
        inductance_drop_at_max=min(mot.inductance_drop_at_max * imp.saturation_scale, 0.9))


def cascade_row(rig: RigParameters, imp: EmaImperfections, gains: CascadeGains, ecu_period_s: float) -> dict:
    """The cascade's parameters (:func:`rigsim.blocks.cascade.cascade_parameters`): the nominal gains
    scaled by the EMA's tuning mismatch, the ECU period, the speed, current and voltage limits."""
    mot, c = rig.ema.motor, rig.cascade
    # the field weakening's gain from the nominal L (what the ECU's software knows): k_fw = α_fw/(ω_e,rated·L)
    fw_gain = (2.0 * math.pi * c.field_weakening_bandwidth_Hz
               / (mot.pole_pairs * rig.ema.motor_speed_max_rad_s * mot.inductance_q_H)) if c.field_weakening else 0.0
    return cascade_parameters(gains=gains.scaled(imp.control_gain_scale), ecu_period_s=ecu_period_s,
                              speed_max_rad_s=rig.ema.motor_speed_max_rad_s, current_max_A=mot.current_max_A,
                              voltage_max_V=mot.voltage_max_V,
                              computation_delay_samples=c.computation_delay_samples, d_axis=mot.d_axis,
                              field_weakening_gain_A_per_V_s=fw_gain,
                              field_weakening_voltage_V=c.voltage_utilisation * mot.voltage_max_V,
                              field_weakening_current_max_A=rig.field_weakening_current_max_A,
                              pole_pairs=mot.pole_pairs, flux_Wb=mot.pm_flux_Wb, inductance_H=mot.inductance_q_H)


# each noise channel's standard deviation, by the channel names of rigsim.blocks.sensors
_NOISE_SIGMA = {"lvdt_m": lambda s: s.lvdt_noise_m, "load_cell_N": lambda s: s.load_cell_noise_N,
                "resolver_speed_rad_s": lambda s: s.resolver_speed_noise_rad_s,
                "current_A": lambda s: s.current_noise_A, "current_d_A": lambda s: s.current_noise_A}


def noise_sigmas(channels: tuple[str, ...], rig: RigParameters) -> np.ndarray:
    """The standard deviations of the noise ``channels`` (:data:`rigsim.blocks.sensors.RIG_NOISE`,
    :data:`~rigsim.blocks.sensors.ECU_NOISE`), in their order."""
    return np.array([_NOISE_SIGMA[c](rig.sensors) for c in channels])


def fault_event_rows(faults) -> list[dict]:
    """The rows of :data:`rigsim.blocks.faults.FAULT_EVENTS` of a scenario's faults, in its order."""
    rows = []
    for f in faults:
        mode = (SENSOR_MODES[f.mode] if f.kind in ("lvdt", "load_cell")
                else WINDINGS[f.windings] if f.kind == "ecu_loss" else 0)
        trigger, level = TRIGGER_TIME, 0.0
        if f.trigger_deflection_rad is not None:
            trigger, level = TRIGGER_DEFLECTION, f.trigger_deflection_rad
        elif f.trigger_hinge_moment_N_m is not None:
            trigger, level = TRIGGER_HINGE_MOMENT, f.trigger_hinge_moment_N_m
        noise = f.kind == "lvdt" and f.mode == "noise"
        rows.append(dict(kind=KIND_CODES[f.kind], ema=f.ema - 1, onset_s=f.onset_s, mode=mode,
                         size=getattr(f, "size_m", getattr(f, "size_N", 0.0)), rate=getattr(f, "rate_m_per_s", 0.0),
                         gain=getattr(f, "gain", 1.0), fired=0, fired_s=-1.0, trigger=trigger, trigger_level=level,
                         duration_s=getattr(f, "duration_s", 0.0), period_s=getattr(f, "period_s", 0.0),
                         on_s=getattr(f, "on_s", 0.0),
                         noise_row=sum(1 for r in rows if r["noise_row"] >= 0) if noise else -1))
    return rows


def fault_noise(faults, seed: int, n_rig_ticks: int) -> np.ndarray:
    """The noise bursts' standard normal samples, a row per LVDT noise fault (in the scenario's order), a
    column per rig tick: from the seed's third stream (the sensors' noise has the first two, unchanged)."""
    n = sum(1 for f in faults if f.kind == "lvdt" and f.mode == "noise")
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[2])
    return rng.standard_normal((n, n_rig_ticks)) if n else np.zeros((1, 1))


def monitor_row(monitors: Monitors, rig: RigParameters, position_gain_rad_per_m_s: float, rig_period_s: float) -> dict:
    """The row of :data:`rigsim.blocks.monitors.MONITOR_PARAMETERS` of ``[monitors]`` on this rig, with the
    position loop's gain K_PP its tracking model follows."""
    m, dr = monitors, rig.ema.drivetrain
    return dict(enabled=int(m.enabled), ff_on=int(m.force_fight.enabled), ff_threshold_N=m.force_fight.threshold_N,
                ff_confirm_s=m.force_fight.confirmation_s, tracking_on=int(m.tracking.enabled),
                tracking_threshold_m=m.tracking.threshold_m, tracking_confirm_s=m.tracking.confirmation_s,
                tracking_alpha=tracking_alpha(position_gain_rad_per_m_s, rig.ema.drivetrain.ratio_m_per_rad,
                                              rig_period_s),
                lvdt_on=int(m.lvdt_resolver.enabled), lvdt_threshold_m=m.lvdt_resolver.threshold_m,
                lvdt_confirm_s=m.lvdt_resolver.confirmation_s, lc_on=int(m.load_cell.enabled),
                lc_threshold_N=m.load_cell.threshold_N, lc_relative=m.load_cell.relative,
                lc_alpha=1.0 - math.exp(-rig_period_s / m.load_cell.filter_s), lc_confirm_s=m.load_cell.confirmation_s,
                lc_gross_threshold_N=m.load_cell.gross_threshold_N, lc_gross_confirm_s=m.load_cell.gross_confirmation_s,
                lc_hold=int(m.load_cell.hold_while_confirming),
                # the nominal drivetrain the load-cell monitor's model runs on (what the rig computer knows)
                lc_ratio_m_per_rad=dr.ratio_m_per_rad, lc_inertia_kg_m2=rig.ema.motor.rotor_inertia_kg_m2,
                lc_torque_per_amp_N_m_per_A=1.5 * rig.ema.motor.torque_constant_V_s_per_rad,
                **dict(zip(("lc_coulomb_N_m", "lc_drive_loss", "lc_back_loss"),
                           friction_losses(dr) if dr.friction else (0.0, 0.0, 0.0))),
                lc_stiction_speed_rad_s=dr.stiction_speed_rad_s,
                passivation_mode=MOTOR_SHORT if m.passivation == "damping" else MOTOR_OPEN, rig_period_s=rig_period_s,
                reduced_set_on=int(m.reduced_set_compensation),
                correction_fade=math.exp(-rig_period_s / m.compensation_fade_s) if m.compensation_fade_s > 0 else 0.0)
