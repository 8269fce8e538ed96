"""The EMA's drivetrain and load path laws: the ball screw's lead error and the compliant links.

Each law is written once here and called by the compiled rig loop, the ground-truth model
(:mod:`rigsim.truth`), the model helpers and the tests alike.

- Lead error of the ball screw: for a nut travel s = r·φ the rod sits e(s) off the nominal screw,

      e(s) = ε·s + A·sin(2π·s / lead)        (ε: cumulative lead deviation, A: once per screw turn)

  applied each physics step as the nut's offset through the gearbox stiffness: k_GB·e on the rod and
  −r·k_GB·e on the rotor (:func:`lead_error_m`).
- Compliant link (a tendon spring with an optional dead band, the attachment's clearance): force
  positive in compression, the same law as MuJoCo's passive tendon force,

      F = −k·(L − high) above the band, −k·(L − low) below it, 0 inside; minus d·V   (:func:`link_force_N`).

Parameters per EMA (:data:`DRIVETRAIN_PARAMETERS`): the gearbox stiffness, the lead error and the
surface link's stiffness, damping and dead band, as built into the MuJoCo model.
"""

from __future__ import annotations

import numpy as np

from .jit import kernel
from .records import Record

DRIVETRAIN_PARAMETERS = Record("drivetrain parameters", {
    "ratio_m_per_rad": "r = lead / (2 pi i): rod travel per motor radian",
    "gearbox_stiffness_N_per_m": "k_GB seen at the rod (the lead error acts through it)",
    "lead_error_per_m": "epsilon: cumulative lead deviation (the nut travels (1 + epsilon) x the nominal lead)",
    "lead_error_periodic_m": "A: amplitude of the once-per-screw-turn lead error",
    "lead_wavenumber_rad_per_m": "2 pi / screw lead",
    "link_stiffness_N_per_m": "k_s of the surface link (Eq. 16 beam, mismatch applied)",
    "link_damping_N_s_per_m": "damping of the surface link",
    "link_low_m": "lower end of the link's dead band (length) [m]",
    "link_high_m": "upper end of the link's dead band (length) [m]",
})


@kernel
def lead_error_m(nut_travel_m, lead_error_per_m, lead_error_periodic_m, lead_wavenumber_rad_per_m):
    """e(s) [m]: the rod's deviation from the nominal screw for a nut travel s (scalars or arrays)."""
    return lead_error_per_m * nut_travel_m + lead_error_periodic_m * np.sin(lead_wavenumber_rad_per_m * nut_travel_m)


@kernel
def link_force_N(length_m, velocity_m_s, stiffness_N_per_m, damping_N_s_per_m, low_m, high_m):
    """Force [N] carried by a dead-band tendon spring, positive when it pushes (compression)."""
    if length_m > high_m:
        spring = stiffness_N_per_m * (high_m - length_m)
    elif length_m < low_m:
        spring = stiffness_N_per_m * (low_m - length_m)
    else:
        spring = 0.0
    return spring - damping_N_s_per_m * velocity_m_s


def lead_error_of(nut_travel_m, p) -> np.ndarray:
    """:func:`lead_error_m` with the values of one :data:`DRIVETRAIN_PARAMETERS` row, vectorised."""
    return lead_error_m(np.asarray(nut_travel_m, float), float(p["lead_error_per_m"]),
                        float(p["lead_error_periodic_m"]), float(p["lead_wavenumber_rad_per_m"]))
