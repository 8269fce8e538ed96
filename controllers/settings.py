"""The scenario tables of rigsim's own controllers, ``[controllers.feedback]`` and ``[controllers.grnn]``.

The ``rigsim.controllers`` entry points name these models (:mod:`rigsim.simulation.registry`); each names
the controller class it builds. Their own module, importing neither numba nor python-control: a scenario
is validated, and bad input refused, before the loop's machinery loads.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, NonNegativeFloat, PositiveFloat, model_validator

from rigsim.base.schema import Strict
from rigsim.simulation.controller import SettingsTable


class FeedbackSettings(SettingsTable):
    """The force-fight PI feedback (Chapter 3.1): LQ output-regulator weights of Eq. 13 or explicit gains.

    Weights (SI): ρ1 on ΔF² [1/N²] (dynamic force fight), ρ2 on (∫ΔF)² [1/(N*s)²] (static force fight),
    ρ3 on Δx*² [1/m²] (robustness, control effort). Explicit gains, when both are given, replace the
    design. The rig computer distributes the correction Δx* to the EMAs (``controllers.split_ema1``).
    """

    controller: ClassVar[str] = "rigsim.controllers.runtime.force_fight_pi:ForceFightPI"

    rho_dynamic_per_N2: PositiveFloat = 1.0e-6
    rho_static_per_N2_s2: PositiveFloat = 1.0e-4
    rho_effort_per_m2: PositiveFloat = 1.0e7
    proportional_gain_m_per_N: PositiveFloat | None = None
    integral_gain_m_per_N_s: PositiveFloat | None = None
    correction_limit_m: PositiveFloat = Field(5.0e-4, le=0.01, description="|Δx*| limit [m]; integrator clamps there")
    # the loop as run (bus latency, half a rig period, load-cell filter) below these margins is a warning
    # (console, metrics.json); the rule of thumb of the README: 6 dB and 45 deg
    min_gain_margin_dB: float = Field(6.0, ge=0.0, le=60.0)
    min_phase_margin_deg: float = Field(45.0, ge=0.0, le=90.0)
    # a design unstable at the rig's latency is refused (exit 2) unless this is true (to study the instability)
    allow_unstable: bool = False
    # the drivetrain's dry friction in the design model: its describing function at this operating point
    # (rigsim.controllers.design.friction); the defaults are the chirp's, a 2 kN force-fight sweep under a
    # 2 kN*m lifting moment (8.33 kN per EMA)
    friction_in_design: bool = Field(False, description=(
        "design the PI on the difference model with the dry friction's describing function at the "
        "operating point below (false: on the frictionless model of Eq. 9; the margins with friction are "
        "reported either way)"))
    design_force_fight_amplitude_N: PositiveFloat = Field(2000.0, le=1.0e5, description=(
        "the force-fight amplitude at which the dry friction is linearised [N]"))
    design_rod_load_N: NonNegativeFloat = Field(8333.0, le=1.0e6, description=(
        "the steady rod load per EMA at which it is linearised [N] (its level grows with the load)"))

    @model_validator(mode="after")
    def _gains_paired(self) -> "FeedbackSettings":
        if (self.proportional_gain_m_per_N is None) != (self.integral_gain_m_per_N_s is None):
            raise ValueError("give both proportional_gain_m_per_N and integral_gain_m_per_N_s, or neither")
        return self


class GrnnInputSettings(Strict):
    """One network input: ``force`` = mean load-cell force [N] (compression +), ``stroke`` = mean of the
    rod positions the position loops measure (LVDT, or r * resolver angle) [m], ``speed`` = mean rod speed from the resolvers [m/s]. ``range``: |q| mapped to [-1, 1];
    ``centre_exponent`` p > 1 concentrates the centres around 0 (at range*sign(s)|s|^p, s even in [-1, 1])."""

    name: Literal["force", "stroke", "speed"]
    range: PositiveFloat
    centre_exponent: float = Field(1.0, ge=1.0, le=4.0)


def _default_grnn_inputs() -> list[GrnnInputSettings]:
    # force range: 12 kN covers the default load (T_h up to 2.4 kN*m is 10 kN per EMA at l = 0.12 m);
    # exponent 2 puts the centres at 0, +-1.33, +-5.33, +-12 kN: steep backlash around F = 0.
    return [GrnnInputSettings(name="force", range=12000.0, centre_exponent=2.0),
            GrnnInputSettings(name="stroke", range=0.05)]


class GrnnSettings(SettingsTable):
    """The scenario table ``[controllers.grnn]``: the GRNN feedforward (Chapter 3.2) and its online learning (Fig. 7, Eq. 15)."""

    controller: ClassVar[str] = "rigsim.controllers.runtime.feedforward:GrnnFeedforward"
    path_fields: ClassVar[tuple[str, ...]] = ("initial_weights",)

    learning: bool = Field(True, description="online learning on; off plays back the initial weights frozen")
    learning_rate_per_s: PositiveFloat = Field(50.0, le=1000.0, description="η [1/s]")
    learning_gain: Literal["least_squares", "normalised"] = Field(
        "least_squares", description="recursive least squares (gain P from η·T·I, falling as each direction of the "
                                     "weights is excited) or the constant normalised step η·T")
    learning_law: Literal["augmented", "filtered"] = Field(
        "augmented", description="augmented error (stable at any η·T < 2) or the plain error e on the filtered activations")
    inputs: list[GrnnInputSettings] = Field(default_factory=_default_grnn_inputs, min_length=1, max_length=3)
    centres_per_input: int = Field(7, ge=2, le=15)
    width: PositiveFloat = Field(0.6, le=5.0, description="Gaussian σ as a fraction of the centre spacing")
    weight_limit_m: PositiveFloat = Field(5.0e-4, le=0.01, description="projection bound |Θ_i| [m]")
    leakage_per_s: NonNegativeFloat = Field(0.0, description="pull toward the initial weights [1/s]")
    initial_weights: str | None = Field(None, description="JSON weights file (rigsim-grnn-1), relative to the file "
                                                          "that names it (--set: to the working directory)")
    observer_disturbance_m: PositiveFloat = Field(1.0e-6, description="Kalman design of L_ff: input disturbance per rig tick [m]")
    weights_log_rate_Hz: PositiveFloat = Field(20.0, description="rate of the logged weight trajectories [Hz]")

    @model_validator(mode="after")
    def _distinct_inputs(self) -> "GrnnSettings":
        names = [i.name for i in self.inputs]
        if len(set(names)) != len(names):
            raise ValueError(f"inputs: each input at most once (got {names})")
        return self
