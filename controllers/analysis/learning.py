"""What a run with the GRNN feedforward adds: identification against the injected truth, hand-over,
convergence, and the figures of Fig. 12-14.

The network estimates the mismatch m(F, x_rod) (``feedforward/identified_mismatch_m``); the simulator
knows the true one (``truth/mismatch_m``, :mod:`rigsim.model.truth`). Identification error: the final
network evaluated at every operating point the run visited (the excited region, as the rig computer
saw it: mean load-cell force, mean measured stroke), against the truth at those points; its floor: the
least-squares fit of the same network's activations to the truth at the same points.
"""

from __future__ import annotations

import math

import numpy as np

from rigsim.model import truth
from rigsim.simulation.metrics import rms as _rms

EVAL_STEP_S = 0.01  # operating points sampled every 10 ms for the identification error
LAST_FRACTION = 0.1  # "end of learning": the last 10 % of the run


def network(result):
    """The network the run's GRNN feedforward learnt (its final weights); None: no GRNN ran."""
    return getattr(result.controller("feedforward"), "net", None)


def _mean_over_emas(result, signal: str) -> np.ndarray:
    return sum(result.signals[f"{e}/{signal}"] for e in result.builds) / len(result.builds)


def coordinate1_weights(result) -> np.ndarray:
    """The logged weights of force-fight coordinate 1's network (the logged rows hold every
    coordinate's network in turn: one for two EMAs)."""
    return result.arrays["grnn/weights_m"][:, :network(result).n_neurons]


def network_inputs(result) -> np.ndarray:
    """(n, d) operating points as the network saw them (means over the EMAs), from the logged signals."""
    cols = []
    for inp in network(result).inputs:
        if inp.name == "force":
            cols.append(_mean_over_emas(result, "load_cell/force_N"))
        elif inp.name == "stroke":  # the position the loops use: LVDT or resolver (rig.sensors.position_feedback)
            cols.append(_mean_over_emas(result, "position_meas_m"))
        else:
            cols.append(result.rig.ema.drivetrain.ratio_m_per_rad * _mean_over_emas(result, "motor/speed_rad_s"))
    return np.stack(cols, axis=1)


def true_mismatch(result, stroke_m, force_N) -> np.ndarray:
    imps = {e: getattr(result.scenario.imperfections, e) for e in result.builds}
    return truth.mismatch_m(stroke_m, force_N, imps, result.builds, result.rig)


def _input_index(result, name: str) -> int | None:
    names = [i.name for i in network(result).inputs]
    return names.index(name) if name in names else None


def backlash_step(result, theta: np.ndarray | None = None) -> tuple[float, float, float]:
    """(identified, true step height of the mismatch across F = 0 [m], at force F_s [N]).

    Heights are m(x, +F_s) - m(x, -F_s) at F_s = the first non-zero force centre, averaged over the
    strokes the run visited (other inputs, e.g. speed, at 0). ``theta``: weights (n_samples, N) to
    evaluate instead of the final ones; then the identified height is an array over them."""
    kf, kx = _input_index(result, "force"), _input_index(result, "stroke")
    if kf is None:
        return math.nan, math.nan, math.nan
    net = network(result)
    centres = net.centres_physical()[kf]
    f_s = float(np.min(centres[centres > 0]))
    q = network_inputs(result)
    strokes = np.quantile(q[:, kx], np.linspace(0.05, 0.95, 19)) if kx is not None else np.zeros(1)
    pts = np.zeros((len(strokes), 2, len(net.inputs)))
    if kx is not None:
        pts[:, :, kx] = strokes[:, None]
    pts[:, 0, kf], pts[:, 1, kf] = f_s, -f_s
    if theta is not None:
        A = net.activations(pts)  # (strokes, 2, N)
        ident = np.mean(np.einsum("sfn,kn->ksf", A, theta)[:, :, 0] - np.einsum("sfn,kn->ksf", A, theta)[:, :, 1],
                        axis=1)
    else:
        nn = net.output(pts)
        ident = float(np.mean(nn[:, 0] - nn[:, 1]))
    tr = true_mismatch(result, strokes, np.full_like(strokes, f_s)) - true_mismatch(result, strokes, np.full_like(strokes, -f_s))
    return ident, float(np.mean(tr)), f_s


def identification_floor_m(activations: np.ndarray, m_true: np.ndarray) -> np.ndarray:
    """The residual of the best any weights of the network reach at these points: the least-squares fit of
    the activations (n, N) to the true mismatch (n,) [m]."""
    theta, *_ = np.linalg.lstsq(activations, m_true, rcond=None)
    return activations @ theta - m_true


def learning_metrics(result) -> dict:
    s, t = result.signals, result.time_s
    if not len(t):
        return {}
    every = max(1, int(round(EVAL_STEP_S * result.scenario.log_rate_Hz)))
    q = network_inputs(result)[::every]
    m_true = s["truth/mismatch_m"][::every]
    m_id = network(result).output(q)
    err = m_id - m_true
    floor = identification_floor_m(network(result).activations(q), m_true)
    last = t >= t[-1] * (1 - LAST_FRACTION)
    fb_rms = _rms(s["feedback/correction_m"][last]) if "feedback/correction_m" in s else 0.0
    ff_rms = _rms(s["feedforward/correction_m"][last])
    W, wt = coordinate1_weights(result), result.arrays["grnn/weights_time_s"]
    span = float(np.max(np.abs(W))) if W.size else 0.0
    if len(wt) > 1 and span > 0:
        k0 = int(np.searchsorted(wt, wt[-1] * (1 - LAST_FRACTION)))
        settle = float(np.max(np.abs(W[-1] - W[k0])) / span)
    else:
        settle = math.nan
    # convergence: how much the identified surface still moved over the visited points in the last 10 %
    if len(wt) > 1:
        k0 = int(np.searchsorted(wt, wt[-1] * (1 - LAST_FRACTION)))
        moved = network(result).output(q, W[k0]) - m_id
        surface_change = _rms(moved) / _rms(m_true) if _rms(m_true) > 0 else math.nan
    else:
        surface_change = math.nan
    ident_step, true_step, f_s = backlash_step(result)
    return {
        "identification_error_rms_m": _rms(err),
        "identification_error_relative": _rms(err) / _rms(m_true) if _rms(m_true) > 0 else math.nan,
        "true_mismatch_rms_visited_m": _rms(m_true),
        "identification_floor_relative": _rms(floor) / _rms(m_true) if _rms(m_true) > 0 else math.nan,
        "handover_ratio_last10pct": fb_rms / ff_rms if ff_rms > 0 else math.nan,
        "feedback_correction_rms_last10pct_m": fb_rms,
        "feedforward_correction_rms_last10pct_m": ff_rms,
        "weights_change_last10pct_relative": settle,
        "weights_max_abs_m": span,
        "identified_surface_change_last10pct_relative": surface_change,
        "identified_backlash_step_m": ident_step,
        "true_backlash_step_m": true_step,
        "backlash_step_force_N": f_s,
        "observer_error_rms_last10pct_N": _rms(s["feedforward/observer_error_N"][last]),
        "identification_time_to_90pct_s": time_to_identify_s(learning_progress(result)),
    }


PROGRESS_SAMPLES = 300  # weight samples the progress curves are evaluated at (at most)
HANDOVER_WINDOW_S = 5.0  # the hand-over ratio against time: RMS over this window ending at each sample
PROGRESS_FRACTION = 0.9  # "identified": 90 % of the way from the initial to the final identification error


def learning_progress(result) -> dict[str, np.ndarray]:
    """How the learning went, against time (at up to ``PROGRESS_SAMPLES`` logged weight samples):

    - ``identification_error_rms_m``: the network with the weights of that time, at every operating
      point the whole run visits, against the truth there (the final value is the metric's);
    - ``identified_backlash_step_m``: :func:`backlash_step` of the weights of that time;
    - ``handover_ratio``: RMS of the feedback correction over that of the feedforward, over the
      ``HANDOVER_WINDOW_S`` before that time.
    """
    s, t = result.signals, result.time_s
    W, wt = coordinate1_weights(result), result.arrays["grnn/weights_time_s"]
    if len(wt) < 2 or not len(t):
        return {}
    pick = np.unique(np.linspace(0, len(wt) - 1, min(PROGRESS_SAMPLES, len(wt))).round().astype(int))
    Wp, tp = W[pick], wt[pick]
    every = max(1, int(round(EVAL_STEP_S * result.scenario.log_rate_Hz)))
    A = network(result).activations(network_inputs(result)[::every])
    err = A @ Wp.T - s["truth/mismatch_m"][::every][:, None]
    ident_step, _, _ = backlash_step(result, Wp)
    fb = s.get("feedback/correction_m", np.zeros_like(t))
    ff = s["feedforward/correction_m"]
    c_fb, c_ff = np.concatenate([[0.0], np.cumsum(fb ** 2)]), np.concatenate([[0.0], np.cumsum(ff ** 2)])
    i1 = np.searchsorted(t, tp, side="right")
    i0 = np.searchsorted(t, tp - HANDOVER_WINDOW_S, side="left")
    n = np.maximum(i1 - i0, 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        handover = np.sqrt((c_fb[i1] - c_fb[i0]) / n) / np.sqrt((c_ff[i1] - c_ff[i0]) / n)
    return {"time_s": tp, "identification_error_rms_m": np.sqrt(np.mean(err ** 2, axis=0)),
            "identified_backlash_step_m": np.asarray(ident_step, float), "handover_ratio": handover}


def time_to_identify_s(progress: dict) -> float:
    """The first time the identification error has come ``PROGRESS_FRACTION`` of the way from its initial
    to its final value (NaN when it did not improve)."""
    if not progress:
        return math.nan
    e, tp = progress["identification_error_rms_m"], progress["time_s"]
    if not e[-1] < e[0]:
        return math.nan
    target = e[-1] + (1.0 - PROGRESS_FRACTION) * (e[0] - e[-1])
    return float(tp[np.argmax(e <= target)])


# ---------------------------------------------------------------- figures

def weights_figure(result, path):
    """Fig. 12: every weight over time as an image (neuron × time: 49 lines on a 10-colour cycle cannot be
    told apart), and the final weights on the network's input grid (force × stroke; with a third input,
    its middle slice, which is said)."""
    from rigsim.outputs.figures import TITLE_SIZE, save  # MuJoCo, matplotlib: loaded only where needed
    import matplotlib.pyplot as plt  # matplotlib: loaded only where needed

    W, wt = coordinate1_weights(result), result.arrays["grnn/weights_time_s"]
    net = network(result)
    n = net.n_centres
    lim = max(float(np.max(np.abs(W))) * 1e6, 1e-3)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.8), gridspec_kw={"width_ratios": [1.6, 1.0]})
    im = a1.imshow(W.T * 1e6, aspect="auto", origin="lower", cmap="RdBu_r", vmin=-lim, vmax=lim,
                   extent=(wt[0], wt[-1] if len(wt) > 1 else wt[0] + 1.0, -0.5, W.shape[1] - 0.5),
                   interpolation="nearest")
    a1.set_xlabel("time [s]")
    a1.set_ylabel("neuron (row-major over the input grid)")
    a1.set_title(f"{result.scenario.name}: the {W.shape[1]} GRNN weights over time\n(change over the last 10 %: "
                 f"{result.metrics.get('weights_change_last10pct_relative', math.nan) * 100:.1f} % of the largest)",
                 fontsize=TITLE_SIZE)
    fig.colorbar(im, ax=a1, label="weight Θ_i [µm]")
    final = W[-1].reshape((n,) * len(net.inputs))
    names = [i.name for i in net.inputs]
    slice_note = ""
    if final.ndim > 2:  # the middle of each further input
        idx = tuple([slice(None), slice(None)] + [n // 2] * (final.ndim - 2))
        centre = [net.centres_physical()[k][n // 2] for k in range(2, final.ndim)]
        slice_note = ", " + ", ".join(f"{names[k]} = {c:.3g}" for k, c in zip(range(2, final.ndim), centre))
        final = final[idx]
    c0, c1 = net.centres_physical()[0], net.centres_physical()[1]
    scale = (1e-3, "kN") if names[0] == "force" else (1.0, "")
    a2.imshow(final.T * 1e6, origin="lower", cmap="RdBu_r", vmin=-lim, vmax=lim, aspect="auto")
    a2.set_xticks(range(n), [f"{v * scale[0]:.1f}" for v in c0], fontsize=8)
    a2.set_yticks(range(n), [f"{v * 1e3:.0f}" if names[1] == "stroke" else f"{v:.3g}" for v in c1], fontsize=8)
    a2.set_xlabel(f"{names[0]} centre [{scale[1]}]" if scale[1] else f"{names[0]} centre")
    a2.set_ylabel(f"{names[1]} centre [mm]" if names[1] == "stroke" else f"{names[1]} centre")
    for i in range(n):
        for j in range(n):
            a2.text(i, j, f"{final[i, j] * 1e6 + 0.0:.0f}".replace("-0", "0") if abs(final[i, j]) < 0.5e-6
                    else f"{final[i, j] * 1e6:.0f}", ha="center", va="center", fontsize=6)
    a2.set_title(f"final weights on the input grid [µm]{slice_note}", fontsize=TITLE_SIZE)
    return save(fig, path)


def _nice_levels(lim: float, n: int = 12) -> np.ndarray:
    """Symmetric contour levels at round values covering ±lim (ticks 20, 40, ... rather than 26.67)."""
    from matplotlib.ticker import MaxNLocator  # matplotlib: loaded only where needed

    return MaxNLocator(nbins=n, symmetric=True, steps=[1, 2, 2.5, 5, 10]).tick_values(-lim, lim)


def surface_figure(result, path):
    """Fig. 13 with Fig. 6: the identified mismatch over force and stroke beside the true one, and their
    difference with the operating points visited; the neuron centres over the input space (+), all in
    one diverging colour map at round levels."""
    from rigsim.outputs.figures import TITLE_SIZE, save  # MuJoCo, matplotlib: loaded only where needed
    import matplotlib.pyplot as plt  # matplotlib: loaded only where needed

    net = network(result)
    kf, kx = _input_index(result, "force"), _input_index(result, "stroke")
    if kf is None or kx is None:
        return None
    q = network_inputs(result)
    F = np.linspace(q[:, kf].min(), q[:, kf].max(), 121)
    X = np.linspace(q[:, kx].min(), q[:, kx].max(), 81)
    FF, XX = np.meshgrid(F, X)
    pts = np.zeros(FF.shape + (len(net.inputs),))
    pts[..., kf], pts[..., kx] = FF, XX
    ident = net.output(pts)
    tru = true_mismatch(result, XX, FF)
    # the colour range of both panels (a scenario without a static mismatch has a zero truth: friction_reversal)
    lim = max(np.nanmax(np.abs(tru)), np.nanmax(np.abs(ident)), 1e-9) * 1e6
    levels = _nice_levels(lim)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.9), sharey=True, layout="constrained")  # titles, colour bars
    cf, cx = (net.centres_physical()[k] for k in (kf, kx))
    CF, CX = np.meshgrid(cf, cx)
    for ax, Z, title in ((axes[0], ident, "identified by the GRNN"), (axes[1], tru, "true (injected)")):
        cs = ax.contourf(FF / 1e3, XX * 1e3, Z * 1e6, levels=levels, cmap="RdBu_r", extend="both")
        ax.set_title(f"{title} [µm]", fontsize=TITLE_SIZE)
        ax.set_xlabel("force F [kN]")
    axes[0].plot(CF.ravel() / 1e3, CX.ravel() * 1e3, "k+", ms=6, mew=0.8)
    axes[0].set_title("identified by the GRNN [µm]; + neuron centres (Fig. 6)", fontsize=TITLE_SIZE)
    for ax in axes:  # the visited range (the network's own reaches beyond it)
        ax.set_xlim(F[0] / 1e3, F[-1] / 1e3)
        ax.set_ylim(X[0] * 1e3, X[-1] * 1e3)
    fig.colorbar(cs, ax=axes[:2], shrink=0.9, label="mismatch [µm]")
    diff = (ident - tru) * 1e6
    dlevels = _nice_levels(max(np.nanmax(np.abs(diff)), 1e-3))
    d = axes[2].contourf(FF / 1e3, XX * 1e3, diff, levels=dlevels, cmap="RdBu_r", extend="both")
    fig.colorbar(d, ax=axes[2], shrink=0.9, label="identified − true [µm]")
    axes[2].plot(q[::50, kf] / 1e3, q[::50, kx] * 1e3, "k.", ms=1, alpha=0.4)
    axes[2].set_title("identified − true [µm], with the points visited", fontsize=TITLE_SIZE)
    axes[2].set_xlabel("force F [kN]")
    axes[0].set_ylabel("stroke x_rod [mm]")
    m = result.metrics
    # the other inputs (a speed input) are held at 0 in these maps: said, as the weights figure says it
    others = [i.name for k, i in enumerate(net.inputs) if k not in (kf, kx)]
    slice_note = f" ({', '.join(others)} = 0 slice)" if others else ""
    fig.suptitle(f"{result.scenario.name}: identified mismatch{slice_note}, error "
                 f"{m.get('identification_error_rms_m', math.nan) * 1e6:.2f} µm RMS "
                 f"({m.get('identification_error_relative', math.nan) * 100:.1f} % of the true mismatch)")
    return save(fig, path, tight_layout=False)


def transitions_figure(result, path):
    """Fig. 14: feedback and feedforward corrections and the force fight around the last force-sign change
    (the tensile/compressive transition, where the backlash acts), or over the last 10 % of the run
    when the force keeps its sign."""
    from rigsim.outputs.figures import LEGEND, REFERENCE, TITLE_SIZE, save  # MuJoCo, matplotlib: loaded only where needed
    import matplotlib.pyplot as plt  # matplotlib: loaded only where needed

    s, t = result.signals, result.time_s
    f = _mean_over_emas(result, "force_N")
    cross = np.nonzero(np.sign(f[:-1]) * np.sign(f[1:]) < 0)[0]
    if len(cross):
        tc = t[cross[-1]]
        win = (t > tc - 1.0) & (t < tc + 1.0)
        where = f"around the last force-sign change, t = {tc:.1f} s"
    else:
        win = t >= t[-1] * (1 - LAST_FRACTION)
        where = f"over the last {LAST_FRACTION * 100:.0f} % (the force keeps its sign)"
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    if "feedback/correction_m" in s:
        a1.plot(t[win], s["feedback/correction_m"][win] * 1e6, color="C2", label="feedback correction (PI)")
    a1.plot(t[win], s["feedforward/correction_m"][win] * 1e6, color="C4", label="feedforward correction (GRNN)")
    a1.plot(t[win], -s["truth/mismatch_m"][win] * 1e6, **{**REFERENCE, "lw": 0.8},
            label="− injected mismatch (truth: what nulls the static ΔF)")
    a1.set_ylabel("position correction Δx* [µm]")
    a1.legend(**LEGEND)
    a2.plot(t[win], s["force_fight/true_N"][win], color="C3", lw=1.0, label="force fight, true [N] (left)")
    ax2 = a2.twinx()
    ax2.plot(t[win], f[win] / 1e3, color="0.6", lw=0.8, label="mean actuator force [kN] (right)")
    ax2.set_ylabel("mean actuator force [kN]\n(compression +)", color="0.4")
    a2.set_ylabel("force fight ΔF [N]")
    a2.set_xlabel("time [s]")
    lines = a2.get_legend_handles_labels(), ax2.get_legend_handles_labels()
    a2.legend(lines[0][0] + lines[1][0], lines[0][1] + lines[1][1], **{**LEGEND, "loc": "upper left"})
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
    a1.set_title(f"{result.scenario.name}: corrections and force fight {where}", fontsize=TITLE_SIZE)
    return save(fig, path)


def progress_figure(result, path):
    """The learning against time: identification error (with the 90 % time), the identified backlash
    step against the true one, and the hand-over from the feedback to the feedforward."""
    from rigsim.outputs.figures import LEGEND, TITLE_SIZE, save  # MuJoCo, matplotlib: loaded only where needed
    import matplotlib.pyplot as plt  # matplotlib: loaded only where needed

    p = learning_progress(result)
    if not p:
        return None
    tp = p["time_s"]
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    a1.plot(tp, p["identification_error_rms_m"] * 1e6, color="C4",
            label="network of that time against the truth, over every point the run visits")
    t90 = result.metrics.get("identification_time_to_90pct_s", math.nan)
    if math.isfinite(t90):
        a1.axvline(t90, color="0.4", ls=":", lw=1.0, label=f"90 % identified at {t90:.1f} s")
    a1.set_ylabel("identification error\nRMS [µm]")
    a1.set_ylim(bottom=0)
    a1.legend(**LEGEND)
    _, true_step, f_s = backlash_step(result)
    a2.plot(tp, p["identified_backlash_step_m"] * 1e6, color="C4", label="identified by the network")
    a2.axhline(true_step * 1e6, color="k", ls="--", lw=0.9, label="true (injected clearance)")
    a2.set_ylabel(f"backlash step\nm(+{f_s / 1e3:.2f} kN) − m(−{f_s / 1e3:.2f} kN) [µm]")
    a2.legend(**LEGEND)
    # one line: its meaning in the axes' title, not a legend beside the two-line y label
    a3.plot(tp, p["handover_ratio"], color="C2")
    a3.axhline(1.0, color="0.6", lw=0.8)
    a3.set_title("feedback / feedforward: below 1 the GRNN carries the correction", fontsize=TITLE_SIZE)
    a3.set_yscale("log")
    a3.set_ylabel(f"hand-over: RMS feedback /\nRMS feedforward ({HANDOVER_WINDOW_S:g} s)")
    a3.set_xlabel("time [s]")
    for a in (a1, a2, a3):
        a.grid(True, which="both", alpha=0.3)
    a1.set_title(f"{result.scenario.name}: GRNN learning progress\n(identification error, backlash step, "
                 "hand-over from the feedback)", fontsize=TITLE_SIZE)
    return save(fig, path)


def inputs_figure(result, path):
    """Fig. 11 with Fig. 6: the load and the stroke the network learns over, against time (two axes), and
    the operating point's path over the (force, stroke) plane with the neuron centres: what the
    trajectory covers, and where the network has no data."""
    from rigsim.outputs.figures import TITLE_SIZE, envelope, save  # MuJoCo, matplotlib: loaded only where needed
    import matplotlib.pyplot as plt  # matplotlib: loaded only where needed

    kf, kx = _input_index(result, "force"), _input_index(result, "stroke")
    if kf is None or kx is None:
        return None
    net, q, t = network(result), network_inputs(result), result.time_s
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.4), gridspec_kw={"width_ratios": [1.7, 1.0]})
    a1.plot(*envelope(t, q[:, kf] / 1e3), color="C3", lw=0.9, label="load: mean load-cell force")
    a1.set_xlabel("time [s]")
    a1.set_ylabel("force F [kN] (compression +)", color="C3")
    b1 = a1.twinx()
    b1.plot(*envelope(t, q[:, kx] * 1e3), color="C0", lw=0.9, label="stroke: mean measured rod position")
    b1.set_ylabel("stroke x_rod [mm]", color="C0")
    a1.set_title("load and stroke along the run (Fig. 11)", fontsize=TITLE_SIZE)
    lines = a1.get_legend_handles_labels(), b1.get_legend_handles_labels()
    a1.legend(lines[0][0] + lines[1][0], lines[0][1] + lines[1][1], loc="upper center", bbox_to_anchor=(0.5, -0.13),
              ncol=2, frameon=False)  # below the axes: the traces fill them
    a1.grid(True, alpha=0.3)
    step = max(1, len(q) // 20000)
    a2.plot(q[::step, kf] / 1e3, q[::step, kx] * 1e3, "-", color="0.55", lw=0.4, label="operating point")
    cf, cx = (net.centres_physical()[k] for k in (kf, kx))
    CF, CX = np.meshgrid(cf, cx)
    a2.plot(CF.ravel() / 1e3, CX.ravel() * 1e3, "k+", ms=7, mew=1.0, label="neuron centres")
    a2.set_xlabel("force F [kN]")
    a2.set_ylabel("stroke x_rod [mm]")
    a2.set_title(f"the (F, x) plane covered, {net.n_centres}×{net.n_centres} centres (Fig. 6)", fontsize=TITLE_SIZE)
    a2.legend(loc="upper right", framealpha=0.85)
    a2.grid(True, alpha=0.3)
    fig.suptitle(f"{result.scenario.name}: the GRNN's inputs", fontsize=TITLE_SIZE + 1)
    return save(fig, path)


def write_figures(result, folder) -> list:
    """The GRNN's figures; a frozen network (``learning = false``: a playback) has no weights figure and
    no learning progress (constant weights, a flat error: a large share of a playback stage's figure time)."""
    learning = result.scenario.controllers.grnn.learning
    paths = [weights_figure(result, folder / "grnn_weights.png") if learning else None,
             inputs_figure(result, folder / "grnn_inputs.png"),
             progress_figure(result, folder / "grnn_progress.png") if learning else None,
             surface_figure(result, folder / "grnn_surface.png"),
             transitions_figure(result, folder / "grnn_transitions.png")]
    return [p for p in paths if p is not None]


def stages_figure(results, path):
    """Fig. 15: the identified mismatch against force (at the median visited stroke) of every stage
    with a GRNN, with the true curves dashed in the same colour."""
    from rigsim.outputs.figures import save  # MuJoCo, matplotlib: loaded only where needed
    import matplotlib.pyplot as plt  # matplotlib: loaded only where needed

    fig, ax = plt.subplots(figsize=(9, 5))
    drawn = False
    for k, (name, r) in enumerate(results):
        if network(r) is None or _input_index(r, "force") is None:
            continue
        kf, kx = _input_index(r, "force"), _input_index(r, "stroke")
        q = network_inputs(r)
        F = np.linspace(q[:, kf].min(), q[:, kf].max(), 400)
        x = float(np.median(q[:, kx])) if kx is not None else 0.0
        pts = np.zeros((len(F), len(network(r).inputs)))
        pts[:, kf] = F
        if kx is not None:
            pts[:, kx] = x
        color = f"C{k % 10}"
        clearances = "/".join(f"{(b.surface_clearance_m + b.structure_clearance_m) * 1e6:.0f}" for b in r.builds.values())
        ax.plot(F / 1e3, network(r).output(pts) * 1e6, color=color, label=f"{name}: identified (clearance {clearances} µm)")
        ax.plot(F / 1e3, true_mismatch(r, np.full_like(F, x), F) * 1e6, "--", color=color, lw=0.9)
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("force F [kN] (compression +)")
    ax.set_ylabel("mismatch at the median stroke [µm]")
    ax.set_title("identified (solid) and true (dashed) mismatch, stage by stage")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return save(fig, path)
