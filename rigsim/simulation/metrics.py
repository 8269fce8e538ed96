"""Figures of merit of a run (written to metrics.json).

Force-fight figures use the true force fight ΔF = F_1 - F_2 in the load paths (the simulator's
truth), over the whole run; ``*_measured_*`` use what the rig computer sees through its load cells.
With N EMAs, EMA k's force fight is its force against the mean of the others', z_k = F_k - mean_{j≠k} F_j
(``emaK_force_fight_rms_N``; for two EMAs z_1 = -z_2 = ΔF), ``force_fight/true_N`` is z_1 of the EMAs
driven, ``force_fight_rms_N`` and the other RMS and mean figures are those of the worst EMA by RMS (for two
EMAs: of ΔF itself), and the peaks (``force_fight_max_abs_N``, ``force_fight_max_abs_reversals_N``) are
the largest |z_k| over every EMA and every sample (:func:`force_fight_peak`: which EMA, when). With three
or more, once the monitors passivate an EMA the others' mean is over the EMAs still driven and the
passivated one's force fight is 0 (:func:`driven_force_fights`); the run's force fight is then the worst
EMA's sample by sample.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from rigsim.simulation.scenario import Scenario
from rigsim.engine.signals import Signal
from rigsim.simulation.fault_metrics import FAULT_METRICS
from rigsim.model.names import emas
from rigsim.simulation.registry import switch_metrics

# the metrics every run reports (metrics.json; emaK: one per EMA): name, unit, description, who computes it
METRICS = (
    Signal("status", "", "completed, interrupted or diverged", "run"),
    Signal("duration_s", "s", "simulated time of the last log sample", "run"),
    Signal("wall_time_s", "s", "wall time of the simulation (compiling the loop left out)", "run"),
    Signal("real_time_factor", "", "duration_s / wall_time_s", "run"),
    Signal("ema_count", "", "EMAs on the surface", "run"),
    Signal("seed", "", "the scenario's seed", "run"),
    Signal("force_fight_rms_N", "N", "RMS of the true force fight ΔF (N > 2: the worst EMA's z_k)", "metrics"),
    Signal("force_fight_max_abs_N", "N", "peak |ΔF| (N > 2: the largest |z_k| of every EMA)", "metrics"),
    Signal("force_fight_mean_N", "N", "mean ΔF", "metrics"),
    Signal("force_fight_measured_rms_N", "N", "RMS of the force fight the load cells show", "metrics"),
    Signal("force_fight_rms_last10pct_N", "N", "RMS of ΔF over the last 10 % of the run", "metrics"),
    Signal("force_fight_rms_reversals_N", "N", "RMS of ΔF within ±50 ms of the rods' motion reversals "
           "(null without one)", "metrics"),
    Signal("force_fight_max_abs_reversals_N", "N", "largest |ΔF| there (N > 2: of every EMA's z_k)", "metrics"),
    Signal("force_fight_rms_transitions_N", "N", "RMS of ΔF during force-sign changes (null without one)",
           "metrics"),
    Signal("true_mismatch_rms_m", "m", "RMS of the injected position mismatch along the run", "truth"),
    Signal("true_mismatch_max_abs_m", "m", "peak |injected mismatch|", "truth"),
    Signal("emaK_force_max_abs_N", "N", "peak |force| of EMA k", "metrics"),
    Signal("emaK_force_fight_rms_N", "N", "RMS of EMA k's force against the mean of the others' (N > 2 with "
           "EMAs passivated: the others still driven; a passivated EMA's is 0)", "metrics"),
)

# Force-sign transitions: samples whose mean actuator force is within this band around zero, where
# clearance is taken up and the backlash part of the force fight shows (about the first force centre
# of the default GRNN, 1.33 kN).
TRANSITION_FORCE_N = 1500.0


def transition_mask(mean_force_N: np.ndarray, band_N: float = TRANSITION_FORCE_N) -> np.ndarray:
    """The samples of the force-sign changes: runs of |F| < band that the force enters from one side of
    the band and leaves to the other (compression to tension or back). The start of a run, where the
    force rises from zero, and a dwell near zero that returns to the same side are not transitions."""
    f = np.asarray(mean_force_N, float)
    inside = np.abs(f) < band_N
    edges = np.diff(np.concatenate([[0], inside.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]  # runs [start, end)
    mask = np.zeros(len(f), bool)
    for k, j in zip(starts, ends):
        if k > 0 and j < len(f) and np.sign(f[k - 1]) != np.sign(f[j]):
            mask[k:j] = True
    return mask


REVERSAL_WINDOW_S = 0.05  # around a motion reversal: where the drivetrains' friction changes sign
REVERSAL_MIN_SPEED_M_S = 1e-3  # a reversal is between speeds beyond this, of opposite signs


def reversal_mask(time_s: np.ndarray, position_m: np.ndarray, window_s: float = REVERSAL_WINDOW_S,
                  min_speed_m_s: float = REVERSAL_MIN_SPEED_M_S) -> np.ndarray:
    """The samples within ±window of a motion reversal of ``position_m``: where its speed passes from
    beyond +min_speed to beyond −min_speed or back (a hold at rest is not a reversal)."""
    t, x = np.asarray(time_s, float), np.asarray(position_m, float)
    mask = np.zeros(len(t), bool)
    if len(t) < 3:
        return mask
    v = np.gradient(x, t)
    moving = np.nonzero(np.abs(v) > min_speed_m_s)[0]
    if len(moving) < 2:
        return mask
    flip = np.sign(v[moving[1:]]) != np.sign(v[moving[:-1]])  # between consecutive moving samples
    for a, b in zip(moving[:-1][flip], moving[1:][flip]):
        centre = 0.5 * (t[a] + t[b])
        mask |= np.abs(t - centre) <= window_s
    return mask


def rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def ema_names(signals: dict) -> list[str]:
    return sorted({k.split("/")[0] for k in signals if k.startswith("ema") and k.endswith("/force_N")
                   and k.count("/") == 1}, key=lambda e: int(e[3:]))


def driven_force_fights(forces: list, passivated: list, emas: list) -> dict | None:
    """EMA k against the mean of the other EMAs still driven, sample by sample (three or more EMAs, some
    passivated by the monitors): a passivated EMA fights no more (0 from its passivation), the others
    share the load among themselves, and an EMA driven alone fights none (0). None: every EMA driven
    throughout."""
    driven = [1.0 - np.asarray(p, float) for p in passivated]
    if all(np.all(d == 1.0) for d in driven):
        return None
    total = sum(f * d for f, d in zip(forces, driven))
    count = sum(driven)
    out = {}
    for e, f, d in zip(emas, forces, driven):
        others = count - d
        out[e] = np.where((d > 0) & (others > 0), f - (total - d * f) / np.maximum(others, 1.0), 0.0)
    return out


class ForceFights(NamedTuple):
    """The force fights of a run (:func:`force_fights`): ``per_ema`` each EMA's z_k (empty with one EMA),
    ``run`` the run's force fight ΔF (two EMAs: F_1 − F_2; more: the worst EMA's by RMS, or with EMAs
    passivated the worst driven one's sample by sample), ``peaked`` the series a peak is taken over (two
    EMAs or one: ΔF itself; more: every EMA's)."""

    per_ema: dict
    run: np.ndarray
    peaked: dict


class Peak(NamedTuple):
    """The largest |force fight| of a run: its value (signed), the EMA whose z_k it is (None: ΔF of two
    EMAs), the sample's index and time."""

    value_N: float
    ema: str | None
    index: int
    time_s: float

    @property
    def abs_N(self) -> float:
        return abs(self.value_N)


def force_fights(signals: dict[str, np.ndarray]) -> ForceFights:
    """Every EMA's force fight and the run's, as the metrics take them (the module's docstring)."""
    emas = ema_names(signals)
    n = len(emas)
    ff = signals["force_fight/true_N"]
    forces = [signals[f"{e}/force_N"] for e in emas]
    total = sum(forces)
    # EMA k against the mean of the others
    per_ema = {e: f - (total - f) / (n - 1) for e, f in zip(emas, forces)} if n > 1 else {}
    driven = (driven_force_fights(forces, [signals[f"{e}/monitor/passivated"] for e in emas], emas)
              if n > 2 and all(f"{e}/monitor/passivated" in signals for e in emas) else None)
    if driven is not None:  # EMAs passivated: the worst driven EMA's, sample by sample
        per_ema = driven
        z = np.array(list(per_ema.values()))
        ff = z[np.argmax(np.abs(z), axis=0), np.arange(z.shape[1])]
    elif n > 2:  # the worst EMA; two EMAs keep ΔF = F_1 - F_2 itself
        ff = max(per_ema.values(), key=rms)
    return ForceFights(per_ema, ff, per_ema if n > 2 else {None: ff})


def force_fight_peak(signals: dict[str, np.ndarray], mask: np.ndarray | None = None,
                     fights: ForceFights | None = None) -> Peak | None:
    """The largest |force fight| over every EMA and every sample (within ``mask``, when given) — the
    value of ``force_fight_max_abs_N`` (``force_fight_max_abs_reversals_N`` with the reversals' mask), and
    where it is; None without samples. ``fights``: :func:`force_fights` of ``signals``, when at hand."""
    t = np.asarray(signals["time_s"], float)
    best = None
    for e, z in (fights or force_fights(signals)).peaked.items():
        a = np.abs(np.asarray(z, float))
        if mask is not None:
            a = np.where(mask, a, -np.inf)
        if not a.size or not np.isfinite(a.max()):
            continue
        k = int(np.argmax(a))
        if best is None or a[k] > best.abs_N:
            best = Peak(float(z[k]), e, k, float(t[k]))
    return best


def compute_metrics(signals: dict[str, np.ndarray], scenario: Scenario, wall_time_s: float, status: str) -> dict:
    emas = ema_names(signals)
    n = len(emas)
    ffm = signals["force_fight/measured_N"]
    dx = signals["truth/mismatch_m"]
    forces = [signals[f"{e}/force_N"] for e in emas]
    total = sum(forces)
    fights = force_fights(signals)
    per_ema, ff = fights.per_ema, fights.run
    duration = float(signals["time_s"][-1]) if len(signals["time_s"]) else 0.0
    rev = reversal_mask(signals["time_s"], sum(signals[f"{e}/rod/position_m"] for e in emas) / max(n, 1))
    peak = force_fight_peak(signals, fights=fights)
    peak_rev = force_fight_peak(signals, rev, fights) if rev.any() else None
    out = {
        "status": status,
        "duration_s": duration,
        "wall_time_s": float(wall_time_s),
        "real_time_factor": duration / wall_time_s if wall_time_s > 0 else float("nan"),
        "ema_count": n,
        "force_fight_rms_N": rms(ff),
        "force_fight_max_abs_N": peak.abs_N if peak is not None else float("nan"),
        "force_fight_mean_N": float(np.mean(ff)) if ff.size else float("nan"),
        "force_fight_measured_rms_N": rms(ffm),
        "force_fight_rms_last10pct_N": rms(ff[signals["time_s"] >= 0.9 * duration]),
        # NaN (null in metrics.json) when the run has no force-sign change
        "force_fight_rms_transitions_N": rms(ff[transition_mask(total / n)]),
        "force_fight_rms_reversals_N": rms(ff[rev]),
        "force_fight_max_abs_reversals_N": peak_rev.abs_N if peak_rev is not None else float("nan"),
        "true_mismatch_rms_m": rms(dx),
        "true_mismatch_max_abs_m": float(np.max(np.abs(dx))) if dx.size else float("nan"),
        "seed": scenario.seed,
    }
    for e, f in zip(emas, forces):
        out[f"{e}_force_max_abs_N"] = float(np.max(np.abs(f))) if f.size else float("nan")
        if e in per_ema:
            out[f"{e}_force_fight_rms_N"] = rms(per_ema[e])
    return out


def registered_controller_metrics() -> list[tuple[str, tuple[Signal, ...]]]:
    """(the switch that turns a registered controller on, the metrics its analysis adds)."""
    return switch_metrics()


def switch_on(scenario: Scenario, switch: str) -> bool:
    """The value of a dotted boolean field of ``scenario`` (``controllers.grnn.enabled``)."""
    node = scenario
    for part in switch.split("."):
        node = getattr(node, part)
    return bool(node)


def metric_catalogue(scenario: Scenario) -> list[Signal]:
    """Every metric a run of ``scenario`` reports: the run's own (:data:`METRICS`, per EMA expanded) and
    those of its registered controllers (their ``metrics``); a user controller's are its own business
    (its ``metrics`` attribute, when it declares one)."""
    n = scenario.rig_parameters().ema_count
    out = []
    for m in METRICS:
        if m.name.startswith("emaK_"):
            if m.name == "emaK_force_fight_rms_N" and n < 2:
                continue
            out += [Signal(m.name.replace("emaK", e), m.unit, m.description.replace("EMA k", e), m.block)
                    for e in emas(n)]
        else:
            out.append(m)
    for switch, metrics in registered_controller_metrics():
        if switch_on(scenario, switch):
            out += list(metrics)
    if scenario.faults or scenario.monitors.enabled:
        out += list(FAULT_METRICS)
    return out


# metrics.json's values that are not numbers (every other metric is a number, or null when it cannot be
# computed: no samples, no force-sign change, an unstable loop's bandwidth); a controller's by the ending
# of its name (rigsim.simulation.controller.Controller.metrics)
_JSON_TYPES = {"status": {"type": "string", "enum": ["completed", "interrupted", "diverged"]}}
_JSON_TYPES_BY_ENDING = {"_stable": {"type": "boolean"}, "_warnings": {"type": "array", "items": {"type": "string"}}}


def _json_type(name: str) -> dict:
    by_ending = next((t for end, t in _JSON_TYPES_BY_ENDING.items() if name.endswith(end)), None)
    return _JSON_TYPES.get(name) or by_ending or {"type": ["number", "null"]}


def warnings_of(metrics: dict) -> list[str]:
    """Every message of the metrics named ``*_warnings`` (an unsafe design, said where the result is)."""
    return [w for k, v in metrics.items() if k.endswith("_warnings") and isinstance(v, (list, tuple)) for w in v]


def unstable(metrics: dict) -> bool:
    """A metric named ``*_stable`` is false: a controller's loop is unstable (marked so in sweeps)."""
    return any(v is False for k, v in metrics.items() if k.endswith("_stable"))
_EXTRA = {  # written by the run folder, not computed by a block
    "not_computed": ({"type": "array", "items": {"type": "string"}}, "the metrics that are null, by name"),
    "error": ({"type": "string"}, "the divergence (status diverged): time, state, value"),
}
CORE = ("status", "duration_s", "wall_time_s", "force_fight_rms_N", "force_fight_max_abs_N")
SCHEMA_URI = "https://json-schema.org/draft/2020-12/schema"


def _run_schema(scenario: Scenario) -> dict:
    props = {}
    for m in metric_catalogue(scenario):
        p = dict(_json_type(m.name))
        p["description"] = m.description + (f" [{m.unit}]" if m.unit and m.unit != "-" else "")
        p["x-unit"], p["x-block"] = m.unit, m.block
        props[m.name] = p
    for name, (typ, what) in _EXTRA.items():
        props[name] = {**typ, "description": what}
    # a controller of the user's may add its own metrics: allowed, and typed like the others
    return {"type": "object", "required": list(CORE), "properties": props,
            "additionalProperties": {"type": ["number", "null", "string", "boolean", "array"]}}


def metrics_schema(scenario: Scenario) -> dict:
    """The JSON Schema (draft 2020-12) of the ``metrics.json`` a run of ``scenario`` writes: a single
    run's metrics by name (type, unit as ``x-unit``, the block that computes it as ``x-block``); a staged
    run's ``status`` and ``stages``, each stage's metrics of exactly the single-run shape."""
    head = {"$schema": SCHEMA_URI, "title": f"metrics.json of a rigsim run of {scenario.name}"}
    if not scenario.stages:
        return {**head, **_run_schema(scenario)}
    stages = {st.name: _run_schema(scenario.stage_scenario(i)) for i, st in enumerate(scenario.stages)}
    return {**head, "type": "object", "required": ["status", "stages"], "additionalProperties": False,
            "properties": {
                "status": {"type": "string", "enum": ["completed", "interrupted", "diverged", "failed"],
                           "description": "interrupted or diverged if a stage was, else completed if all were"},
                "stages": {"type": "object", "properties": stages, "additionalProperties": False,
                           "description": "the stages run, in order, each a single run's metrics"}}}
