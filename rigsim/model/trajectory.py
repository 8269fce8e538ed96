"""Reference trajectories of a scenario: rod position [m], hinge moment [N*m], force-fight reference [N].

Each kind is a small validated model with ``evaluate(t_s) -> values`` (vectorised over a numpy array
of times). The simulator evaluates a trajectory once, on the grid of the loop that uses it.
Kinds: ``constant``, ``step``, ``piecewise_linear``, ``sine``, ``chirp``, ``sum``.
"""

from __future__ import annotations

from typing import Annotated, Literal, Union

import numpy as np

from rigsim.base.schema import Strict

from pydantic import Field, NonNegativeFloat, PositiveFloat, model_validator





class Constant(Strict):
    kind: Literal["constant"] = "constant"
    value: float = 0.0

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        return np.full_like(t_s, self.value, dtype=float)


class Step(Strict):
    kind: Literal["step"]
    time_s: NonNegativeFloat
    before: float = 0.0
    after: float

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        return np.where(t_s < self.time_s, self.before, self.after).astype(float)


class PiecewiseLinear(Strict):
    """Linear interpolation between (times_s, values); held constant outside."""

    kind: Literal["piecewise_linear"]
    times_s: list[float]
    values: list[float]

    @model_validator(mode="after")
    def _check(self) -> "PiecewiseLinear":
        if len(self.times_s) != len(self.values) or len(self.times_s) < 1:
            raise ValueError("times_s and values must have the same, non-zero length")
        if any(b < a for a, b in zip(self.times_s, self.times_s[1:])):
            raise ValueError("times_s must be non-decreasing")
        return self

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        return np.interp(t_s, self.times_s, self.values)


class Sine(Strict):
    kind: Literal["sine"]
    amplitude: float
    frequency_Hz: PositiveFloat
    offset: float = 0.0
    phase_deg: float = 0.0
    start_s: NonNegativeFloat = 0.0

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        tau = np.maximum(t_s - self.start_s, 0.0)
        y = self.amplitude * np.sin(2 * np.pi * self.frequency_Hz * tau + np.radians(self.phase_deg))
        return self.offset + np.where(t_s >= self.start_s, y, 0.0)


class Chirp(Strict):
    """Sine sweep from start_frequency_Hz to end_frequency_Hz over duration_s (linear or logarithmic)."""

    kind: Literal["chirp"]
    amplitude: float
    start_frequency_Hz: PositiveFloat
    end_frequency_Hz: PositiveFloat
    start_s: NonNegativeFloat = 0.0
    duration_s: PositiveFloat
    sweep: Literal["linear", "logarithmic"] = "logarithmic"
    offset: float = 0.0

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        tau = np.clip(t_s - self.start_s, 0.0, self.duration_s)
        f0, f1, T = self.start_frequency_Hz, self.end_frequency_Hz, self.duration_s
        if self.sweep == "linear" or f0 == f1:
            phase = 2 * np.pi * (f0 * tau + 0.5 * (f1 - f0) / T * tau**2)
        else:
            k = (f1 / f0) ** (1.0 / T)
            phase = 2 * np.pi * f0 * (k**tau - 1.0) / np.log(k)
        active = (t_s >= self.start_s) & (t_s <= self.start_s + T)
        return self.offset + np.where(active, self.amplitude * np.sin(phase), 0.0)


class Sum(Strict):
    kind: Literal["sum"]
    terms: list["Trajectory"]

    def evaluate(self, t_s: np.ndarray) -> np.ndarray:
        out = np.zeros_like(t_s, dtype=float)
        for term in self.terms:
            out = out + term.evaluate(t_s)
        return out


Trajectory = Annotated[Union[Constant, Step, PiecewiseLinear, Sine, Chirp, Sum], Field(discriminator="kind")]
Sum.model_rebuild()
