"""The imperfections a scenario injects into each EMA, with their ground truth (the red disturbances of Fig. 1)."""

from __future__ import annotations

from pydantic import Field, NonNegativeFloat, PositiveFloat

from rigsim.base.schema import Strict


class EmaImperfections(Strict):
    """Deviations of one EMA from the nominal rig (the red disturbances of Fig. 1).

    Sensor errors: the LVDT reads (1 + lvdt_gain_error) * x_rod + lvdt_offset_m; the load cell reads
    (1 + load_cell_gain_error) * F + load_cell_offset_N. Ball-screw lead error: the rod sits at
    s + e(s) for a nut travel s = r * motor angle, e(s) = lead_error_per_m * s
    + lead_error_periodic_m * sin(2 pi s / lead); it reaches the output when the position loop runs
    on the resolver (``rig.sensors.position_feedback = "resolver"``), not on the LVDT. Clearances are the full play of the
    attachment (a dead band of that width). ``*_scale`` factors multiply this EMA's nominal value.
    """

    lvdt_offset_m: float = 0.0
    lvdt_gain_error: float = Field(0.0, gt=-0.5, lt=0.5)
    load_cell_offset_N: float = 0.0
    load_cell_gain_error: float = Field(0.0, gt=-0.5, lt=0.5)
    lead_error_per_m: float = Field(0.0, gt=-0.01, lt=0.01, description=(
        "cumulative ball-screw lead deviation: the nut travels (1 + this) x the nominal lead per turn"))
    lead_error_periodic_m: NonNegativeFloat = Field(0.0, le=1e-4, description=(
        "amplitude of the once-per-screw-turn lead error (period = screw lead) [m]"))
    surface_clearance_m: NonNegativeFloat = Field(0.0, le=0.005)
    structure_clearance_m: NonNegativeFloat = Field(0.0, le=0.005)
    resistance_scale: PositiveFloat = 1.0
    inductance_scale: PositiveFloat = 1.0
    torque_constant_scale: PositiveFloat = 1.0
    rotor_inertia_scale: PositiveFloat = 1.0
    surface_stiffness_scale: PositiveFloat = 1.0
    structure_stiffness_scale: PositiveFloat = 1.0
    gearbox_stiffness_scale: PositiveFloat = 1.0
    control_gain_scale: PositiveFloat = 1.0
    saturation_scale: NonNegativeFloat = Field(1.0, le=3.0, description=(
        "scales this motor's saturation (its k_t and L drops at the current limit)"))
    cogging_scale: NonNegativeFloat = Field(1.0, le=5.0, description="scales this motor's cogging torque amplitude")
    cogging_phase_rad: float = Field(0.0, ge=-7.0, le=7.0, description=(
        "phase of this motor's cogging pattern (how its rotor sits against the screw after assembly)"))
    friction_scale: NonNegativeFloat = Field(1.0, le=5.0, description=(
        "scales this EMA's dry friction (its Coulomb drag and its efficiency losses 1/η_d − 1, 1 − η_b)"))


class Imperfections(Strict):
    """Per-EMA imperfections, ``ema1`` .. ``ema4`` (only those of EMAs the rig has: ``rig.ema_count``)."""

    ema1: EmaImperfections = EmaImperfections()
    ema2: EmaImperfections = EmaImperfections()
    ema3: EmaImperfections = EmaImperfections()
    ema4: EmaImperfections = EmaImperfections()

    def of(self, ema: str) -> EmaImperfections:
        return getattr(self, ema)
