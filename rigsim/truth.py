"""Ground truth the simulator knows and the physical rig does not: the position mismatch it injected.

The output position of EMA i (where its load path holds the horn pin), for a position reference
x*_rod, carrying the force F (compression +), at steady state under its own position loop:

- position loop on the LVDT (default):
      p_i(x*, F) = (x* - o_i) / (1 + g_i)  -  F / k_i  -  (c_i / 2) * sign(F)
  the loop drives the *measured* position to x* (LVDT offset o_i, gain error g_i); the gearbox
  compliance and the ball-screw lead error are inside the loop and cause no static mismatch;
- position loop on the motor resolver (``rig.sensors.position_feedback = "resolver"``):
      p_i(x*, F) = x* + e_i(x*)  -  F / k_GB,i  -  F / k_i  -  (c_i / 2) * sign(F)
  the loop drives the nut travel r*φ to x*; the lead error e_i(s) = ε_i*s + A_i*sin(2π s/lead) and
  the gearbox compliance reach the output, the LVDT errors do not;

with k_i = k_s,i*k_h,i/(k_s,i + k_h,i) the series attachment stiffness of this EMA (Eq. 10) and
c_i = surface + structure clearance, taken up in the direction of the force. Only differences between
the two EMAs make a mismatch.

The true mismatch between the actuator outputs is Δx(x*, F) = p_1(x*, F) - p_2(x*, F), evaluated at
the mean force F = (F_1 + F_2)/2; without compensation the static force fight is ΔF ≈ k·Δx (Eq. 10,
equal stiffness k), and a compensation that adds -Δx/2 to EMA 1's reference and +Δx/2 to EMA 2's
removes it.
"""

from __future__ import annotations

import numpy as np

from . import drivetrain
from .model import EmaBuild
from .params import RigParameters
from .scenario import EmaImperfections


def lead_error_m(s_m, imp: EmaImperfections, screw_lead_m: float):
    """e(s): the rod's deviation from the nominal screw for a nut travel s [m] (the loop's own law,
    :func:`rigsim.drivetrain.lead_error_m`)."""
    return drivetrain.lead_error_m(np.asarray(s_m, dtype=float), imp.lead_error_per_m, imp.lead_error_periodic_m,
                                   2.0 * np.pi / screw_lead_m)


def output_position_m(x_ref_m, force_N, imp: EmaImperfections, build: EmaBuild, rig: RigParameters | None = None):
    """p_i(x*, F) of the module docstring, vectorised (``rig`` chooses the position feedback; default LVDT)."""
    x_ref_m = np.asarray(x_ref_m, dtype=float)
    force_N = np.asarray(force_N, dtype=float)
    clearance = build.surface_clearance_m + build.structure_clearance_m
    common = -force_N / build.series_stiffness_N_per_m - 0.5 * clearance * np.sign(force_N)
    if rig is not None and rig.sensors.position_feedback == "resolver":
        return (x_ref_m + lead_error_m(x_ref_m, imp, rig.ema.drivetrain.screw_lead_m)
                - force_N / build.gearbox_stiffness_N_per_m + common)
    return (x_ref_m - imp.lvdt_offset_m) / (1.0 + imp.lvdt_gain_error) + common


def mismatch_m(x_ref_m, force_N, imps: dict[str, EmaImperfections], builds: dict[str, EmaBuild],
               rig: RigParameters | None = None):
    """Δx(x*, F) = p_1 - p_2 [m]: the true position mismatch between the actuator outputs."""
    return (output_position_m(x_ref_m, force_N, imps["ema1"], builds["ema1"], rig)
            - output_position_m(x_ref_m, force_N, imps["ema2"], builds["ema2"], rig))


def loop_stiffness_N_per_m(build: EmaBuild, rig: RigParameters | None = None) -> float:
    """The stiffness through which EMA i's output mismatch loads the other: the attachments in series
    (Eq. 10), and with the resolver as position feedback the gearbox too (the LVDT loop holds the rod
    against the gearbox's compliance, the resolver loop does not)."""
    k = build.series_stiffness_N_per_m
    if rig is not None and rig.sensors.position_feedback == "resolver":
        k = 1.0 / (1.0 / k + 1.0 / build.gearbox_stiffness_N_per_m)
    return k


def expected_static_force_fight_N(mismatch: np.ndarray, builds: dict[str, EmaBuild],
                                  rig: RigParameters | None = None) -> np.ndarray:
    """ΔF for a mismatch Δx with the two EMAs' load paths in a loop: 2*Δx/(1/k_1 + 1/k_2) (= k·Δx, Eq. 10)."""
    k1, k2 = (loop_stiffness_N_per_m(builds[e], rig) for e in ("ema1", "ema2"))
    return 2.0 * np.asarray(mismatch) / (1.0 / k1 + 1.0 / k2)


def mismatch_signals(signals: dict[str, np.ndarray], imps, builds, rig: RigParameters | None = None) -> dict[str, np.ndarray]:
    """Ground-truth signals along a run, from its logged reference and forces."""
    f_mean = 0.5 * (signals["ema1/force_N"] + signals["ema2/force_N"])
    x_ref = 0.5 * (signals["ema1/position_ref_m"] + signals["ema2/position_ref_m"])
    dx = mismatch_m(x_ref, f_mean, imps, builds, rig)
    return {
        "truth/mismatch_m": dx,
        "truth/static_force_fight_N": expected_static_force_fight_N(dx, builds, rig),
    }
