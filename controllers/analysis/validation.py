"""What a run with the force-fight feedback on adds to its metrics and figures.

- Always (feedback on): the gains, the predicted -3 dB bandwidth and the margins of the loop as run
  (bus latency of the rig, load-cell filter), from :mod:`rigsim.controllers.design.robustness`.
- When the force-fight reference ΔF* is a chirp (Fig. 10): the measured frequency response ΔF/ΔF*
  by the H1 estimator, H1 = S_uy / S_uu (Welch cross and auto spectra, Hann windows of
  ``H1_SEGMENT_S``, half overlap), its coherence, and the measured -3 dB bandwidth, taken where the
  coherence exceeds ``MIN_COHERENCE`` and the chirp has swept. y is the true force fight.
"""

from __future__ import annotations

import math

import numpy as np

from rigsim.model.frequency_response import H1_SEGMENT_S, MIN_COHERENCE, h1_estimate, measured_bandwidth_Hz  # noqa: F401
from rigsim.model.trajectory import Chirp
from rigsim.controllers.design.feedback import run_outcome
from rigsim.controllers.design.friction import QuasiLinearLoop, quasi_linear_bandwidth_Hz

def feedback_analysis(result, settings=None) -> tuple[dict, dict]:
    """(metrics, data for figures) of a run with the feedback on (``settings``: its
    ``controllers.feedback``, default the scenario's)."""
    sc, rig = result.scenario, result.rig
    st = settings if settings is not None else sc.controllers.feedback
    _, loop, metrics = run_outcome(rig, st)
    data = {"loop": loop}
    ref = sc.controllers.force_fight_reference
    s = result.signals
    t = s["time_s"]
    fs = sc.log_rate_Hz
    win = (t >= ref.start_s) & (t <= ref.start_s + ref.duration_s) if isinstance(ref, Chirp) else None
    # a run cut short (e.g. --set duration_s=...) before two H1 segments of the sweep has no estimate
    if win is not None and np.count_nonzero(win) >= 2 * H1_SEGMENT_S * fs:
        f, H, coh = h1_estimate(s["force_fight/reference_N"][win], s["force_fight/true_N"][win], fs)
        f_lo, f_hi = min(ref.start_frequency_Hz, ref.end_frequency_Hz), max(ref.start_frequency_Hz, ref.end_frequency_Hz)
        bw = measured_bandwidth_Hz(f, H, coh, f_lo, f_hi)
        metrics["bandwidth_3db_measured_Hz"] = bw
        band = (f >= 2 * f_lo) & (f <= min(metrics["bandwidth_3db_predicted_Hz"], f_hi)) & (coh >= MIN_COHERENCE)
        model = loop.closed_loop(2 * math.pi * f[band])
        dev = 20 * np.log10(np.abs(H[band])) - 20 * np.log10(np.abs(model))
        metrics["frequency_response_max_deviation_dB"] = float(np.max(np.abs(dev))) if dev.size else math.nan
        data.update(f=f, H=H, coh=coh, f_range=(f_lo, f_hi))
        if rig.ema.drivetrain.friction:
            # the dry friction's describing function at this run's excitation: the chirp's amplitude about
            # the rod load the hinge moment puts on each EMA
            load_N = abs(float(np.mean(s["surface/hinge_moment_ref_N_m"][win]))) / (rig.ema_count * rig.surface.lever_arm_m)
            ql = QuasiLinearLoop.of(loop, rig, ref.amplitude, load_N)
            bw_f = quasi_linear_bandwidth_Hz(ql)
            metrics["bandwidth_3db_predicted_with_friction_Hz"] = bw_f
            band = (f >= 2 * f_lo) & (f <= min(bw, f_hi)) & (coh >= MIN_COHERENCE)
            dev = 20 * np.log10(np.abs(H[band])) - 20 * np.log10(np.abs(ql.closed_loop(2 * math.pi * f[band])))
            metrics["frequency_response_max_deviation_with_friction_dB"] = (float(np.max(np.abs(dev))) if dev.size
                                                                           else math.nan)
            data["friction_loop"] = ql
    return metrics, data


def frequency_response_figure(result, data: dict, path):
    """Fig. 10: measured |ΔF/ΔF*| with coherence over the closed-loop model."""
    from rigsim.outputs.figures import save  # MuJoCo, matplotlib: loaded only where needed
    import matplotlib.pyplot as plt  # matplotlib: loaded only where needed

    f, H, coh, loop = data["f"], data["H"], data["coh"], data["loop"]
    f_lo, f_hi = data["f_range"]
    keep = (f >= f_lo) & (f <= f_hi) & (coh >= MIN_COHERENCE)
    fm = np.logspace(np.log10(f_lo), np.log10(f_hi), 800)
    T = loop.closed_loop(2 * math.pi * fm)
    m = result.metrics
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(8, 8), sharex=True, gridspec_kw={"height_ratios": [3, 2, 1]})
    a1.semilogx(fm, 20 * np.log10(np.abs(T)), "k-", label="closed-loop linear model (Eq. 9, no dry friction)")
    ql = data.get("friction_loop")
    Tq = ql.closed_loop(2 * math.pi * fm) if ql is not None else None
    if Tq is not None:
        a1.semilogx(fm, 20 * np.log10(np.abs(Tq)), "-", color="C1",
                    label=f"with the dry friction's describing function ({ql.amplitude_N / 1e3:g} kN about {ql.load_N / 1e3:.2f} kN)")
    a1.semilogx(f[keep], 20 * np.log10(np.abs(H[keep])), ".", ms=3, label=f"simulated rig (H1 estimate, coherence >= {MIN_COHERENCE})")
    a1.axhline(-3, color="0.5", ls=":", lw=0.8)
    a1.set_ylabel("|ΔF/ΔF*| [dB]")
    a1.set_ylim(-30, 10)
    with_f = (f", with friction {m['bandwidth_3db_predicted_with_friction_Hz']:.2f} Hz"
              if math.isfinite(m.get("bandwidth_3db_predicted_with_friction_Hz") or math.nan) else "")
    a1.set_title(f"Force-fight closed loop |ΔF/ΔF*|, the chirp against the design model\n-3 dB bandwidth: predicted "
                 f"{m.get('bandwidth_3db_predicted_Hz', math.nan):.2f} Hz{with_f}, measured "
                 f"{m.get('bandwidth_3db_measured_Hz', math.nan):.2f} Hz", fontsize=10)
    a1.legend()
    a2.semilogx(fm, np.degrees(np.unwrap(np.angle(T))), "k-")
    if Tq is not None:
        a2.semilogx(fm, np.degrees(np.unwrap(np.angle(Tq))), "-", color="C1")
    a2.semilogx(f[keep], np.degrees(np.unwrap(np.angle(H[keep]))), ".", ms=3)
    a2.set_ylabel("phase [deg]")
    band = (f >= f_lo) & (f <= f_hi)
    a3.semilogx(f[band], coh[band], ".", ms=3)
    a3.axhline(MIN_COHERENCE, color="0.5", ls=":", lw=0.8)
    a3.set_ylabel("coherence")
    a3.set_xlabel("frequency [Hz]")
    a3.set_ylim(0, 1.05)
    for a in (a1, a2, a3):
        a.grid(True, which="both", alpha=0.3)
    return save(fig, path)
