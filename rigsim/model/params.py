"""The rig parameter set: validated, frozen data with SI units in the field names.

The default set lives in ``rigsim/data/default_rig.toml`` with a source or reason for each value.
A scenario's ``[rig]`` table overrides any field (nested tables, same names). Every number used by
the MJCF model (:mod:`rigsim.model.mjcf`), the controllers (:mod:`rigsim.blocks.cascade`) and the linear models
(:mod:`rigsim.model.linear`) comes from one :class:`RigParameters` instance.
"""

from __future__ import annotations

import copy
import math
import tomllib
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, PositiveFloat, NonNegativeFloat, PositiveInt, model_validator

from rigsim.base.schema import Strict
from rigsim.blocks import beam

DEFAULT_RIG_FILE = Path(__file__).resolve().parents[1] / "data" / "default_rig.toml"





class BeamSpring(Strict):
    """Steel beam spring element clamped at both ends, loaded at the centre (Eq. 16)."""

    youngs_modulus_Pa: PositiveFloat = beam.STEEL_YOUNGS_MODULUS_PA
    length_m: PositiveFloat
    width_m: PositiveFloat
    depth_m: PositiveFloat

    @model_validator(mode="after")
    def _slender(self) -> "BeamSpring":
        if not beam.slenderness_ok(self.length_m, self.depth_m):
            raise ValueError(f"depth_m / length_m = {self.depth_m / self.length_m:.3f} exceeds "
                             f"{beam.MAX_DEPTH_TO_LENGTH}: Eq. 16 (slender beam) does not hold")
        return self

    @property
    def stiffness_N_per_m(self) -> float:
        return beam.beam_stiffness_N_per_m(self.youngs_modulus_Pa, self.length_m, self.width_m, self.depth_m)


class Attachment(Strict):
    """A compliant attachment (k_h to the structure or k_s to the surface).

    Give either ``stiffness_N_per_m`` or ``beam`` (the spring element's dimensions, Eq. 16).
    """

    stiffness_N_per_m: PositiveFloat | None = None
    beam: BeamSpring | None = None
    damping_N_s_per_m: NonNegativeFloat = 0.0

    @model_validator(mode="after")
    def _one_source(self) -> "Attachment":
        if (self.stiffness_N_per_m is None) == (self.beam is None):
            raise ValueError("give exactly one of stiffness_N_per_m or beam")
        return self

    @property
    def stiffness(self) -> float:
        """Stiffness [N/m], from the value or from the beam (Eq. 16)."""
        return self.stiffness_N_per_m if self.beam is None else self.beam.stiffness_N_per_m


class Surface(Strict):
    inertia_kg_m2: PositiveFloat = Field(description="J_s, aileron + disk inertia about the hinge")
    lever_arm_m: PositiveFloat = Field(description="l, hinge lever arm of the EMA horns")
    ema_lever_arms_m: list[PositiveFloat] | None = Field(None, description=(
        "each EMA's own horn lever arm [m], one per EMA, when an installation's differ (None: every EMA "
        "at lever_arm_m). The rig computer knows them: it scales each EMA's stroke reference by its "
        "lever arm over lever_arm_m, so that the scenario's position is the stroke at lever_arm_m"))
    hinge_damping_N_m_s_per_rad: NonNegativeFloat
    link_length_m: PositiveFloat
    mass_kg: PositiveFloat


class Motor(Strict):
    """PMSM in the d,q frame with I_d = 0 (Eq. 2-3)."""

    pole_pairs: PositiveInt
    pm_flux_Wb: PositiveFloat
    resistance_ohm: PositiveFloat
    inductance_q_H: PositiveFloat
    rotor_inertia_kg_m2: PositiveFloat
    current_max_A: PositiveFloat
    bus_voltage_V: PositiveFloat
    viscous_friction_N_m_s_per_rad: NonNegativeFloat
    cogging_torque_N_m: NonNegativeFloat = Field(0.0, description="cogging torque amplitude (0: none)")
    saturation_knee_A: PositiveFloat = Field(20.0, description="|i| above which k_t and L fall (with the d axis)")
    torque_constant_drop_at_max: float = Field(0.0, ge=0.0, lt=0.5, description="k_t lost at current_max_A")
    inductance_drop_at_max: float = Field(0.0, ge=0.0, lt=0.8, description="L lost at current_max_A")
    dead_time_s: NonNegativeFloat = Field(0.0, le=1e-5, description="inverter dead time per switching edge (0: none)")
    damping_resistance_ohm: NonNegativeFloat = Field(30.0, le=1.0e4, description=(
        "resistor the windings are shorted through in damping mode (an ECU loss with windings = 'short', a "
        "passivation with monitors.passivation = 'damping'); 0: a dead short"))
    pwm_frequency_Hz: PositiveFloat = Field(10000.0, description="inverter switching frequency (the ECU rate)")
    cogging_periods_per_rev: PositiveInt = Field(24, description="lcm(slots, poles): 24 for 12 slots, 8 poles")
    d_axis: bool = Field(True, description="the d axis with its PI (I_d* = 0), the ω·L cross-coupling and the "
                                           "voltage circle |v_dq| (false: Eq. 2's q axis alone, |V_q| limited)")

    @model_validator(mode="after")
    def _saturation(self) -> "Motor":
        if (self.torque_constant_drop_at_max or self.inductance_drop_at_max) and not self.d_axis:
            raise ValueError("field 'torque_constant_drop_at_max' / 'inductance_drop_at_max': saturation is modelled "
                             "with the d axis (d_axis = true)")
        if self.saturation_knee_A >= self.current_max_A and (self.torque_constant_drop_at_max
                                                             or self.inductance_drop_at_max):
            raise ValueError(f"field 'saturation_knee_A': {self.saturation_knee_A:g} A is not below "
                             f"current_max_A = {self.current_max_A:g} A")
        return self

    @property
    def torque_constant_V_s_per_rad(self) -> float:
        """k_t = P * psi_PM (Eq. 3); the torque is 1.5 * k_t * I_q."""
        return self.pole_pairs * self.pm_flux_Wb

    @property
    def torque_per_amp_N_m_per_A(self) -> float:
        return 1.5 * self.torque_constant_V_s_per_rad

    @property
    def voltage_max_V(self) -> float:
        """|v_dq| limit (|V_q| without the d axis): linear range of space-vector PWM, V_dc / sqrt(3)."""
        return self.bus_voltage_V / math.sqrt(3.0)

    @property
    def electrical_time_constant_s(self) -> float:
        return self.inductance_q_H / self.resistance_ohm


class Drivetrain(Strict):
    """Reduction gear and ball screw lumped into one gearbox (Eq. 4)."""

    gear_ratio: PositiveFloat
    screw_lead_m: PositiveFloat
    stiffness_N_per_m: PositiveFloat = Field(description="k_GB seen at the rod")
    damping_N_s_per_m: NonNegativeFloat = Field(description="d_GB seen at the rod")
    rod_speed_max_m_s: PositiveFloat
    # dry friction of gear and screw (rigsim.blocks.drivetrain.friction_torque_N_m), on the motor joint
    friction: bool = Field(True, description="dry friction of gear and ball screw on (false: viscous only)")
    gear_efficiency: float = Field(0.97, gt=0.5, le=1.0, description="forward (driving) efficiency of the gear")
    screw_efficiency: float = Field(0.93, gt=0.5, le=1.0, description="forward (driving) efficiency of the ball screw")
    coulomb_torque_N_m: NonNegativeFloat = Field(0.05, description="load-independent drag at the motor (nut preload, seals)")
    stiction_ratio: float = Field(1.2, ge=1.0, le=3.0, description="breakaway over sliding friction")
    stiction_speed_rad_s: PositiveFloat = Field(1.0, description="motor speed below which the breakaway level holds")

    @property
    def driving_efficiency(self) -> float:
        """η_d of gear and screw in series, the motor driving the load."""
        return self.gear_efficiency * self.screw_efficiency

    @property
    def backdriving_efficiency(self) -> float:
        """η_b, the load driving the motor: 2 − 1/η per stage (the same friction angle, the power flowing the
        other way through the lead or tooth angle; a stage with η <= 0.5 would self-lock)."""
        return (2.0 - 1.0 / self.gear_efficiency) * (2.0 - 1.0 / self.screw_efficiency)

    @property
    def ratio_m_per_rad(self) -> float:
        """Rod travel per motor radian: lead / (2 pi i)."""
        return self.screw_lead_m / (2.0 * math.pi * self.gear_ratio)


class Ema(Strict):
    housing_mass_kg: PositiveFloat
    rod_mass_kg: PositiveFloat
    rotor_mass_kg: PositiveFloat
    stroke_limit_m: PositiveFloat
    motor: Motor
    drivetrain: Drivetrain

    @model_validator(mode="after")
    def _masses(self) -> "Ema":
        if self.rotor_mass_kg >= self.housing_mass_kg:
            raise ValueError("rotor_mass_kg must be smaller than housing_mass_kg (it is part of it)")
        return self

    @property
    def motor_speed_max_rad_s(self) -> float:
        return self.drivetrain.rod_speed_max_m_s / self.drivetrain.ratio_m_per_rad

    @property
    def stall_force_N(self) -> float:
        """Ideal (loss-free) rod force at the current limit."""
        return self.motor.torque_per_amp_N_m_per_A * self.motor.current_max_A / self.drivetrain.ratio_m_per_rad


class Cascade(Strict):
    """Bandwidths from which the cascade gains are computed (see rigsim.blocks.cascade)."""

    current_bandwidth_Hz: PositiveFloat
    speed_bandwidth_Hz: PositiveFloat
    speed_integral_ratio: PositiveFloat = Field(description="speed crossover / PI zero frequency")
    position_bandwidth_Hz: PositiveFloat
    computation_delay_samples: int = Field(  # a strict int (Literal[0, 1] takes true for 1)
        1, ge=0, le=1, strict=True, description="ECU periods between sampling the currents and applying the voltage computed from them")
    field_weakening: bool = Field(False, description=(
        "I_d* < 0 above base speed (voltage feedback: the d-current demand integrates the margin of the unlimited "
        "voltage demand to voltage_utilisation·V_dc/√3); needs ema.motor.d_axis"))
    field_weakening_bandwidth_Hz: float = Field(100.0, gt=0.0, le=1000.0, description=(
        "α_fw of the field-weakening loop: its gain is k_fw = α_fw/(ω_e,rated·L), ω_e,rated the motor's electrical "
        "speed at ema.drivetrain.rod_speed_max_m_s"))
    voltage_utilisation: float = Field(0.95, gt=0.5, le=1.0, description=(
        "k_u: the share of V_dc/√3 the field weakening holds the voltage demand to (the rest is the current loops' "
        "headroom)"))


class Rates(Strict):
    physics_step_s: PositiveFloat
    ecu_rate_Hz: PositiveFloat
    rig_rate_Hz: PositiveFloat
    bus_latency_s: NonNegativeFloat


class Load(Strict):
    """Hydraulic load actuators on the aileron shaft (slider-crank)."""

    lever_arm_m: PositiveFloat
    connecting_rod_m: PositiveFloat
    force_bandwidth_Hz: PositiveFloat
    force_max_N: PositiveFloat


class Sensors(Strict):
    lvdt_noise_m: NonNegativeFloat
    lvdt_resolution_m: NonNegativeFloat
    load_cell_noise_N: NonNegativeFloat
    load_cell_bandwidth_Hz: PositiveFloat
    resolver_speed_noise_rad_s: NonNegativeFloat
    resolver_resolution_rad: NonNegativeFloat = 1.0e-4
    current_noise_A: NonNegativeFloat
    position_feedback: Literal["lvdt", "resolver"] = Field(
        "lvdt", description="position loop on the LVDT (rod vs housing) or on the motor resolver (r * angle)")


MAX_EMAS = 4


class RigParameters(Strict):
    """The complete nominal rig. Per-EMA deviations are imperfections of the scenario."""

    ema_count: int = Field(2, ge=1, le=MAX_EMAS, description=(
        "EMAs driving the surface in active/active mode (2: the paper's aileron; 3: a rudder-like triplex)"))
    surface: Surface
    structure_attachment: Attachment
    surface_attachment: Attachment
    ema: Ema
    cascade: Cascade
    rates: Rates
    load: Load
    sensors: Sensors

    @model_validator(mode="after")
    def _consistent(self) -> "RigParameters":
        if self.ema.stroke_limit_m >= self.surface.link_length_m:
            raise ValueError("ema.stroke_limit_m must be smaller than surface.link_length_m")
        arms = self.surface.ema_lever_arms_m
        if arms is not None:
            if len(arms) != self.ema_count:
                raise ValueError(f"surface.ema_lever_arms_m lists {len(arms)} lever arms for {self.ema_count} EMAs "
                                 "(ema_count): one per EMA")
            for i, a in enumerate(arms):
                if not 0.5 * self.surface.lever_arm_m <= a <= 2.0 * self.surface.lever_arm_m:
                    raise ValueError(f"surface.ema_lever_arms_m[{i}] = {a} m: within a factor 2 of "
                                     f"surface.lever_arm_m ({self.surface.lever_arm_m} m), the arm the rig is designed on")
        mot = self.ema.motor
        if self.cascade.field_weakening and not mot.d_axis:
            raise ValueError("field 'cascade.field_weakening' acts on the d axis: it needs ema.motor.d_axis = true")
        if self.cascade.field_weakening:  # the flux left at the deepest field weakening, at no load
            flux_Wb = mot.pm_flux_Wb - mot.inductance_q_H * self.field_weakening_current_max_A
            back_emf_V = mot.pole_pairs * flux_Wb * self.ema.motor_speed_max_rad_s
            limit_V = self.cascade.voltage_utilisation * mot.voltage_max_V
            if back_emf_V >= limit_V:
                raise ValueError(f"ema.drivetrain.rod_speed_max_m_s needs a back-EMF of {back_emf_V:.1f} V with the "
                                 f"deepest field weakening (I_d = -{self.field_weakening_current_max_A:.1f} A), beyond "
                                 f"cascade.voltage_utilisation x V_dc/sqrt(3) = {limit_V:.1f} V")
        else:
            back_emf_V = mot.torque_constant_V_s_per_rad * self.ema.motor_speed_max_rad_s
            if back_emf_V >= mot.voltage_max_V:
                raise ValueError(f"ema.drivetrain.rod_speed_max_m_s needs a back-EMF of {back_emf_V:.1f} V, beyond "
                                 f"the voltage limit {mot.voltage_max_V:.1f} V of ema.motor.bus_voltage_V "
                                 "(cascade.field_weakening reaches beyond it)")
        return self

    @property
    def field_weakening_current_max_A(self) -> float:
        """The deepest field weakening, |I_d*| [A]: the current limit, or ψ_PM/L where the stator flux reaches
        zero first (beyond it a more negative I_d only adds loss: the surface-magnet machine's MTPV)."""
        mot = self.ema.motor
        return min(mot.current_max_A, mot.pm_flux_Wb / mot.inductance_q_H)

    @property
    def lever_arms_m(self) -> tuple[float, ...]:
        """Each EMA's horn lever arm [m] (``surface.ema_lever_arms_m``, or ``surface.lever_arm_m`` for all)."""
        arms = self.surface.ema_lever_arms_m
        return tuple(arms) if arms is not None else (self.surface.lever_arm_m,) * self.ema_count

    @property
    def series_stiffness_N_per_m(self) -> float:
        """k_s*k_h/(k_s+k_h): the static force-fight gain of Eq. 10 [N per m of mismatch]."""
        ks, kh = self.surface_attachment.stiffness, self.structure_attachment.stiffness
        return ks * kh / (ks + kh)


def deep_merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Nested dict merge: values of ``override`` replace those of ``base``."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


@lru_cache(maxsize=1)
def _default_rig_data() -> dict[str, Any]:
    with open(DEFAULT_RIG_FILE, "rb") as f:
        return tomllib.load(f)


def default_rig_dict() -> dict[str, Any]:
    """The default rig's parameters as a fresh nested dict (the file parsed once per process: parsing it at
    every validation would dominate a sweep's loading of its points)."""
    return copy.deepcopy(_default_rig_data())


def load_rig(overrides: dict[str, Any] | None = None) -> RigParameters:
    """The default rig with ``overrides`` (nested, same field names) applied and validated."""
    data = default_rig_dict()
    if overrides:
        # An attachment given as a beam replaces the stiffness value, not merges with it.
        for side in ("structure_attachment", "surface_attachment"):
            if "beam" in overrides.get(side, {}):
                data[side] = {k: v for k, v in data[side].items() if k != "stiffness_N_per_m"}
        data = deep_merge(data, overrides)
    return RigParameters.model_validate(data)
