"""PNG figures of a run (matplotlib, headless Agg backend). Labels are the signal names."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .sim import RunResult  # noqa: E402


ENVELOPE_BINS = 2000  # a 9-inch axis at 110 dpi is ~1000 pixels wide: 2 extremes a pixel or more


def envelope(t: np.ndarray, y: np.ndarray, bins: int = ENVELOPE_BINS) -> tuple[np.ndarray, np.ndarray]:
    """The samples a line plot of (t, y) needs: each of ``bins`` equal runs keeps its minimum and its
    maximum, in time order, so peaks and the band of a noisy signal look as with every sample. A
    90 s run at 1 kHz draws 4000 points instead of 90000 (its figures took 7 s; now ~1 s)."""
    n = len(y)
    m = n // bins
    if m < 4:
        return t, y
    cut = bins * m
    Y = y[:cut].reshape(bins, m)
    a, b = Y.argmin(axis=1), Y.argmax(axis=1)
    base = np.arange(bins) * m
    idx = np.concatenate([np.column_stack([base + np.minimum(a, b), base + np.maximum(a, b)]).ravel(),
                          np.arange(cut, n)])
    return t[idx], y[idx]


def _plot(ax, t, y, *args, **kwargs):
    return ax.plot(*envelope(np.asarray(t), np.asarray(y)), *args, **kwargs)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def force_fight(result: RunResult, path: Path) -> Path:
    s, t = result.signals, result.time_s
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for e in result.builds:
        _plot(a1, t, s[f"{e}/force_N"] / 1e3, label=f"{e}/force_N")
    a1.set_ylabel("actuator force [kN] (compression +)")
    a1.legend(loc="best")
    a1.grid(True, alpha=0.3)
    _plot(a2, t, s["force_fight/measured_N"], lw=0.6, alpha=0.7, label="force_fight/measured_N (load cells)")
    _plot(a2, t, s["force_fight/true_N"], label="force_fight/true_N")
    _plot(a2, t, s["truth/static_force_fight_N"], "k--", label="truth/static_force_fight_N (Eq. 10 x true mismatch)")
    a2.set_ylabel("ΔF = F1 - F2 [N]" if len(result.builds) == 2 else "ΔF = F1 - mean of the others [N]")
    a2.set_xlabel("time [s]")
    a2.legend(loc="best")
    a2.grid(True, alpha=0.3)
    m = result.metrics
    a1.set_title(f"{result.scenario.name}: force fight RMS {m['force_fight_rms_N']:.1f} N, "
                 f"peak {m['force_fight_max_abs_N']:.1f} N")
    return _save(fig, path)


def positions(result: RunResult, path: Path) -> Path:
    s, t = result.signals, result.time_s
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    _plot(a1, t, s["ema1/position_ref_m"] * 1e3, "k--", label="ema1/position_ref_m")
    for e in result.builds:
        _plot(a1, t, s[f"{e}/rod/position_m"] * 1e3, label=f"{e}/rod/position_m")
    a1.set_ylabel("rod position [mm]")
    a1.legend(loc="best")
    # the force fight expressed as a position mismatch (Eq. 10) against the static mismatch injected:
    # where they differ, the force fight is dynamic (tracking-lag differences from parameter mismatch)
    k = result.rig.series_stiffness_N_per_m
    _plot(a2, t, s["force_fight/true_N"] / k * 1e6, label="force_fight/true_N / (k_s k_h/(k_s+k_h))")
    _plot(a2, t, s["truth/mismatch_m"] * 1e6, "k--", label="truth/mismatch_m (static, injected)")
    a2.set_ylabel("output mismatch [µm]")
    a2.legend(loc="best")
    _plot(a3, t, np.degrees(s["surface/deflection_rad"]), label="surface/deflection_rad")
    a3.set_ylabel("deflection [deg]")
    a3.set_xlabel("time [s]")
    for a in (a1, a2, a3):
        a.grid(True, alpha=0.3)
    return _save(fig, path)


def hinge_moment(result: RunResult, path: Path) -> Path:
    s, t = result.signals, result.time_s
    fig, ax = plt.subplots(figsize=(9, 4))
    _plot(ax, t, s["surface/hinge_moment_ref_N_m"] / 1e3, "k--", label="surface/hinge_moment_ref_N_m")
    _plot(ax, t, s["surface/hinge_moment_N_m"] / 1e3, label="surface/hinge_moment_N_m (load actuators)")
    ax.set_ylabel("hinge moment [kN·m]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="best")
    ax.grid(True, alpha=0.3)
    return _save(fig, path)


def motors(result: RunResult, path: Path) -> Path:
    s, t = result.signals, result.time_s
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for e in result.builds:
        _plot(a1, t, s[f"{e}/motor/current_q_A"], label=f"{e}/motor/current_q_A")
        _plot(a2, t, s[f"{e}/motor/speed_rad_s"], label=f"{e}/motor/speed_rad_s")
        _plot(a3, t, s[f"{e}/motor/voltage_q_V"], label=f"{e}/motor/voltage_q_V")
    a1.set_ylabel("I_q [A]")
    a2.set_ylabel("speed [rad/s]")
    a3.set_ylabel("V_q [V]")
    a3.set_xlabel("time [s]")
    for a in (a1, a2, a3):
        a.legend(loc="best")
        a.grid(True, alpha=0.3)
    return _save(fig, path)


def feedback(result: RunResult, path: Path) -> Path:
    """What the feedback found against what was injected: Δx* against the true mismatch (and its sensor floor)."""
    s, t = result.signals, result.time_s
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    _plot(a1, t, s["feedback/correction_m"] * 1e6, label="feedback/correction_m (Δx* applied)")
    _plot(a1, t, -s["truth/mismatch_m"] * 1e6, "k--", label="-truth/mismatch_m (what nulls the true ΔF)")
    a1.set_ylabel("position [µm]")
    a1.legend(loc="best")
    _plot(a2, t, s["force_fight/reference_N"], "k--", label="force_fight/reference_N (ΔF*)")
    _plot(a2, t, s["force_fight/measured_N"], lw=0.6, alpha=0.7, label="force_fight/measured_N")
    _plot(a2, t, s["force_fight/true_N"], label="force_fight/true_N")
    a2.set_ylabel("ΔF [N]")
    a2.set_xlabel("time [s]")
    a2.legend(loc="best")
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
    a1.set_title("force-fight feedback: the correction differs from the true mismatch by what the "
                 "load-cell errors make it see", fontsize=9)
    return _save(fig, path)


ALL = {"force_fight.png": force_fight, "positions.png": positions, "hinge_moment.png": hinge_moment,
       "motors.png": motors}


def write_all(result: RunResult, folder: Path) -> list[Path]:
    """The rig's figures, then each controller's own (:meth:`rigsim.controllers.interface.Controller.figures`)."""
    paths = [fn(result, folder / name) for name, fn in ALL.items()]
    for ctl in result.controllers:
        paths += [p for p in ctl.figures(result, result.analysis.get(ctl.name, {}), folder) if p is not None]
    return paths


def sweep_figures(rows: list[dict], varied: list[str], metrics: list[str], grid: dict, folder: Path) -> list[Path]:
    """Each metric against each varied parameter (failed points marked), and a heat map per metric
    when the sweep is a two-parameter grid."""
    paths = []
    ok = [r for r in rows if r["status"] == "completed"]
    bad = [r for r in rows if r["status"] != "completed"]
    for m in metrics:
        fig, axes = plt.subplots(1, len(varied), figsize=(4.5 * len(varied), 3.8), squeeze=False)
        for ax, k in zip(axes[0], varied):
            xs = [r[k] for r in ok if isinstance(r[k], (int, float))]
            ys = [r[m] for r in ok if isinstance(r[k], (int, float))]
            ax.plot(xs, ys, "o", ms=4)
            for r in bad:
                if isinstance(r[k], (int, float)):
                    ax.axvline(r[k], color="r", alpha=0.3, lw=0.8)
            ax.set_xlabel(k)
            ax.set_ylabel(m)
            ax.grid(True, alpha=0.3)
        if bad:
            axes[0][0].set_title(f"{len(bad)} failed point(s): red lines", fontsize=8, color="r")
        paths.append(_save(fig, folder / f"summary_{m}.png"))
    if len(grid) == 2:
        (k1, v1), (k2, v2) = grid.items()
        for m in metrics:
            Z = np.full((len(v2), len(v1)), np.nan)
            for r in ok:
                if r[k1] in v1 and r[k2] in v2:
                    Z[v2.index(r[k2]), v1.index(r[k1])] = r[m]
            fig, ax = plt.subplots(figsize=(6.5, 5))
            im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(v1)), [f"{v:.3g}" for v in v1])
            ax.set_yticks(range(len(v2)), [f"{v:.3g}" for v in v2])
            ax.set_xlabel(k1)
            ax.set_ylabel(k2)
            for (a, b), z in np.ndenumerate(Z):
                ax.text(b, a, "failed" if np.isnan(z) else f"{z:.3g}", ha="center", va="center", fontsize=7, color="w")
            fig.colorbar(im, ax=ax, label=m)
            paths.append(_save(fig, folder / f"heatmap_{m}.png"))
    return paths
