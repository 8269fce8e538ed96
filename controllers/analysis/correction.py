"""The force-fight PI's figure of a run: its correction against the injected static mismatch (``feedback.png``).

What a simulator can show and a rig cannot: the correction the PI settles on beside the mismatch the
scenario injected, and the force fight it leaves, true and as the load cells see it.
"""

from __future__ import annotations

from pathlib import Path


def correction_figure(result, name: str, path: Path) -> Path:
    """Controller ``name``'s correction Δx* (coordinate 1) against minus the injected static mismatch, over
    the force fight (demanded, measured, true; its peak marked and inside the axis)."""
    import matplotlib.pyplot as plt  # matplotlib: only when a figure is drawn

    from rigsim.outputs.figures import LEGEND, MEASURED, REFERENCE, mark_peak, plot_line, robust_max, run_title, save  # MuJoCo, matplotlib: loaded only where needed

    s, t = result.signals, result.time_s
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    plot_line(a1, t, s[f"{name}/correction_m"] * 1e6, color="C2", lw=1.0, label="correction Δx* applied by the PI")
    plot_line(a1, t, -s["truth/mismatch_m"] * 1e6, **REFERENCE, label="− injected static mismatch (nulls the static ΔF)")
    a1.set_ylabel("position [µm]")
    a1.legend(**LEGEND)
    plot_line(a2, t, s["force_fight/reference_N"], **REFERENCE, label="demanded ΔF*")
    plot_line(a2, t, s["force_fight/measured_N"], label="measured (load cells)", **MEASURED)
    plot_line(a2, t, s["force_fight/true_N"], color="C3", lw=1.0, label="true")
    scale = robust_max(s["force_fight/true_N"], s["force_fight/reference_N"])
    peak = mark_peak(a2, result)  # the run's force_fight_max_abs_N, where it is, inside the axis
    lim = max(1.25 * scale, 1.08 * peak.abs_N if peak is not None else 0.0)
    a2.set_ylim(-lim, lim)
    a2.set_ylabel("force fight [N]")
    a2.set_xlabel("time [s]")
    a2.legend(**LEGEND)
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
    # no cause in the title: the correction departs from the static mismatch for dynamic mismatch
    # (imperfections), the chirp's ΔF*, and load-cell errors alike
    run_title(a1, result, "the PI's correction against the injected static mismatch, and the force fight")
    return save(fig, path)
