"""Ground truth the simulator knows and the physical rig does not: the position mismatch it injected.

The output position of EMA i (where its load path holds the horn pin), for a position reference
x*_rod, carrying the force F (compression +), at steady state under its own position loop:

    p_i(x*, F) = (x* - o_i) / (1 + g_i)  -  F / k_i  -  (c_i / 2) * sign(F)

- LVDT offset o_i and gain error g_i: the loop drives the *measured* position to x*;
- compliance: k_i = k_s,i*k_h,i/(k_s,i + k_h,i), the series attachment stiffness of this EMA (Eq. 10);
  only the difference between the two EMAs' compliances makes a mismatch;
- clearance: c_i = surface + structure clearance, taken up in the direction of the force.

The true mismatch between the actuator outputs is Δx(x*, F) = p_1(x*, F) - p_2(x*, F), evaluated at
the mean force F = (F_1 + F_2)/2; without compensation the static force fight is ΔF ≈ k·Δx (Eq. 10,
equal stiffness k), and a compensation that adds -Δx/2 to EMA 1's reference and +Δx/2 to EMA 2's
removes it. Gearbox compliance and lead are inside the LVDT loop and cause no static mismatch.
"""

from __future__ import annotations

import numpy as np

from .model import EmaBuild
from .scenario import EmaImperfections


def output_position_m(x_ref_m, force_N, imp: EmaImperfections, build: EmaBuild):
    """p_i(x*, F) of the module docstring, vectorised."""
    x_ref_m = np.asarray(x_ref_m, dtype=float)
    force_N = np.asarray(force_N, dtype=float)
    clearance = build.surface_clearance_m + build.structure_clearance_m
    return ((x_ref_m - imp.lvdt_offset_m) / (1.0 + imp.lvdt_gain_error)
            - force_N / build.series_stiffness_N_per_m
            - 0.5 * clearance * np.sign(force_N))


def mismatch_m(x_ref_m, force_N, imps: dict[str, EmaImperfections], builds: dict[str, EmaBuild]):
    """Δx(x*, F) = p_1 - p_2 [m]: the true position mismatch between the actuator outputs."""
    return (output_position_m(x_ref_m, force_N, imps["ema1"], builds["ema1"])
            - output_position_m(x_ref_m, force_N, imps["ema2"], builds["ema2"]))


def expected_static_force_fight_N(mismatch: np.ndarray, builds: dict[str, EmaBuild]) -> np.ndarray:
    """ΔF for a mismatch Δx with the two series springs in a loop: 2*Δx/(1/k_1 + 1/k_2) (= k·Δx, Eq. 10)."""
    k1, k2 = builds["ema1"].series_stiffness_N_per_m, builds["ema2"].series_stiffness_N_per_m
    return 2.0 * np.asarray(mismatch) / (1.0 / k1 + 1.0 / k2)


def mismatch_signals(signals: dict[str, np.ndarray], imps, builds) -> dict[str, np.ndarray]:
    """Ground-truth signals along a run, from its logged reference and forces."""
    f_mean = 0.5 * (signals["ema1/force_N"] + signals["ema2/force_N"])
    x_ref = 0.5 * (signals["ema1/position_ref_m"] + signals["ema2/position_ref_m"])
    dx = mismatch_m(x_ref, f_mean, imps, builds)
    return {
        "truth/mismatch_m": dx,
        "truth/static_force_fight_N": expected_static_force_fight_N(dx, builds),
    }
