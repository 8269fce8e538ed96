"""Figures of a run (matplotlib, headless Agg backend; PNG at 200 dpi, or SVG/PDF: :func:`rigsim.outputs.figure_output.set_output`): titles '<scenario>: <what is shown>', legends in
words whose units are the axes', one colour and line style per EMA in every figure (``EMA_COLOURS``)."""

from __future__ import annotations

import csv
import json
import math
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rigsim.base.files import whole  # noqa: E402
from rigsim.model.names import ema_number  # noqa: E402
from rigsim.outputs.palette import EMA_RGB, GROUP_RGB, ema_hex  # noqa: E402
from rigsim.simulation.scenario import key_part  # noqa: E402
from rigsim.simulation.metrics import force_fight_peak, force_fights, unstable  # noqa: E402
from rigsim.simulation.result import RunResult  # noqa: E402


ENVELOPE_BINS = 2000  # a 9-inch axis at 200 dpi is ~1800 pixels wide: 2 extremes a pixel or more

# the output of every figure (the rig's, the controllers', sweeps, compare), set in one place
from rigsim.outputs.figure_output import OUTPUT  # noqa: E402

STYLE = {  # one style for every figure; sizes for a 9-inch figure shrunk to a page's text width (~0.7)
    "font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "xtick.labelsize": 9, "ytick.labelsize": 9,
    "legend.fontsize": 9, "lines.linewidth": 1.1, "axes.grid": False, "figure.dpi": 100,
    "svg.fonttype": "none",  # text stays text in SVG (editable, searchable)
    "pdf.fonttype": 42,      # TrueType fonts embedded in PDF (journals refuse Type 3)
}
plt.rcParams.update(STYLE)


def save(fig, path: Path, tight_layout: bool = True, **kwargs) -> Path:
    """Write ``fig`` to ``path`` with the chosen format's suffix and the figures' dpi, and close it;
    returns the path written. Before it is written, laid out so that nothing is hidden: a numerically
    constant series gets a fixed range (:func:`_constant_range`), a title wider than its axes (or a
    suptitle than the figure) is wrapped, and a legend that would cover data in its axes goes beside them
    (:func:`_clear_legends`)."""
    # laid out at the output's dpi: savefig then finds every text's extent in the canvas's renderer cache
    # (laid out at one dpi and drawn at another, each text would be measured twice: a good share of the
    # figure time)
    fig.set_dpi(OUTPUT["dpi"])
    for ax in fig.axes:
        _constant_range(ax)
    if tight_layout:
        # twice: the first layout can change an axis' ticks, and with them the room its labels need (a
        # y label cut off at the figure's edge)
        fig.tight_layout()
        fig.tight_layout()
    elif fig.get_layout_engine() is not None:  # constrained: its layout is made as it draws
        fig.draw_without_rendering()
    for step in (_clear_legends,) * 3 + (_wrap_titles, _clear_legends):  # again after a new layout: it moves "best" places
        if step(fig, fig.canvas.get_renderer()) and tight_layout:
            fig.tight_layout()
    path = Path(path).with_suffix("." + OUTPUT["format"])
    fig.savefig(path, dpi=OUTPUT["dpi"], **kwargs)
    plt.close(fig)
    return path


CONSTANT_SPAN = 1e-6  # data spanning less than this fraction of its magnitude: a constant (and round-off)


def _constant_range(ax) -> bool:
    """A y axis whose data is numerically constant (a held hinge moment: ±4e-8 kN·m of round-off on
    2 kN·m) gets ±10 % of the value (±1 about zero) and plain tick labels, instead of an axis of round-off
    under an offset ("1e−8+2"); True if it did."""
    if ax.get_yscale() != "linear" or not ax.get_autoscaley_on() or not (ax.lines or ax.collections):
        return False
    y0, y1 = ax.dataLim.intervaly
    if not (np.isfinite(y0) and np.isfinite(y1)) or y1 - y0 > CONSTANT_SPAN * max(abs(y0), abs(y1)):
        return False
    c = 0.5 * (y0 + y1)
    half = 0.1 * abs(c) if c else 1.0
    ax.set_ylim(c - half, c + half)
    fmt = ax.yaxis.get_major_formatter()
    if hasattr(fmt, "set_useOffset"):
        fmt.set_useOffset(False)
    return True


def _wrap_titles(fig, renderer) -> bool:
    """Wrap each axes' title wider than its axes, and the figure's suptitle wider than the figure, at
    spaces (titles that would run into each other or off the figure); True if it wrapped one."""
    done = False
    items = [(ax.title, ax.get_window_extent(renderer).width) for ax in fig.axes if ax.get_title()]
    if fig._suptitle is not None and fig._suptitle.get_text():
        items.append((fig._suptitle, 0.96 * fig.bbox.width))
    for text, room in items:
        width = text.get_window_extent(renderer).width
        if width <= room:
            continue
        lines = text.get_text().split("\n")
        longest = max(len(line) for line in lines)
        chars = max(12, int(longest * room / width) - 1)
        text.set_text("\n".join(w for line in lines for w in textwrap.wrap(line, chars) or [""]))
        done = True
    return done


def _hits(points: np.ndarray, box) -> bool:
    """Whether a polyline of display points (n×2, NaN breaks it) enters ``box`` (a point inside, or a
    segment across it: Liang–Barsky clipping of every segment)."""
    a, b = points[:-1], points[1:]
    if len(points) == 1:
        a = b = points
    keep = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1)
    a, d = a[keep], (b - a)[keep]
    lo, hi = np.zeros(len(a)), np.ones(len(a))
    inside = np.ones(len(a), bool)
    for p, q in ((-d[:, 0], a[:, 0] - box.x0), (d[:, 0], box.x1 - a[:, 0]),
                 (-d[:, 1], a[:, 1] - box.y0), (d[:, 1], box.y1 - a[:, 1])):
        zero = p == 0
        inside &= ~(zero & (q < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(zero, 0.0, q / np.where(zero, 1.0, p))
        lo = np.where(~zero & (p < 0), np.maximum(lo, r), lo)
        hi = np.where(~zero & (p > 0), np.minimum(hi, r), hi)
    return bool(np.any(inside & (lo <= hi)))


def _covers_data(ax, box) -> bool:
    """Whether a data line or marker of ``ax`` passes through ``box`` (display coordinates)."""
    from matplotlib.cbook import STEP_LOOKUP_MAP  # matplotlib: loaded only where needed

    for line in ax.get_lines():
        xy = np.asarray(line.get_xydata(), float)
        if line.get_visible() and len(xy):
            style = line.get_drawstyle()
            if style in STEP_LOOKUP_MAP and style != "default":  # drawn as steps: through their corners
                xy = np.column_stack(STEP_LOOKUP_MAP[style](xy[:, 0], xy[:, 1]))
            p = line.get_transform().transform(xy)
            if line.get_linestyle() in ("None", "none", "", " "):
                if any(_hits(p[k:k + 1], box) for k in range(len(p))):
                    return True
            elif _hits(p, box):
                return True
    for coll in ax.collections:
        if type(coll).__name__ == "PathCollection" and len(coll.get_offsets()):
            p = coll.get_offset_transform().transform(np.asarray(coll.get_offsets(), float))
            if any(_hits(p[k:k + 1], box) for k in range(len(p))):
                return True
    return False


def _clear_legends(fig, renderer) -> bool:
    """A legend inside its axes that covers a data line or marker there (or in a twin sharing its place)
    goes beside the axes, on the right, past a twin's labels (matplotlib's "best" place can be the least
    covered, not a free one); True if a legend moved."""
    from matplotlib.transforms import Bbox  # matplotlib: loaded only where needed

    moved = False
    for ax in fig.axes:
        leg = ax.get_legend()
        if leg is None or not leg.get_visible():
            continue
        ab = ax.get_window_extent(renderer)
        twins = [o for o in fig.axes if o is not ax and np.allclose(o.get_position().bounds, ax.get_position().bounds)]
        if getattr(leg, "_beside", False):  # moved: kept past the twins' labels as the layout changes
            x = max([1.01] + [(o.get_tightbbox(renderer).x1 - ab.x0) / ab.width + 0.01 for o in twins])
            if abs(x - leg._beside) > 1e-3:
                leg.set_bbox_to_anchor((x, 1.0), transform=ax.transAxes)
                leg._beside, moved = x, True
            continue
        if leg.get_bbox_to_anchor() is not ax.bbox:
            continue
        b = leg.get_window_extent(renderer)
        box = Bbox([[max(b.x0, ab.x0) + 1, max(b.y0, ab.y0) + 1], [min(b.x1, ab.x1) - 1, min(b.y1, ab.y1) - 1]])
        if any(_covers_data(o, box) for o in [ax] + twins):
            x = max([1.01] + [(o.get_tightbbox(renderer).x1 - ab.x0) / ab.width + 0.01 for o in twins])
            leg.set_loc("upper left")
            leg.set_bbox_to_anchor((x, 1.0), transform=ax.transAxes)
            leg._beside, moved = x, True
    return moved


def envelope(t: np.ndarray, y: np.ndarray, bins: int = ENVELOPE_BINS) -> tuple[np.ndarray, np.ndarray]:
    """The samples a line plot of (t, y) needs: each of ``bins`` equal runs keeps its minimum and its
    maximum, in time order, so peaks and the band of a noisy signal look as with every sample. A
    90 s run at 1 kHz draws 4000 points instead of 90000, which keeps its figures quick to draw."""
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


def plot_line(ax, t, y, *args, **kwargs):
    return ax.plot(*envelope(np.asarray(t), np.asarray(y)), *args, **kwargs)


# one style for every figure: an EMA keeps its colour (rigsim.outputs.palette, the viewer's too) and line
# style in all of them, references are black dashed, the measured (sensor) view is thin and pale behind the
# true one; the force fight and the surface in their palette group's colour
EMA_COLOURS = tuple(ema_hex(k + 1) for k in range(len(EMA_RGB)))
FORCE_FIGHT_COLOUR = "#%02x%02x%02x" % GROUP_RGB["force_fight"]
SURFACE_COLOUR = "#%02x%02x%02x" % GROUP_RGB["surface"]
EMA_STYLES = ("-", (0, (5, 2)), "-.", ":")  # EMA 2 dashed: it would hide EMA 1 where they agree
REFERENCE = dict(color="k", ls="--", lw=1.0)
MEASURED = dict(lw=0.6, alpha=0.55, color="0.45")
LEGEND = dict(loc="best", framealpha=0.85)  # its font: STYLE's legend.fontsize
TITLE_SIZE = 11


def _ema_kw(k: int) -> dict:
    return dict(color=EMA_COLOURS[k % 4], ls=EMA_STYLES[k % 4], lw=1.1)


def _ema_label(e: str) -> str:
    return f"EMA {e[3:]}"


def run_title(fig_or_ax, result: RunResult, what: str) -> None:
    """'<scenario>: <what the figure shows>' (the same form on every figure)."""
    fig_or_ax.set_title(f"{result.scenario.name}: {what}", fontsize=TITLE_SIZE)


def robust_max(*ys) -> float:
    """The scale of the signals: the 99.9th percentile of |y| (a start transient or one spike does not set it)."""
    v = np.concatenate([np.abs(np.asarray(y, float)) for y in ys if len(y)])
    return float(np.percentile(v, 99.9)) if v.size else 1.0


def force_fight(result: RunResult, path: Path) -> Path:
    """Actuator forces, and the force fight — true and as the load cells see it — scaled to itself, with
    the static prediction of the injected mismatch (Eq. 10) beside it where that is much larger (a
    compensated run: ±4 kN of prediction would flatten a ±50 N result). With three or more EMAs, every
    EMA's true z_k. The peak of the title (``force_fight_max_abs_N``) is marked where it is, and the axis
    holds it."""
    s, t = result.signals, result.time_s
    meas, static = s["force_fight/measured_N"], s["truth/static_force_fight_N"]
    fights = force_fights(s)
    two = len(result.builds) <= 2
    trues = ({None: s["force_fight/true_N"]} if two else
             {e: fights.per_ema[e] for e in result.builds if e in fights.per_ema})
    scale = robust_max(meas, *trues.values())
    separate = robust_max(static) > 3.0 * scale
    fig, axes = plt.subplots(3 if separate else 2, 1, figsize=(9, 8 if separate else 6), sharex=True)
    a1, a2 = axes[0], axes[1]
    for k, e in enumerate(result.builds):
        plot_line(a1, t, s[f"{e}/force_N"] / 1e3, label=_ema_label(e), **_ema_kw(k))
    a1.set_ylabel("actuator force [kN]\n(compression +)")
    a1.legend(**LEGEND)
    plot_line(a2, t, meas, label="measured (load cells, through the bus)" + ("" if two else ": z_1"), **MEASURED)
    for k, (e, z) in enumerate(trues.items()):
        style = dict(color=FORCE_FIGHT_COLOUR, lw=1.0) if e is None else _ema_kw(list(result.builds).index(e))
        plot_line(a2, t, z, label="true (in the load paths)" if e is None else f"{_ema_label(e)} true z_{e[3:]}",
                  **style)
    if separate:
        a3 = axes[2]
        plot_line(a3, t, static / 1e3, **REFERENCE, label="static prediction: Eq. 10 × injected mismatch")
        plot_line(a3, t, fights.run / 1e3, color=FORCE_FIGHT_COLOUR, lw=1.0, label="true" + ("" if two else " (worst EMA)"))
        a3.set_ylabel("force fight [kN]")
        a3.legend(**LEGEND)
    else:
        plot_line(a2, t, static, **REFERENCE, label="static prediction: Eq. 10 × injected mismatch")
    peak = mark_peak(a2, result)
    if separate:  # scaled to the force fight, the peak inside
        lim = max(1.25 * scale, 1.08 * peak.abs_N if peak is not None else 0.0)
        a2.set_ylim(-lim, lim)
    a2.set_ylabel(("force fight F1 − F2 [N]" if two else "force fight z_k [N]\n(F_k − mean of the others)"))
    a2.legend(**LEGEND)
    axes[-1].set_xlabel("time [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
    m = result.metrics
    run_title(a1, result, f"actuator forces and force fight (RMS {m['force_fight_rms_N']:.1f} N, "
                       f"peak {m['force_fight_max_abs_N']:.1f} N)")
    return save(fig, path)


def mark_peak(ax, result: RunResult):
    """Mark the run's force-fight peak (``force_fight_max_abs_N``: :func:`rigsim.simulation.metrics.force_fight_peak`)
    on ``ax`` (in N), labelled with its value, EMA (three or more) and time; returns it (None: no samples)."""
    peak = force_fight_peak(result.signals)
    if peak is not None:
        where = "" if peak.ema is None else f"{_ema_label(peak.ema)}, "
        ax.plot([peak.time_s], [peak.value_N], "o", mfc="none", mec="k", ms=7, mew=1.2,
                label=f"peak {peak.abs_N:.1f} N ({where}{peak.time_s:.2f} s)")
    return peak


def positions(result: RunResult, path: Path) -> Path:
    s, t = result.signals, result.time_s
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    plot_line(a1, t, s["ema1/position_ref_m"] * 1e3, **REFERENCE, label="reference (EMA 1, with its corrections)")
    for k, e in enumerate(result.builds):
        plot_line(a1, t, s[f"{e}/rod/position_m"] * 1e3, label=f"{_ema_label(e)} rod", **_ema_kw(k))
    a1.set_ylabel("rod position [mm]")
    a1.legend(**LEGEND)
    # the force fight expressed as a position mismatch (Eq. 10) against the static mismatch injected:
    # where they differ, the force fight is dynamic (tracking-lag differences from parameter mismatch)
    k_s = result.rig.series_stiffness_N_per_m
    plot_line(a2, t, s["force_fight/true_N"] / k_s * 1e6, color=FORCE_FIGHT_COLOUR, lw=1.0,
          label="force fight / series stiffness (Eq. 10)")
    plot_line(a2, t, s["truth/mismatch_m"] * 1e6, **REFERENCE, label="injected static mismatch (truth)")
    a2.set_ylabel("output mismatch [µm]")
    a2.legend(**LEGEND)
    plot_line(a3, t, np.degrees(s["surface/deflection_rad"]), color="0.2", lw=1.0, label="aileron deflection")
    a3.set_ylabel("deflection [deg]")
    a3.set_xlabel("time [s]")
    for a in (a1, a2, a3):
        a.grid(True, alpha=0.3)
    run_title(a1, result, "rod positions, the mismatch they make and the surface")
    return save(fig, path)


def hinge_moment(result: RunResult, path: Path) -> Path:
    s, t = result.signals, result.time_s
    fig, ax = plt.subplots(figsize=(9, 4))
    plot_line(ax, t, s["surface/hinge_moment_ref_N_m"] / 1e3, **REFERENCE, label="demanded")
    plot_line(ax, t, s["surface/hinge_moment_N_m"] / 1e3, color=SURFACE_COLOUR, lw=1.1, label="applied by the load cylinders")
    ax.set_ylabel("hinge moment [kN·m]")
    ax.set_xlabel("time [s]")
    ax.legend(**LEGEND)
    ax.grid(True, alpha=0.3)
    run_title(ax, result, "hinge moment of the hydraulic load actuators")
    return save(fig, path)


def motors(result: RunResult, path: Path) -> Path:
    s, t = result.signals, result.time_s
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for k, e in enumerate(result.builds):
        kw = _ema_kw(k)
        plot_line(a1, t, s[f"{e}/motor/current_q_A"], label=f"{_ema_label(e)} I_q", **kw)
        if np.any(s.get(f"{e}/motor/current_d_A", np.zeros(1))):
            plot_line(a1, t, s[f"{e}/motor/current_d_A"], label=f"{_ema_label(e)} I_d", **{**kw, "lw": 0.6, "alpha": 0.6})
        plot_line(a2, t, s[f"{e}/motor/speed_rad_s"], label=_ema_label(e), **kw)
        plot_line(a3, t, s[f"{e}/motor/voltage_q_V"], label=f"{_ema_label(e)} V_q", **kw)
    a1.set_ylabel("current [A]")
    a2.set_ylabel("motor speed [rad/s]")
    a3.set_ylabel("voltage [V]")
    a3.axhline(result.rig.ema.motor.voltage_max_V, color="0.6", lw=0.8)
    a3.axhline(-result.rig.ema.motor.voltage_max_V, color="0.6", lw=0.8, label="inverter limit")
    a3.set_xlabel("time [s]")
    for a in (a1, a2, a3):
        a.legend(**LEGEND)
        a.grid(True, alpha=0.3)
    run_title(a1, result, "motor currents, speeds and voltages")
    return save(fig, path)


EVENT_STYLE = {"fault": dict(color="C3", ls="-"), "alarm": dict(color="C1", ls="--"),
               "passivation": dict(color="C4", ls="-."), "reconfiguration": dict(color="C2", ls=":")}


def health(result: RunResult, path: Path) -> Path | None:
    """A fault run at a glance: the faults' onsets, the monitors' residuals against their thresholds, the
    alarms and passivations on one time axis; each EMA's motor mode and the compensation below; then the
    force fight and the surface's deviation from the healthy twin. None for a run without faults or
    monitors."""
    s, t = result.signals, result.time_s
    if "monitor/compensation_on" not in s:
        return None
    mon, emas_ = result.scenario.monitors, list(result.builds)
    fig, (a1, a2, a3, a4) = plt.subplots(4, 1, figsize=(9, 10), sharex=True,
                                         gridspec_kw={"height_ratios": [3, 1.2, 2, 2]})
    plot_line(a1, t, s["monitor/force_fight_N"] / mon.force_fight.threshold_N, color="k", lw=0.9,
              label="force fight max|z|")
    for k, e in enumerate(emas_):
        kw = _ema_kw(k)
        relative = mon.load_cell.relative * np.abs(s[f"{e}/load_cell/force_N"])
        lc, gross = mon.load_cell.threshold_N + relative, mon.load_cell.gross_threshold_N + relative
        for name, y, alpha in (("tracking", s[f"{e}/monitor/tracking_residual_m"] / mon.tracking.threshold_m, 1.0),
                               ("LVDT/resolver", s[f"{e}/monitor/lvdt_residual_m"] / mon.lvdt_resolver.threshold_m, 0.7),
                               ("load cell/current", s[f"{e}/monitor/load_cell_residual_N"] / lc, 0.45),
                               ("load cell/current gross", s[f"{e}/monitor/load_cell_raw_residual_N"] / gross, 0.25)):
            plot_line(a1, t, np.abs(y), label=f"{_ema_label(e)} {name}", **{**kw, "alpha": alpha, "lw": 0.9})
    a1.axhline(1.0, color="0.3", lw=1.2, ls=":", label="threshold")
    a1.set_yscale("symlog", linthresh=0.1)
    a1.set_ylim(bottom=0.0)
    a1.set_ylabel("|residual| / threshold\n(alarm above 1 for the confirmation time)")
    a1.legend(ncol=2, fontsize="x-small", loc="upper left")
    for k, e in enumerate(emas_):
        a2.step(t, s[f"{e}/motor/mode"] + 0.04 * k, where="post", label=f"{_ema_label(e)} motor", **_ema_kw(k))
    a2.step(t, 2.5 * s["monitor/compensation_on"], where="post", color="k", lw=0.9, label="compensation on (2.5)")
    a2.set_yticks([0, 1, 2, 2.5], ["driven", "open", "damping", "comp. on"])
    a2.legend(ncol=3, fontsize="x-small", loc="center left")
    plot_line(a3, t, s["force_fight/true_N"] / 1e3, color=FORCE_FIGHT_COLOUR, lw=1.0, label="true")
    plot_line(a3, t, s["force_fight/measured_N"] / 1e3, label="measured (load cells)", **MEASURED)
    twin = result.arrays.get("healthy_twin/force_fight/true_N")
    if twin is not None:
        plot_line(a3, t[:len(twin)], twin[:len(t)] / 1e3, **REFERENCE, label="healthy twin")
    a3.set_ylabel("force fight F1 − F2 [kN]" if len(emas_) == 2 else "force fight z1 [kN]")
    a3.legend(**LEGEND)
    dev = result.arrays.get("healthy_twin/surface/deflection_rad")
    if dev is not None:
        n = min(len(t), len(dev))
        plot_line(a4, t[:n], (s["surface/deflection_rad"][:n] - dev[:n]) * 1e3, color=SURFACE_COLOUR, lw=1.0,
                  label="δ − δ of the healthy twin")
        a4.set_ylabel("surface deviation [mrad]")
    else:
        plot_line(a4, t, s["surface/deflection_rad"] * 1e3, color=SURFACE_COLOUR, lw=1.0, label="δ")
        a4.set_ylabel("surface deflection [mrad]")
    a4.legend(**LEGEND)
    a4.set_xlabel("time [s]")
    for ev in result.events:
        for a in (a1, a2, a3, a4):
            a.axvline(ev["time_s"], lw=0.9, **EVENT_STYLE[ev["kind"]])
    for kind, style in EVENT_STYLE.items():  # one legend entry per kind of event
        if any(ev["kind"] == kind for ev in result.events):
            a4.plot([], [], lw=0.9, label=kind, **style)
    a4.legend(**LEGEND)
    for a in (a1, a2, a3, a4):
        a.grid(True, alpha=0.3)
    run_title(a1, result, "monitors' residuals, modes, force fight, surface\nfaults (red), alarms (orange), "
                          "passivations (purple), reconfigurations (green)")
    return save(fig, path)


ALL = {"force_fight.png": force_fight, "positions.png": positions, "hinge_moment.png": hinge_moment,
       "motors.png": motors, "health.png": health}


def write_all(result: RunResult, folder: Path) -> list[Path]:
    """The rig's figures, then each controller's own (:meth:`rigsim.simulation.controller.Controller.figures`)."""
    paths = [fn(result, folder / name) for name, fn in ALL.items()] + controller_figures(result, folder)
    return [p for p in paths if p is not None]


def controller_figures(result: RunResult, folder: Path) -> list[Path]:
    paths = []
    for ctl in result.controllers:
        paths += [p for p in ctl.figures(result, result.analysis.get(ctl.name, {}), folder) if p is not None]
    return paths


# a quantity's unit suffix in rigsim's names, and the engineering units it is drawn in (the largest |value|
# below the threshold picks the first that fits); longest suffixes first
_UNITS = (
    ("_N_m", "N·m", ((1e3, 1.0, "N·m"), (np.inf, 1e-3, "kN·m"))),
    ("_N_s", "N·s", ((np.inf, 1.0, "N·s"),)),
    ("_rad_s", "rad/s", ((np.inf, 1.0, "rad/s"),)),
    ("_m_s", "m/s", ((np.inf, 1.0, "m/s"),)),
    ("_Hz", "Hz", ((np.inf, 1.0, "Hz"),)),
    ("_dB", "dB", ((np.inf, 1.0, "dB"),)),
    ("_deg", "deg", ((np.inf, 1.0, "deg"),)),
    ("_rad", "rad", ((0.1, 1e3, "mrad"), (np.inf, 1.0, "rad"))),
    ("_m", "m", ((1e-3, 1e6, "µm"), (1.0, 1e3, "mm"), (np.inf, 1.0, "m"))),
    ("_s", "s", ((1.0, 1e3, "ms"), (np.inf, 1.0, "s"))),
    ("_N", "N", ((1e3, 1.0, "N"), (np.inf, 1e-3, "kN"))),
    ("_A", "A", ((np.inf, 1.0, "A"),)),
)
_PREFIXES = ("imperfections", "rig", "controllers", "sensors")


def quantity(key: str, values=()) -> tuple[str, float]:
    """A dotted field or metric name as a label in words with engineering units, and the factor from SI
    to them: ``imperfections.ema1.surface_clearance_m`` over 0..200 µm -> ("EMA 1 surface clearance [µm]",
    1e6); ``rig.rates.bus_latency_s`` -> ("bus latency [ms]", 1e3); ``force_fight_rms_N`` over
    kilonewtons -> ("force fight rms [kN]", 1e-3)."""
    parts = key.replace("/", ".").split(".")  # a field path or a signal name
    if len(parts) > 1 and parts[0] in ("controllers", "monitors") and key_part(parts[1])[0] == "custom":
        # controllers.custom[0].settings.k_i: "user controller 1 k i"; controllers.custom: "user controllers"
        index = key_part(parts[1])[1]
        rest = parts[3:] if len(parts) > 3 and parts[2] == "settings" else parts[2:]
        parts = [f"user {parts[0] if index is None else parts[0][:-1] + f' {index + 1}'}"] + rest
    elif len(parts) > 1 and parts[0] in _PREFIXES:
        parts = parts[1:]
    if len(parts) > 1 and parts[0] == "rates":  # rig.rates.bus_latency_s: "bus latency"
        parts = parts[1:]
    last = parts[-1]
    unit, scale = "", 1.0
    finite = [abs(float(v)) for v in values if isinstance(v, (int, float)) and np.isfinite(v)]
    big = max(finite) if finite else 0.0
    for suffix, _si, choices in _UNITS:
        if last.endswith(suffix):
            last = last[: -len(suffix)]
            for below, factor, name in choices:
                if big < below:
                    unit, scale = name, factor
                    break
            break
    words = [p if ema_number(p) is None else f"EMA {ema_number(p)}" for p in parts[:-1] + [last]]
    label = " ".join(w.replace("_", " ") for w in words).strip()
    return (f"{label} [{unit}]" if unit else label), scale


def colour_norm(values):
    """Log colours when the values are positive and span more than a factor of 20 (one unstable row of
    kilonewtons would hide the tens to hundreds of newtons the rest of a grid holds), linear otherwise."""
    from matplotlib.colors import LogNorm, Normalize  # matplotlib: loaded only where needed

    v = np.asarray([x for x in values if np.isfinite(x)], float)
    if len(v) and v.min() > 0 and v.max() / v.min() > 20:
        return LogNorm(v.min(), v.max())
    return Normalize(v.min(), v.max()) if len(v) else Normalize()


def stages_force_fight(results, path: Path) -> Path | None:
    """Fig. 14's point: the force fight of every stage of a staged run in one plot (the feedback alone
    against the feedback with the trained network on the same trajectory), each stage named with its
    RMS; beside it the RMS per stage."""
    if len(results) < 2:
        return None
    scenario = results[0][1].scenario.name.split("/")[0]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.2), gridspec_kw={"width_ratios": [2.6, 1.0]})
    rms_N = [r.metrics["force_fight_rms_N"] for _, r in results]  # the metrics' (NaN: a stage without samples)
    # over time, the stages that ran the same trajectory as the last (the comparison: playback against
    # the feedback alone); a longer learning stage would flatten them
    last = results[-1][1].scenario.duration_s
    same = [k for k, (_, r) in enumerate(results) if abs(r.scenario.duration_s - last) < 1e-9]
    for k in (same if len(same) >= 2 else range(len(results))):
        name, r = results[k]
        plot_line(a1, r.time_s, force_fights(r.signals).run, color=f"C{k % 10}", lw=0.8, alpha=0.9,
                  label=f"{name}: RMS {rms_N[k]:.1f} N")
    a1.set_xlabel("time in the stage [s]")
    a1.set_ylabel("true force fight ΔF [N]")
    a1.legend(**LEGEND)
    a1.grid(True, alpha=0.3)
    a2.bar(range(len(results)), rms_N, color=[f"C{k % 10}" for k in range(len(results))])
    a2.set_xticks(range(len(results)), [n for n, _ in results], rotation=20, ha="right")
    a2.set_ylabel("RMS of ΔF [N]")
    a2.grid(True, axis="y", alpha=0.3)
    fig.suptitle(f"{scenario}: force fight of every stage", fontsize=TITLE_SIZE + 1)
    return save(fig, path)


def _num(v) -> bool:
    """A finite number (not a switch): what a sweep's table can plot."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)


def _unstable(row: dict) -> bool:
    return unstable(row)


NOT_COMPUTED = dict(marker="v", ls="none", ms=6, mfc="none", mec="0.35", mew=1.0)  # a null metric: at the axis' foot
NOT_COMPUTED_CELL = "0.86"  # a heat map's cell whose metric is null
FAILED_CELL = dict(facecolor="0.86", hatch="xxx", edgecolor="r", lw=0.0)  # ... whose run failed


def _axis_values(rows: list[dict], k: str) -> tuple[list, dict | None]:
    """The distinct values of varied field ``k`` in the order met, and None if they are numbers (a
    numeric axis) or else each value's position on a categorical axis (lists such as ``faults`` or
    ``controllers.custom``)."""
    values = list({_key(r.get(k)): r.get(k) for r in rows}.values())
    if all(_num(v) for v in values):
        return values, None
    return values, {_key(v): j for j, v in enumerate(values)}


def _key(v) -> str:
    return json.dumps(v, sort_keys=True, default=str)


def _value_labels(k: str, values: list) -> list[str]:
    """Categorical values as tick labels: faults in words; user controllers by their settings when they
    are the same objects (``k_i=2``), else by object and settings; anything else in short."""
    def controllers(v):
        return isinstance(v, list) and all(isinstance(c, dict) and "object" in c for c in v)

    same_objects = all(controllers(v) for v in values) and len({_key([c["object"] for c in v]) for v in values}) == 1
    out = []
    for v in values:
        if k == "faults" or (isinstance(v, list) and v and all(isinstance(f, dict) and "kind" in f for f in v)):
            text = _fault_label(v)
        elif controllers(v):
            text = "; ".join(("" if same_objects else c["object"] + " ")
                             + ", ".join(f"{a}={b:g}" if _num(b) else f"{a}={b}" for a, b in c.get("settings", {}).items())
                             for c in v) or "none"
        else:
            text = str(v)
        out.append(text if len(text) <= 40 else text[:39] + "…")
    return out


def sweep_figures(rows: list[dict], varied: list[str], metrics: list[str], grid: dict, folder: Path,
                  name: str = "sweep") -> list[Path]:
    """Each metric against each varied parameter — in a two-parameter grid one line per value of the
    other parameter; a parameter whose values are not numbers (a list of faults or of user controllers)
    on a categorical axis — with unstable designs (a ``*_stable`` metric false, as ``feedback_stable``) as
    red crosses, failed points as red lines and points whose metric is not computed (null: no force-sign
    change in the run, for one) as grey triangles at the axis' foot; and a heat map per metric when the
    sweep is a two-parameter grid (:func:`_sweep_heatmap`). Labels in words with engineering units,
    titles "sweep: what"."""
    from matplotlib.transforms import blended_transform_factory  # matplotlib: loaded only where needed

    paths = []
    ok = [r for r in rows if r["status"] == "completed"]
    bad = [r for r in rows if r["status"] != "completed"]
    for m in metrics:
        m_label, m_scale = quantity(m, [r[m] for r in ok if _num(r.get(m))])
        missing = [r for r in ok if not _num(r.get(m))]
        fig, axes = plt.subplots(1, len(varied), figsize=(4.8 * len(varied), 4.0), squeeze=False)
        for ax, k in zip(axes[0], varied):
            values, categories = _axis_values(rows, k)
            if categories is None:
                k_label, k_scale = quantity(k, values)
                x_of = lambda r, k=k, s=k_scale: r[k] * s  # noqa: E731
            else:
                k_label, k_scale = quantity(k)[0], 1.0
                x_of = lambda r, k=k, c=categories: c[_key(r.get(k))]  # noqa: E731
            others = [o for o in varied if o != k]
            groups = {}
            for r in ok:
                if _num(r.get(m)):
                    groups.setdefault(_key(r[others[0]]) if len(others) == 1 else "", []).append(r)
            o_values = _axis_values(rows, others[0]) if len(others) == 1 else None
            order = (lambda kv: kv[1][0][others[0]]) if o_values is not None and o_values[1] is None else None
            for j, (g, rs) in enumerate(sorted(groups.items(), key=order) if order else groups.items()):
                rs = sorted(rs, key=x_of)
                if g and o_values[1] is None:
                    o_label, o_scale = quantity(others[0], o_values[0])
                    v = rs[0][others[0]]
                    lab = f"{o_label.rsplit(' [', 1)[0]} {v * o_scale:.3g}{' ' + o_label.rsplit('[', 1)[1][:-1] if '[' in o_label else ''}"
                elif g:
                    lab = _value_labels(others[0], o_values[0])[o_values[1][g]]
                else:
                    lab = None
                xs = [x_of(r) for r in rs]
                ys = [r[m] * m_scale for r in rs]
                ax.plot(xs, ys, "o-" if g else "o", ms=4, lw=0.9, color=f"C{j % 10}", label=lab)
                bx = [x_of(r) for r in rs if _unstable(r)]
                by = [r[m] * m_scale for r in rs if _unstable(r)]
                if bx:
                    ax.plot(bx, by, "x", color="r", ms=9, mew=2, label="unstable design" if j == 0 else None)
            if missing:
                foot = blended_transform_factory(ax.transData, ax.transAxes)
                ax.plot([x_of(r) for r in missing], [0.04] * len(missing), transform=foot,
                        label="not computed (null)", **NOT_COMPUTED)
            for n_bad, r in enumerate([r for r in bad if categories is not None or _num(r.get(k))]):
                ax.axvline(x_of(r), color="r", alpha=0.3, lw=0.8, label="failed point" if n_bad == 0 else None)
            if categories is not None:
                ax.set_xticks(range(len(values)), _value_labels(k, values), rotation=20, ha="right")
                ax.set_xlim(-0.5, len(values) - 0.5)
            ax.set_xlabel(k_label)
            ax.set_ylabel(m_label)
            vals = [r[m] for r in ok if _num(r.get(m))]
            if vals and min(vals) > 0 and max(vals) / min(vals) > 20:
                ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
            if any(lbl for lbl in ax.get_legend_handles_labels()[1]):
                ax.legend(**LEGEND)
        notes = ([f"{len(missing)} of {len(ok)} completed points not computed: ▽"] if missing else []) + (
            [f"{len(bad)} failed: red lines"] if bad else [])
        fig.suptitle(f"{name}: {m_label.rsplit(' [', 1)[0]}" + (f" ({'; '.join(notes)})" if notes else ""),
                     fontsize=TITLE_SIZE)
        paths.append(save(fig, folder / f"summary_{m}.png"))
    if len(grid) == 2:
        paths += [_sweep_heatmap(rows, grid, m, name, folder) for m in metrics]
    return paths


def _sweep_heatmap(rows: list[dict], grid: dict, m: str, name: str, folder: Path) -> Path:
    """The heat map of metric ``m`` over a two-parameter grid (:func:`sweep_figures`): each cell its value
    (in black or white, whichever reads on its colour), an unstable design framed in red, a point whose
    metric is not computed (null) plain grey, a failed point hatched red; a legend says which is which."""
    from matplotlib.patches import Patch, Rectangle  # matplotlib: loaded only where needed

    (k1, v1), (k2, v2) = grid.items()
    cat1, cat2 = _axis_values([{k1: v} for v in v1], k1)[1], _axis_values([{k2: v} for v in v2], k2)[1]
    l1, s1 = quantity(k1, v1) if cat1 is None else (quantity(k1)[0], 1.0)
    l2, s2 = quantity(k2, v2) if cat2 is None else (quantity(k2)[0], 1.0)
    Z = np.full((len(v2), len(v1)), np.nan)
    U = np.zeros((len(v2), len(v1)), bool)
    state = np.full((len(v2), len(v1)), "", dtype=object)  # "", "not computed", "failed"
    for r in rows:
        if r[k1] in v1 and r[k2] in v2:
            a, b = v2.index(r[k2]), v1.index(r[k1])
            if r["status"] != "completed":
                state[a, b] = "failed"
            elif _num(r.get(m)):
                Z[a, b] = r[m]
                U[a, b] = _unstable(r)
            else:
                state[a, b] = "not computed"
    m_label, m_scale = quantity(m, Z[np.isfinite(Z)].ravel())
    fig, (ax, key) = plt.subplots(2, 1, figsize=(6.8, 5.6), gridspec_kw={"height_ratios": [1.0, 0.09]})
    norm = colour_norm((Z * m_scale).ravel())
    cmap = plt.get_cmap("viridis").with_extremes(bad=NOT_COMPUTED_CELL)
    im = ax.imshow(Z * m_scale, origin="lower", aspect="auto", cmap=cmap, norm=norm)
    ax.set_xticks(range(len(v1)), [f"{v * s1:.3g}" for v in v1] if cat1 is None else _value_labels(k1, v1))
    ax.set_yticks(range(len(v2)), [f"{v * s2:.3g}" for v in v2] if cat2 is None else _value_labels(k2, v2))
    ax.set_xlabel(l1)
    ax.set_ylabel(l2)
    for (a, b), z in np.ndenumerate(Z):
        if state[a, b] == "failed":
            ax.add_patch(Rectangle((b - 0.5, a - 0.5), 1, 1, **FAILED_CELL))
            ax.text(b, a, "failed", ha="center", va="center", fontsize=7, color="r", fontweight="bold",
                    bbox=dict(facecolor="w", edgecolor="none", pad=1.5))
        elif state[a, b] == "not computed":
            ax.text(b, a, "not\ncomputed", ha="center", va="center", fontsize=7, color="0.2")
        elif np.isfinite(z):
            r, g, bl, _ = cmap(norm(z * m_scale))
            ink = "k" if 0.299 * r + 0.587 * g + 0.114 * bl > 0.5 else "w"
            ax.text(b, a, f"{z * m_scale:.3g}" + ("\nunstable" if U[a, b] else ""), ha="center", va="center",
                    fontsize=7, color=ink)
            if U[a, b]:
                ax.add_patch(Rectangle((b - 0.45, a - 0.45), 0.9, 0.9, fill=False, edgecolor="r", lw=1.5))
    fig.colorbar(im, ax=ax, label=m_label + (" (log scale)" if type(norm).__name__ == "LogNorm" else ""))
    marks = [(U.any(), Patch(fill=False, edgecolor="r", lw=1.5, label="unstable design")),
             ((state == "not computed").any(), Patch(facecolor=NOT_COMPUTED_CELL, label="not computed (null metric)")),
             ((state == "failed").any(), Patch(**{**FAILED_CELL, "lw": 0.5}, label="failed point"))]
    key.axis("off")
    handles = [h for present, h in marks if present]
    if handles:
        key.legend(handles=handles, loc="center", ncol=len(handles), frameon=False)
    ax.set_title(f"{name}: {m_label.rsplit(' [', 1)[0]} over the grid", fontsize=TITLE_SIZE)
    return save(fig, folder / f"heatmap_{m}.png")


_FAULT_WORDS = {"rate_m_per_s": (1e6, "µm/s"), "size_m": (1e6, "µm"), "size_N": (1e-3, "kN"), "onset_s": (1.0, "s")}


def _fault_label(value) -> str:
    """A sweep's fault value in words, every field of every fault (two faults differing in any field
    are two curves): ``[]`` -> "healthy"."""
    if not value:
        return "healthy"
    parts = []
    for f in value:
        words = [str(f.get("kind", "?")), str(f.get("mode", f.get("windings", "")))]
        for key, v in sorted(f.items()):
            if key in ("kind", "mode", "windings", "ema"):
                continue
            scale, unit = _FAULT_WORDS.get(key, (1.0, ""))
            words.append(f"{v * scale:g} {unit}" if unit and isinstance(v, (int, float)) else f"{key} {v}")
        parts.append(" ".join(w for w in words if w) + f" (EMA {f.get('ema', '?')})")
    return "; ".join(parts)


def roc_table(rows: list[dict], threshold_key: str, fault_key: str) -> list[dict]:
    """Per threshold and fault: the detection rate (completed runs whose fault some monitor confirmed),
    the mean detection latency, and the false alarms per hour of simulated time on the healthy runs (the
    ``fault_key`` value empty) at that threshold."""
    ok = [r for r in rows if r["status"] == "completed"]
    out = []
    for thr in sorted({r[threshold_key] for r in ok}):
        at = [r for r in ok if r[threshold_key] == thr]
        healthy = [r for r in at if not r[fault_key]]
        hours = sum(r["duration_s"] for r in healthy) / 3600.0
        rate = sum(r["false_alarms"] for r in healthy) / hours if hours else math.nan
        # a run whose fault never applied has no fault_missed: it says nothing of detection
        for label in dict.fromkeys(_fault_label(r[fault_key]) for r in at if r[fault_key]):
            runs = [r for r in at if r[fault_key] and _fault_label(r[fault_key]) == label
                    and r.get("fault_missed") is not None]
            if not runs:
                continue
            lat = [r["fault_detection_latency_s"] for r in runs if _num(r.get("fault_detection_latency_s"))]
            out.append(dict(threshold=thr, fault=label, runs=len(runs), healthy_runs=len(healthy),
                            detection_rate=sum(1 - r["fault_missed"] for r in runs) / len(runs),
                            detection_latency_mean_s=float(np.mean(lat)) if lat else math.nan,
                            false_alarms_per_hour=rate))
    return out


def roc_figure(rows: list[dict], threshold_key: str, fault_key: str, folder: Path, name: str = "sweep") -> Path:
    """``roc.png``: each fault's detection rate against the false alarms per hour of the healthy runs, a
    point per threshold (labelled); and ``roc.csv``, the table behind it (:func:`roc_table`)."""
    table = roc_table(rows, threshold_key, fault_key)
    with whole(folder / "roc.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(table[0]) if table else ["threshold"])
        w.writeheader()
        w.writerows(table)
    t_label, t_scale = quantity(threshold_key, [r["threshold"] for r in table])
    unit = t_label.rsplit("[", 1)[1][:-1] if "[" in t_label else ""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.8))
    for j, label in enumerate(dict.fromkeys(r["fault"] for r in table)):
        pts = [r for r in table if r["fault"] == label]
        x = [r["false_alarms_per_hour"] for r in pts]
        y = [100.0 * r["detection_rate"] for r in pts]
        style = dict(marker="osD^v"[j % 5], ls=("-", "--", "-.", ":")[j % 4], ms=6 - j, lw=1.0, color=f"C{j}")
        a1.plot(x, y, label=label, **style)
        for r, xi, yi in zip(pts, x, y):
            a1.annotate(f"{r['threshold'] * t_scale:.3g}", (xi, yi), textcoords="offset points",
                        xytext=(5, 5 - 10 * j), fontsize="x-small", color=f"C{j}")
        a2.plot([r["threshold"] * t_scale for r in pts], [r["detection_latency_mean_s"] for r in pts], label=label,
                **style)
    a1.set_xscale("symlog", linthresh=1.0)
    a1.set_xlabel("false alarms per hour of simulated time (healthy runs)")
    a1.set_ylabel("faults detected [%]")
    a1.set_ylim(-5, 110)
    a1.legend(**LEGEND)
    a1.set_title(f"a point per threshold (labels: threshold [{unit}])", fontsize=TITLE_SIZE)
    a2.set_xlabel(t_label)
    a2.set_ylabel("mean detection latency from the onset [s]")
    a2.set_title("detection latency against the threshold (missed: no point)", fontsize=TITLE_SIZE)
    a2.legend(**LEGEND)
    for a in (a1, a2):
        a.grid(True, alpha=0.3)
    fig.suptitle(f"{name}: a monitor's detection against its false alarms", fontsize=TITLE_SIZE + 1)
    return save(fig, folder / "roc.png")
