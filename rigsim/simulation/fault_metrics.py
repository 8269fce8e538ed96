"""What the faults did and how the monitors found them, against the ground truth the simulator holds.

The run's events (:func:`events`: each fault's applied onset, each monitor's confirmed alarm, each
passivation, the end of the force-fight compensation) come from the loop's records; the metrics
(:data:`FAULT_METRICS`) measure detection against them: latency from the true onset, missed faults,
false alarms (before any fault, or in a run without one), whether the passivated EMA is a faulty one.
A run with faults also runs its healthy twin, the same scenario without its faults (same seed, so the
same noise), and reports what the fault alone changed: the force fight (while both EMAs are driven:
once one is passivated, the other carries the hinge load alone and F_1 − F_2 is load sharing, not a
fight) and the surface deflection against the twin's, sample by sample.
"""

from __future__ import annotations

import numpy as np

from rigsim.engine.signals import Signal

MONITORS = ("force_fight", "tracking", "lvdt_resolver", "load_cell")

FAULT_METRICS = (
    Signal("fault_onset_s", "s", "when the first fault was applied (null: no fault)", "truth"),
    Signal("fault_detection_latency_s", "s", "first confirmed alarm after the onset, from the onset (null: none)",
           "monitors"),
    Signal("force_fight_monitor_latency_s", "s", "the force-fight monitor's alarm, from the onset (null: none)",
           "monitors"),
    Signal("tracking_monitor_latency_s", "s", "the first tracking alarm, from the onset (null: none)", "monitors"),
    Signal("lvdt_resolver_monitor_latency_s", "s", "the first LVDT/resolver alarm, from the onset (null: none)",
           "monitors"),
    Signal("load_cell_monitor_latency_s", "s", "the first load-cell/current alarm, from the onset (null: none)",
           "monitors"),
    Signal("fault_missed", "", "1: a fault was applied and no monitor confirmed an alarm after it", "monitors"),
    Signal("false_alarms", "", "alarms confirmed before any fault (a run without faults: all of them)", "monitors"),
    Signal("passivation_latency_s", "s", "the first passivation, from the onset (null: none)", "monitors"),
    Signal("passivated_faulty_ema", "", "1: the first EMA passivated is a faulty one, 0: a healthy one "
           "(null: none passivated)", "monitors"),
    Signal("force_fight_max_abs_after_onset_N", "N", "peak |ΔF| from the onset to the end", "metrics"),
    Signal("force_fight_max_abs_before_passivation_N", "N", "peak |ΔF| from the onset to the first passivation "
           "(or the end)", "metrics"),
    Signal("fault_force_fight_max_abs_N", "N", "peak |ΔF − ΔF of the healthy twin| from the onset to the first "
           "passivation (or the end): the force fight the fault alone causes while both EMAs are driven", "truth"),
    Signal("passivated_ema_force_max_abs_N", "N", "peak |force| in the first passivated EMA's link after its "
           "passivation (the damper's force; against a jam, the fight with the seized EMA)", "metrics"),
    Signal("force_fight_rms_after_reconfiguration_N", "N", "RMS of z_1 of the EMAs still driven from the first "
           "reconfiguration to the end: how well they go on together (null: none)", "metrics"),
    Signal("hinge_moment_error_max_abs_after_onset_N_m", "N·m", "peak |T_h − T_h*| of the load control from the "
           "onset to the end", "metrics"),
    Signal("fault_hinge_moment_error_max_abs_N_m", "N·m", "peak |(T_h − T_h*) − that of the healthy twin| after the "
           "onset: what the fault alone did to the hinge-moment tracking", "truth"),
    Signal("surface_deviation_max_abs_rad", "rad", "peak |δ − δ of the healthy twin| after the onset", "truth"),
    Signal("surface_deviation_last10pct_rad", "rad", "mean |δ − δ of the healthy twin| over the last 10 % of the "
           "run", "truth"),
)


def fault_label(f) -> str:
    """A fault in words with its size: ``lvdt bias 0.5 mm``, ``load_cell gain x0``, ``ecu_loss short``."""
    mode = getattr(f, "mode", getattr(f, "windings", ""))
    size = ""
    if f.kind == "lvdt":
        size = {"bias": f"{f.size_m * 1e3:g} mm", "noise": f"{f.size_m * 1e6:g} µm RMS",
                "drift": f"{f.rate_m_per_s * 1e6:g} µm/s"}.get(f.mode, "")
    elif f.kind == "load_cell":
        size = {"bias": f"{f.size_N:g} N", "gain": f"x{f.gain:g}"}.get(f.mode, "")
    elif f.kind == "wear":
        size = f"{f.rate_m_per_s * 1e6:g} µm/s up to {f.size_m * 1e6:g} µm"
    elif f.kind == "motor":
        size = ", ".join(f"{k} x{getattr(f, k + '_scale'):g}" for k in ("flux", "resistance", "inductance")
                         if getattr(f, k + "_scale") != 1.0)
    intermittent = " (intermittent)" if getattr(f, "period_s", 0.0) else ""
    return " ".join(p for p in (f.kind, mode, size) if p) + intermittent


def _user_alarms(user, ema_faults) -> list[dict]:
    """The user monitors' requests as alarms, with what the rig computer did with each."""
    from rigsim.blocks.monitors import ACT_DONE, ACT_REFUSED  # numba: loaded only where needed

    out = []
    for name, rows in user:
        for i, a in enumerate(rows):
            if a.stop_s >= 0.0:
                then = "the force-fight compensation stops" if a.stop_result == ACT_DONE else "EMA passivated: no action"
                out.append(dict(time_s=float(a.stop_s), kind="alarm", ema=i + 1, monitor=name,
                                what=f"monitor {name}: alarm on EMA {i + 1} ({then})"))
            if a.passivate_s >= 0.0:
                then = {ACT_DONE: "passivate", ACT_REFUSED: "not passivated: the last EMA driven"}.get(
                    int(a.passivate_result), "EMA passivated already")
                out.append(dict(time_s=float(a.passivate_s), kind="alarm", ema=i + 1, monitor=name,
                                what=f"monitor {name}: alarm on EMA {i + 1} ({then})"))
    return out


def events(rig_state, faults_fired, ema_monitors, ema_faults, scenario, user=()) -> list[dict]:
    """The run's events in time order: ``{"time_s", "kind", "what", "ema" (1-based or None), "monitor"}``,
    from the loop's records (fault events, monitor states, EMA fault states; ``user``: each user
    monitor's name and its request actions); each alarm says what the rig computer did with it."""
    out = _user_alarms(user, ema_faults)
    for f, (fired, t) in zip(scenario.faults, faults_fired):
        if fired:
            out.append(dict(time_s=float(t), kind="fault", ema=f.ema, monitor=None,
                            what=f"fault: {fault_label(f)} on EMA {f.ema}"))
    if rig_state.ff_alarm_s >= 0.0:
        out.append(dict(time_s=float(rig_state.ff_alarm_s), kind="alarm", ema=None, monitor="force_fight",
                        what="force-fight monitor: alarm; the force-fight compensation stops"))
    for i, e in enumerate(ema_monitors):
        f = ema_faults[i]
        passive_s = float(f.passivated_s) if f.passivated else np.inf
        for name, t, passivates in (("tracking", e.tracking_alarm_s, True), ("lvdt_resolver", e.lvdt_alarm_s, True),
                                    ("load_cell", e.lc_alarm_s, False)):
            if t >= 0.0:
                label = {"lvdt_resolver": "LVDT/resolver", "load_cell": "load-cell/current"}.get(name, name)
                if passivates:
                    then = "passivate" if passive_s == t else "not passivated: the last EMA driven"
                else:
                    then = "the force-fight compensation stops" if t < passive_s else "EMA passivated: no action"
                out.append(dict(time_s=float(t), kind="alarm", ema=i + 1, monitor=name,
                                what=f"{label} monitor: alarm on EMA {i + 1} ({then})"))
        if f.passivated:
            out.append(dict(time_s=passive_s, kind="passivation", ema=i + 1, monitor=None, order=int(f.passivation_order),
                            what=f"EMA {i + 1} passivated ({'damping' if scenario.monitors.passivation == 'damping' else 'free'})"))
        if f.reconfigured:
            left = [k + 1 for k, g in enumerate(ema_faults)
                    if not g.passivated or g.passivation_order > f.passivation_order]
            what = (f"EMAs {', '.join(map(str, left))} go on with the force-fight compensation of their set"
                    if f.reconfigured == 1 else
                    f"EMAs {', '.join(map(str, left))} go on in their set's coordinates; the force-fight "
                    "compensation stays stopped")
            out.append(dict(time_s=passive_s, kind="reconfiguration", ema=i + 1, monitor=None,
                            order=int(f.passivation_order), what=what))
    rank = {"fault": 0, "alarm": 1, "passivation": 2, "reconfiguration": 2}
    out.sort(key=lambda ev: (ev["time_s"], rank[ev["kind"]], ev.get("order", 0), ev["kind"] == "reconfiguration"))
    for ev in out:
        ev.pop("order", None)
    return out


def fault_metrics(signals: dict, evs: list[dict], twin_signals: dict | None = None) -> dict:
    """The :data:`FAULT_METRICS` of a run from its signals and :func:`events` (``twin_signals``: its healthy
    twin's, for what the fault alone changed)."""
    faults = [e for e in evs if e["kind"] == "fault"]
    alarms = [e for e in evs if e["kind"] == "alarm"]
    passive = [e for e in evs if e["kind"] == "passivation"]
    onset = faults[0]["time_s"] if faults else None
    out: dict = {m.name: None for m in FAULT_METRICS}
    out["false_alarms"] = sum(1 for a in alarms if onset is None or a["time_s"] < onset)
    t, ff = signals["time_s"], signals["force_fight/true_N"]
    t_re = next((e["time_s"] for e in evs if e["kind"] == "reconfiguration"), None)
    if t_re is not None:  # until a passivation leaves one EMA (its z_1 is load sharing then)
        t_end = next((p["time_s"] for p in passive if p["time_s"] >= t_re and not any(
            r["kind"] == "reconfiguration" and r["ema"] == p["ema"] for r in evs)), np.inf)
        span = (t >= t_re) & (t < t_end)
        if np.any(span):
            out["force_fight_rms_after_reconfiguration_N"] = float(np.sqrt(np.mean(ff[span] ** 2)))
    if onset is None:
        return out
    after = [a for a in alarms if a["time_s"] >= onset]
    out["fault_onset_s"] = onset
    out["fault_missed"] = 0 if after else 1
    if after:
        out["fault_detection_latency_s"] = after[0]["time_s"] - onset
    for mon in MONITORS:
        first = next((a for a in after if a["monitor"] == mon), None)
        out[f"{mon}_monitor_latency_s"] = first["time_s"] - onset if first else None
    faulty = {f["ema"] for f in faults}
    t_pass = None
    if passive:
        t_pass = passive[0]["time_s"]
        out["passivation_latency_s"] = t_pass - onset
        out["passivated_faulty_ema"] = int(passive[0]["ema"] in faulty)
    if t_pass is not None and np.any(t >= t_pass):
        out["passivated_ema_force_max_abs_N"] = float(np.max(np.abs(signals[f"ema{passive[0]['ema']}/force_N"][t >= t_pass])))
    on = t >= onset
    if np.any(on):
        out["force_fight_max_abs_after_onset_N"] = float(np.max(np.abs(ff[on])))
        err = signals["surface/hinge_moment_N_m"] - signals["surface/hinge_moment_ref_N_m"]
        out["hinge_moment_error_max_abs_after_onset_N_m"] = float(np.max(np.abs(err[on])))
        before = on & (t <= (t_pass if t_pass is not None else np.inf))
        out["force_fight_max_abs_before_passivation_N"] = float(np.max(np.abs(ff[before]))) if np.any(before) else None
        if twin_signals is not None:
            n = min(len(t), len(twin_signals["time_s"]))
            on_n = on[:n]
            dff = ff[:n] - twin_signals["force_fight/true_N"][:n]
            dd = signals["surface/deflection_rad"][:n] - twin_signals["surface/deflection_rad"][:n]
            out["fault_force_fight_max_abs_N"] = float(np.max(np.abs(dff[before[:n]]))) if np.any(before[:n]) else None
            out["surface_deviation_max_abs_rad"] = float(np.max(np.abs(dd[on_n])))
            de = ((signals["surface/hinge_moment_N_m"][:n] - signals["surface/hinge_moment_ref_N_m"][:n])
                  - (twin_signals["surface/hinge_moment_N_m"][:n] - twin_signals["surface/hinge_moment_ref_N_m"][:n]))
            out["fault_hinge_moment_error_max_abs_N_m"] = float(np.max(np.abs(de[on_n])))
            last = slice(int(0.9 * n), n)
            out["surface_deviation_last10pct_rad"] = float(np.mean(np.abs(dd[last])))
    return out


def fault_summary(metrics: dict, n_faults: int) -> list[str]:
    """What a run's one-line summary says of its faults and monitors (``n_faults``: the scenario's)."""
    if "false_alarms" not in metrics:  # neither faults nor monitors
        return []
    out = []
    onset = metrics.get("fault_onset_s")
    if onset is not None:
        lat, passive = metrics.get("fault_detection_latency_s"), metrics.get("passivation_latency_s")
        clause = (f"fault at {onset:.3f} s detected after {lat * 1e3:.1f} ms" if lat is not None
                  else f"fault at {onset:.3f} s missed by the monitors")
        if passive is not None:
            clause += f", EMA passivated after {passive * 1e3:.1f} ms"
        out.append(clause)
    elif n_faults:
        out.append("no fault applied (its trigger did not come)")
    alarms = metrics.get("false_alarms") or 0
    if alarms:
        out.append(f"{alarms} false alarm{'s' if alarms > 1 else ''}")
    return out
