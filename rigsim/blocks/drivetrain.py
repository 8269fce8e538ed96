"""The EMA's drivetrain and load path laws: the ball screw's lead error and the compliant links.

Each law is written once here and called by the compiled rig loop, the ground-truth model
(:mod:`rigsim.model.truth`), the model helpers and the tests alike.

- Lead error of the ball screw: for a nut travel s = r·φ the rod sits e(s) off the nominal screw,

      e(s) = ε·s + A·sin(2π·s / lead)        (ε: cumulative lead deviation, A: once per screw turn)

  applied each physics step as the nut's offset through the gearbox stiffness: k_GB·e on the rod and
  −r·k_GB·e on the rotor (:func:`lead_error_m`).
- Compliant link (a tendon spring with an optional dead band, the attachment's clearance): force
  positive in compression, the same law as MuJoCo's passive tendon force,

      F = −k·(L − high) above the band, −k·(L − low) below it, 0 inside; minus d·V   (:func:`link_force_N`).

- Dry friction of gear and screw, lumped on the motor joint as MuJoCo's friction loss (a constraint:
  it holds exactly while the drive torque stays inside ±T_f and slips at T_f; rigsim enables MuJoCo's
  noslip solver so that the hold does not creep). Its level each physics step, from the screw's axial
  load F (the gearbox spring) and the motor torque τ (:func:`friction_torque_N_m`):

      T_f = s · (T_c + λ · r·|F|),   λ = 1/η_d − 1 (the motor drives the load)  or  1 − η_b (back-driven)

  so that driving takes τ = r·F/η_d and holding back a back-driving load τ = r·F·η_b (efficiencies of
  gear and screw in series, η_b = 2 − 1/η per stage); s = the stiction ratio below the stiction speed
  (breakaway), 1 above it. Which way power flows: sign(τ·ω) when moving; at rest |τ| >= r·|F|
  (the motor would win: driving) or not.

Parameters per EMA (:data:`DRIVETRAIN_PARAMETERS`): the gearbox stiffness, the lead error and the
surface link's stiffness, damping and dead band, as built into the MuJoCo model.
"""

from __future__ import annotations

import numpy as np

from rigsim.base.jit import kernel
from rigsim.base.records import Record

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
    "friction_on": "1: dry friction of gear and screw on the motor joint",
    "coulomb_torque_N_m": "T_c: load-independent drag at the motor",
    "drive_loss": "1/η_d − 1: friction over load torque, the motor driving",
    "back_loss": "1 − η_b: friction over load torque, back-driven",
    "stiction_ratio": "s: breakaway over sliding friction",
    "stiction_speed_rad_s": "motor speed below which the breakaway level holds",
}, integers=("friction_on",))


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


def friction_losses(dr) -> tuple[float, float, float]:
    """A drivetrain's dry friction from its parameters (``rig.ema.drivetrain``): (Coulomb drag T_c [N·m],
    the driving loss 1/η_d − 1, the back-driving loss 1 − η_b) of :func:`friction_torque_N_m`."""
    return dr.coulomb_torque_N_m, 1.0 / dr.driving_efficiency - 1.0, 1.0 - dr.backdriving_efficiency


@kernel
def friction_torque_N_m(p, motor_torque_N_m, speed_rad_s, screw_force_N):
    """T_f [N·m]: the level of the drivetrain's dry friction at the motor (see the module docstring).
    ``p``: a row of :data:`DRIVETRAIN_PARAMETERS`."""
    load = p.ratio_m_per_rad * abs(screw_force_N)
    if abs(speed_rad_s) > p.stiction_speed_rad_s:
        driving = motor_torque_N_m * speed_rad_s > 0.0
        level = 1.0
    else:
        driving = abs(motor_torque_N_m) >= load
        level = p.stiction_ratio
    return level * (p.coulomb_torque_N_m + (p.drive_loss if driving else p.back_loss) * load)


def lead_error_of(nut_travel_m, p) -> np.ndarray:
    """:func:`lead_error_m` with the values of one :data:`DRIVETRAIN_PARAMETERS` row, vectorised."""
    return lead_error_m(np.asarray(nut_travel_m, float), float(p["lead_error_per_m"]),
                        float(p["lead_error_periodic_m"]), float(p["lead_wavenumber_rad_per_m"]))
