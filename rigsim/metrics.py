"""Figures of merit of a run (written to metrics.json).

Force-fight figures use the true force fight ΔF = F_1 - F_2 in the load paths (the simulator's
truth), over the whole run; ``*_measured_*`` use what the rig computer sees through its load cells.
"""

from __future__ import annotations

import numpy as np

from .scenario import Scenario

# Force-sign transitions: samples whose mean actuator force is within this band around zero, where
# clearance is taken up and the backlash part of the force fight shows (about the first force centre
# of the default GRNN, 1.33 kN).
TRANSITION_FORCE_N = 1500.0


def rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def compute_metrics(signals: dict[str, np.ndarray], scenario: Scenario, wall_time_s: float, status: str) -> dict:
    ff = signals["force_fight/true_N"]
    ffm = signals["force_fight/measured_N"]
    dx = signals["truth/mismatch_m"]
    duration = float(signals["time_s"][-1]) if len(signals["time_s"]) else 0.0
    return {
        "status": status,
        "duration_s": duration,
        "wall_time_s": float(wall_time_s),
        "real_time_factor": duration / wall_time_s if wall_time_s > 0 else float("nan"),
        "force_fight_rms_N": rms(ff),
        "force_fight_max_abs_N": float(np.max(np.abs(ff))) if ff.size else float("nan"),
        "force_fight_mean_N": float(np.mean(ff)) if ff.size else float("nan"),
        "force_fight_measured_rms_N": rms(ffm),
        "force_fight_rms_last10pct_N": rms(ff[signals["time_s"] >= 0.9 * duration]),
        "force_fight_rms_transitions_N": rms(ff[np.abs(0.5 * (signals["ema1/force_N"] + signals["ema2/force_N"]))
                                                < TRANSITION_FORCE_N]),
        "true_mismatch_rms_m": rms(dx),
        "true_mismatch_max_abs_m": float(np.max(np.abs(dx))) if dx.size else float("nan"),
        "ema1_force_max_abs_N": float(np.max(np.abs(signals["ema1/force_N"]))) if ff.size else float("nan"),
        "ema2_force_max_abs_N": float(np.max(np.abs(signals["ema2/force_N"]))) if ff.size else float("nan"),
        "seed": scenario.seed,
    }
