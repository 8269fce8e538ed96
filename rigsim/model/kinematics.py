"""The hinge's kinematics: an EMA's stroke and the surface deflection it holds, through its horn and link.

The horn pin of an EMA with lever arm l sits at (l·sin δ, l·cos δ) when the surface has turned by δ;
its rod end moves on the EMA's line at the height l, and the link between them has length L. With the
link at its length (no force), the rod end is at x_e = l·sin δ − √(L² − (l·(1 − cos δ))²) and the stroke
from its zero-deflection position is

    s(δ; l) = l·sin δ − √(L² − l²·(1 − cos δ)²) + L,

≈ l·δ for small δ. The rig computer maps the scenario's stroke (that of an EMA at the rig's lever arm
``surface.lever_arm_m``) to each EMA's own with it: the deflection that stroke means, then the stroke of
that deflection at the EMA's own lever arm.
"""

from __future__ import annotations

import numpy as np


def stroke_m(deflection_rad, lever_arm_m: float, link_length_m: float):
    """s(δ; l) [m] of the module docstring (vectorised)."""
    d = np.asarray(deflection_rad, dtype=float)
    drop = lever_arm_m * (1.0 - np.cos(d))
    return lever_arm_m * np.sin(d) - np.sqrt(link_length_m ** 2 - drop ** 2) + link_length_m


def stroke_slope_m_per_rad(deflection_rad, lever_arm_m: float, link_length_m: float):
    """ds/dδ [m/rad]: how far the horn pin moves the rod end per radian at δ (the EMA's effective lever
    arm there; its force's moment about the hinge is F·ds/dδ)."""
    d = np.asarray(deflection_rad, dtype=float)
    drop = lever_arm_m * (1.0 - np.cos(d))
    return lever_arm_m * np.cos(d) + drop * lever_arm_m * np.sin(d) / np.sqrt(link_length_m ** 2 - drop ** 2)


def deflection_rad(stroke, lever_arm_m: float, link_length_m: float):
    """δ [rad] with s(δ; l) = ``stroke`` (vectorised Newton from δ = asin(s/l); s is monotone on the
    EMAs' stroke range)."""
    s = np.asarray(stroke, dtype=float)
    d = np.arcsin(np.clip(s / lever_arm_m, -0.99, 0.99))
    for _ in range(30):
        step = (stroke_m(d, lever_arm_m, link_length_m) - s) / stroke_slope_m_per_rad(d, lever_arm_m, link_length_m)
        d = d - step
        if np.all(np.abs(step) < 1e-15):
            break
    return d


def stroke_at_arm(stroke, from_arm_m: float, to_arm_m: float, link_length_m: float):
    """The stroke [m] that holds the deflection ``stroke`` holds at ``from_arm_m``, at ``to_arm_m``
    (unchanged when the arms are equal)."""
    if to_arm_m == from_arm_m:
        return np.asarray(stroke, dtype=float)
    return stroke_m(deflection_rad(stroke, from_arm_m, link_length_m), to_arm_m, link_length_m)
