"""Scenario files: a typed, validated TOML schema.

A scenario names what is simulated: duration, seed, rig parameter overrides, the rod position and
hinge-moment trajectories, the injected imperfections (with their ground truth), sensor noise on/off
and the log rate. Unknown keys and non-physical values are errors naming the file and the field.
``--set key=value`` overrides use dotted keys (``--set imperfections.ema1.lvdt_offset_m=2e-5``).
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, NonNegativeFloat, NonNegativeInt, PositiveFloat, ValidationError, model_validator

from .errors import ScenarioError
from .params import RigParameters, load_rig
from .trajectory import Constant, Trajectory

REPO_ROOT = Path(__file__).resolve().parent.parent
SCENARIO_DIR = REPO_ROOT / "scenarios"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EmaImperfections(_Strict):
    """Deviations of one EMA from the nominal rig (the red disturbances of Fig. 1).

    Sensor errors: the LVDT reads (1 + lvdt_gain_error) * x_rod + lvdt_offset_m; the load cell reads
    (1 + load_cell_gain_error) * F + load_cell_offset_N. Clearances are the full play of the
    attachment (a dead band of that width). ``*_scale`` factors multiply this EMA's nominal value.
    """

    lvdt_offset_m: float = 0.0
    lvdt_gain_error: float = Field(0.0, gt=-0.5, lt=0.5)
    load_cell_offset_N: float = 0.0
    load_cell_gain_error: float = Field(0.0, gt=-0.5, lt=0.5)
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


class Imperfections(_Strict):
    ema1: EmaImperfections = EmaImperfections()
    ema2: EmaImperfections = EmaImperfections()


class SensorOptions(_Strict):
    noise: bool = Field(True, description="random sensor noise on (seeded from the scenario seed)")
    quantization: bool = True


class FeedbackSettings(_Strict):
    """The force-fight PI feedback (Chapter 3.1): LQ output-regulator weights of Eq. 13 or explicit gains.

    Weights (SI): ρ1 on ΔF² [1/N²] (dynamic force fight), ρ2 on (∫ΔF)² [1/(N*s)²] (static force fight),
    ρ3 on Δx*² [1/m²] (robustness, control effort). Explicit gains, when both are given, replace the
    design. The correction Δx* goes +split_ema1*Δx* to EMA 1's and -(1-split_ema1)*Δx* to EMA 2's
    position reference (0.5: the mean position, hence the surface, is left alone).
    """

    enabled: bool = False
    rho_dynamic_per_N2: PositiveFloat = 1.0e-6
    rho_static_per_N2_s2: PositiveFloat = 1.0e-4
    rho_effort_per_m2: PositiveFloat = 1.0e7
    proportional_gain_m_per_N: PositiveFloat | None = None
    integral_gain_m_per_N_s: PositiveFloat | None = None
    correction_limit_m: PositiveFloat = Field(5.0e-4, le=0.01, description="|Δx*| limit [m]; integrator clamps there")
    split_ema1: float = Field(0.5, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _gains_paired(self) -> "FeedbackSettings":
        if (self.proportional_gain_m_per_N is None) != (self.integral_gain_m_per_N_s is None):
            raise ValueError("give both proportional_gain_m_per_N and integral_gain_m_per_N_s, or neither")
        return self


class ControllerSettings(_Strict):
    feedback: FeedbackSettings = FeedbackSettings()
    force_fight_reference: Trajectory = Field(default_factory=Constant,
                                              description="ΔF* = F_1 - F_2 demanded of the feedback [N]")


class Scenario(_Strict):
    """One simulated experiment on the rig."""

    name: str
    description: str = ""
    duration_s: PositiveFloat = Field(description="simulated time [s]")
    seed: NonNegativeInt = 0
    log_rate_Hz: PositiveFloat = Field(1000.0, description="rate of the logged signals [Hz]")
    rig: dict[str, Any] = Field(default_factory=dict, description="overrides of the default rig parameters")
    position: Trajectory = Field(default_factory=Constant, description="common rod position reference x*_rod [m]")
    hinge_moment: Trajectory = Field(default_factory=Constant, description="hinge moment T_h [N*m], + drives delta +")
    position_difference: Trajectory = Field(
        default_factory=Constant,
        description="Δx*_rod [m] added as +Δ/2 to EMA 1's and -Δ/2 to EMA 2's position reference (open-loop test input)")
    imperfections: Imperfections = Imperfections()
    sensors: SensorOptions = SensorOptions()
    controllers: ControllerSettings = ControllerSettings()

    @model_validator(mode="after")
    def _rig_valid(self) -> "Scenario":
        try:
            load_rig(self.rig)
        except ValidationError as exc:
            raise ValueError("rig: " + _format_errors(exc, prefix="rig")) from None
        return self

    def rig_parameters(self) -> RigParameters:
        return load_rig(self.rig)

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json", exclude_none=True)


def _format_errors(exc: ValidationError, prefix: str = "") -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if not (isinstance(p, str) and p in _UNION_TAGS))
        if prefix:
            loc = f"{prefix}.{loc}" if loc else prefix
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown field"
        parts.append(f"field '{loc}': {msg}")
    return "; ".join(parts)


_UNION_TAGS = {"constant", "step", "piecewise_linear", "sine", "chirp", "sum"}


def parse_override(item: str) -> tuple[list[str], Any]:
    """``a.b.c=value`` -> (['a','b','c'], value); value parsed as a TOML value, else a string."""
    if "=" not in item:
        raise ScenarioError(f"--set {item!r}: expected key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ScenarioError(f"--set {item!r}: malformed key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    import copy

    data = copy.deepcopy(data)
    for item in overrides:
        path, value = parse_override(item)
        node = data
        for part in path[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ScenarioError(f"--set {item!r}: '{part}' is not a table")
            node = nxt
        node[path[-1]] = value
    return data


def scenario_from_dict(data: dict[str, Any], source: str = "<scenario>") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(f"{source}: {_format_errors(exc)}") from None
    except ValueError as exc:  # raised by our own validators outside pydantic's wrapping
        raise ScenarioError(f"{source}: {exc}") from None


def read_scenario_dict(path: str | Path) -> dict[str, Any]:
    path = resolve_scenario_path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror}") from None


def load_scenario(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    """Read, override and validate a scenario file."""
    path = resolve_scenario_path(path)
    data = apply_overrides(read_scenario_dict(path), overrides or [])
    return scenario_from_dict(data, source=str(path))


def resolve_scenario_path(path: str | Path) -> Path:
    """A path as given, or the name of a shipped scenario (``uncompensated``)."""
    p = Path(path)
    if p.exists():
        return p
    shipped = SCENARIO_DIR / (p.name if p.suffix == ".toml" else f"{p.name}.toml")
    if shipped.exists():
        return shipped
    raise ScenarioError(f"{path}: no such scenario file (shipped: {', '.join(shipped_scenarios())})")


def shipped_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))
