"""Golden metrics of the shipped scenarios: the cases, and the command that regenerates the reviewed file.

    python tests/golden.py                 # run the default tier, print the differences to the file
    python tests/golden.py --update        # ... and write them (review the diff of tests/golden/metrics.toml)
    python tests/golden.py --tier slow     # the full-length versions (minutes)
    python tests/golden.py --update --case jam --case ecu_loss   # only these cases

Each value in ``tests/golden/metrics.toml`` carries its tolerance and the reason for it, so a
deliberate physics change is a reviewed diff of that file, never a silently widened tolerance.
Tolerances are per metric kind (``TOLERANCES``); --update keeps them and rewrites the values.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

GOLDEN = Path(__file__).resolve().parent / "golden" / "metrics.toml"

# relative tolerance and the reason, by metric
TOLERANCES = {
    "force_fight_rms_N": (1e-3, "deterministic on one machine; across platforms the last bits of BLAS/libm "
                                "and the odd quantised-LVDT LSB flip move an RMS by < 1e-4"),
    "force_fight_rms_reversals_N": (1e-3, "an RMS over the reversal windows, as force_fight_rms_N"),
    "force_fight_max_abs_N": (5e-3, "a single sample: more exposed to an LSB flip of the quantised sensors than an RMS"),
    "bandwidth_3db_measured_Hz": (2e-3, "from an H1 estimate of a deterministic run; interpolated between 0.25 Hz bins"),
    "identification_error_relative": (1e-2, "online learning integrates 10^4-10^5 noisy gradient steps: an early "
                                            "last-bit difference grows before it averages out"),
    "identified_backlash_step_m": (1e-2, "from the learned weights, as identification_error_relative"),
    "handover_ratio_last10pct": (1e-2, "from the learned weights, as identification_error_relative"),
    "fault_detection_latency_s": (1e-2, "a threshold crossing is quantised to the rig tick (0.5 ms): kept only for "
                                        "a latency of seconds, where a tick is below 1e-3 of it"),
    "fault_force_fight_max_abs_N": (5e-3, "a single sample, as force_fight_max_abs_N"),
    "force_fight_max_abs_before_passivation_N": (5e-3, "a single sample, as force_fight_max_abs_N"),
    "passivated_ema_force_max_abs_N": (5e-3, "a single sample, as force_fight_max_abs_N"),
    "force_fight_rms_after_reconfiguration_N": (1e-3, "an RMS, as force_fight_rms_N"),
    "surface_deviation_max_abs_rad": (5e-3, "a single sample, as force_fight_max_abs_N"),
    "false_alarms": (1e-2, "a count whose golden value is 0: compared exactly (any alarm on the healthy baseline "
                           "is a regression)"),
}


@dataclass(frozen=True)
class Case:
    scenario: str
    sets: tuple[str, ...] = ()
    metrics: tuple[str, ...] = ("force_fight_rms_N", "force_fight_max_abs_N")
    stages: bool = False  # a staged scenario: metrics per stage, keys "stage.metric"
    extra: dict = field(default_factory=dict)


CHIRP_SHORT = ("duration_s=11.0", "controllers.force_fight_reference.duration_s=10.0")
# short versions (seconds of simulated time): the default test tier
DEFAULT = {
    "uncompensated": Case("uncompensated"),
    "imperfections": Case("imperfections", ("duration_s=3.0",)),
    "feedback_only": Case("imperfections", ("duration_s=3.0", "controllers.feedback.enabled=true")),
    "chirp": Case("chirp", CHIRP_SHORT, ("force_fight_rms_N", "bandwidth_3db_measured_Hz")),
    "learning_trajectory": Case("learning_trajectory", ("duration_s=6.0", "stages=[]"),
                                ("force_fight_rms_N", "identification_error_relative")),
    "artificial_backlash": Case("artificial_backlash", ("duration_s=6.0", "stages=[]",
                                                        "imperfections.ema1.surface_clearance_m=1e-4"),
                                ("force_fight_rms_N", "identified_backlash_step_m")),
    "triplex": Case("triplex", ("duration_s=2.0",), stages=True),
    "friction_reversal": Case("friction_reversal", ("duration_s=4.0", "stages=[]", "controllers.feedback.enabled=true"),
                              ("force_fight_rms_N", "force_fight_rms_reversals_N")),
    "monitored": Case("monitored", ("duration_s=3.0",), ("false_alarms", "force_fight_rms_N")),
    # detection latencies of tens of milliseconds are a few rig ticks: tests/test_faults.py checks them
    # against the confirmation time; the golden file holds what the fault did
    "jam": Case("jam", ("duration_s=3.0",), ("force_fight_max_abs_before_passivation_N", "passivated_ema_force_max_abs_N")),
    "ecu_loss": Case("ecu_loss", ("duration_s=3.0",), ("fault_force_fight_max_abs_N", "surface_deviation_max_abs_rad")),
    "lvdt_drift": Case("lvdt_drift", (), ("fault_detection_latency_s", "force_fight_max_abs_before_passivation_N")),
    "load_cell_failure": Case("load_cell_failure", ("duration_s=3.0",), ("fault_force_fight_max_abs_N",
                                                                         "force_fight_rms_N")),
    "triplex_fault": Case("triplex_fault", ("duration_s=3.0",), ("fault_force_fight_max_abs_N",
                                                                 "force_fight_rms_after_reconfiguration_N")),
}
# the full-length versions: the slow tier
SLOW = {
    "imperfections": Case("imperfections"),
    "feedback_only": Case("imperfections", ("controllers.feedback.enabled=true",)),
    "chirp": Case("chirp", (), ("force_fight_rms_N", "bandwidth_3db_measured_Hz")),
    "learning_trajectory": Case("learning_trajectory", (), ("force_fight_rms_N", "identification_error_relative",
                                                            "handover_ratio_last10pct"), stages=True),
    "artificial_backlash": Case("artificial_backlash", (), ("force_fight_rms_N", "identified_backlash_step_m"),
                                stages=True),
    "triplex": Case("triplex", (), stages=True),
    "friction_reversal": Case("friction_reversal", (), ("force_fight_rms_N", "force_fight_rms_reversals_N"),
                              stages=True),
    "monitored": Case("monitored", (), ("false_alarms", "force_fight_rms_N")),
    "jam": Case("jam", (), ("passivated_ema_force_max_abs_N",)),
    "ecu_loss": Case("ecu_loss", (), ("fault_force_fight_max_abs_N", "surface_deviation_max_abs_rad")),
    "load_cell_failure": Case("load_cell_failure", (), ("force_fight_rms_N",)),
    "triplex_fault": Case("triplex_fault", (), ("force_fight_rms_after_reconfiguration_N", "force_fight_rms_N")),
}
TIERS = {"default": DEFAULT, "slow": SLOW}


def measure(case: Case) -> dict[str, float]:
    from rigsim import load_scenario, run
    from rigsim.simulation.stages import run_stages

    sc = load_scenario(case.scenario, list(case.sets))
    if case.stages:
        out = {}
        for name, r in run_stages(sc):
            out.update({f"{name}.{m}": float(r.metrics[m]) for m in case.metrics if m in r.metrics})
        return out
    r = run(sc)
    return {m: float(r.metrics[m]) for m in case.metrics}


def tolerance(metric_key: str) -> tuple[float, str]:
    return TOLERANCES[metric_key.split(".")[-1]]


def load() -> dict:
    import tomllib

    return tomllib.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}


def compare(golden_value: float, value: float, rel: float) -> bool:
    if math.isnan(golden_value) and math.isnan(value):
        return True
    return abs(value - golden_value) <= rel * max(abs(golden_value), 1e-300)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tier", choices=["default", "slow", "all"], default="default")
    ap.add_argument("--update", action="store_true", help="write the new values into tests/golden/metrics.toml")
    ap.add_argument("--case", action="append", default=None, help="only this case (repeatable; default: all)")
    args = ap.parse_args()
    import tomli_w

    golden = load()
    tiers = ["default", "slow"] if args.tier == "all" else [args.tier]
    changed = 0
    print(f"{'tier/case/metric':58s} {'golden':>14s} {'now':>14s} {'rel. change':>11s}  ok")
    for tier in tiers:
        for name, case in TIERS[tier].items():
            if args.case and name not in args.case:
                continue
            for key, value in measure(case).items():
                rel, why = tolerance(key)
                entry = golden.setdefault(tier, {}).setdefault(name, {}).get(key)
                old = entry["value"] if entry else math.nan
                ok = entry is not None and compare(old, value, rel)
                change = (value - old) / abs(old) if entry and old else math.nan
                changed += not ok
                print(f"{tier + '/' + name + '/' + key:58s} {old:14.6g} {value:14.6g} {change:11.2e}  {'yes' if ok else 'NO'}")
                golden[tier][name][key] = {"value": value, "rel": rel, "why": why}
    if args.update:
        GOLDEN.parent.mkdir(exist_ok=True)
        header = ("# Golden metrics of the shipped scenarios (short: the default test tier; slow: full length).\n"
                  "# Regenerate with `python tests/golden.py --update [--tier slow|all]` and review the diff.\n")
        GOLDEN.write_text(header + tomli_w.dumps(golden))
        print(f"wrote {GOLDEN}")
    return 0 if changed == 0 or args.update else 1


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    sys.exit(main())
