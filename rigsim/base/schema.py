"""The one strict base of every validated record (rig parameters, scenarios, sweeps, calibration files)."""

from __future__ import annotations

from functools import cached_property

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class Strict(BaseModel):
    """Frozen, no unknown keys; strict: no ``"0.05"`` for a number, no ``"yes"`` for a switch; finite:
    no NaN or inf anywhere. ``cached_property`` members are allowed (derived values)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False,
                              ignored_types=(cached_property,))


class UserObject(Strict):
    """A user's importable ``module:object`` factory, called with the rig context and ``settings``."""

    object: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_.]*:[A-Za-z_][A-Za-z0-9_.]*$")
    settings: dict[str, Any] = Field(default_factory=dict)
