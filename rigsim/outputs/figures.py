"""Figures of a run (matplotlib, headless Agg backend; PNG at 200 dpi, or SVG/PDF: :func:`rigsim.outputs.figure_output.set_output`): titles '<scenario>: <what is shown>', legends in
words whose units are the axes', one colour and line style per EMA in every figure (``EMA_COLOURS``)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rigsim.base.files import whole  # noqa: E402
from rigsim.model.names import ema_number  # noqa: E402
from rigsim.outputs.palette import EMA_RGB, GROUP_RGB, ema_hex  # noqa: E402
from rigsim.simulation.metrics import rms, unstable  # noqa: E402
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
    returns the path written."""
    # laid out at the output's dpi: savefig then finds every text's extent in the canvas's renderer cache
    # (laid out at one dpi and drawn at another, each text would be measured twice: a good share of the
    # figure time)
    fig.set_dpi(OUTPUT["dpi"])
    if tight_layout:
        fig.tight_layout()
    path = Path(path).with_suffix("." + OUTPUT["format"])
    fig.savefig(path, dpi=OUTPUT["dpi"], **kwargs)
    plt.close(fig)
    return path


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
    compensated run: ±4 kN of prediction would flatten a ±50 N result)."""
    s, t = result.signals, result.time_s
    true, meas, static = s["force_fight/true_N"], s["force_fight/measured_N"], s["truth/static_force_fight_N"]
    scale = robust_max(true, meas)
    separate = robust_max(static) > 3.0 * scale
    fig, axes = plt.subplots(3 if separate else 2, 1, figsize=(9, 8 if separate else 6), sharex=True)
    a1, a2 = axes[0], axes[1]
    for k, e in enumerate(result.builds):
        plot_line(a1, t, s[f"{e}/force_N"] / 1e3, label=_ema_label(e), **_ema_kw(k))
    a1.set_ylabel("actuator force [kN]\n(compression +)")
    a1.legend(**LEGEND)
    two = len(result.builds) == 2
    plot_line(a2, t, meas, label="measured (load cells, through the bus)", **MEASURED)
    plot_line(a2, t, true, color=FORCE_FIGHT_COLOUR, lw=1.0, label="true (in the load paths)")
    if separate:
        a2.set_ylim(-1.25 * scale, 1.25 * scale)
        a3 = axes[2]
        plot_line(a3, t, static / 1e3, **REFERENCE, label="static prediction: Eq. 10 × injected mismatch")
        plot_line(a3, t, true / 1e3, color=FORCE_FIGHT_COLOUR, lw=1.0, label="true")
        a3.set_ylabel("force fight [kN]")
        a3.legend(**LEGEND)
    else:
        plot_line(a2, t, static, **REFERENCE, label="static prediction: Eq. 10 × injected mismatch")
    a2.set_ylabel(("force fight F1 − F2 [N]" if two else "force fight F1 − mean of the others [N]"))
    a2.legend(**LEGEND)
    axes[-1].set_xlabel("time [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
    m = result.metrics
    run_title(a1, result, f"actuator forces and force fight (RMS {m['force_fight_rms_N']:.1f} N, "
                       f"peak {m['force_fight_max_abs_N']:.1f} N)")
    return save(fig, path)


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
    if len(parts) > 1 and parts[0] in _PREFIXES:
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
    rms_N = [rms(r.signals["force_fight/true_N"]) for _, r in results]  # NaN for a stage without samples
    # over time, the stages that ran the same trajectory as the last (the comparison: playback against
    # the feedback alone); a longer learning stage would flatten them
    last = results[-1][1].scenario.duration_s
    same = [k for k, (_, r) in enumerate(results) if abs(r.scenario.duration_s - last) < 1e-9]
    for k in (same if len(same) >= 2 else range(len(results))):
        name, r = results[k]
        plot_line(a1, r.time_s, r.signals["force_fight/true_N"], color=f"C{k % 10}", lw=0.8, alpha=0.9,
              label=f"{name}: RMS {rms_N[k]:.0f} N")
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


def sweep_figures(rows: list[dict], varied: list[str], metrics: list[str], grid: dict, folder: Path,
                  name: str = "sweep") -> list[Path]:
    """Each metric against each varied parameter — in a two-parameter grid one line per value of the
    other parameter — with unstable designs (a ``*_stable`` metric false, as ``feedback_stable``) as red crosses and failed points as
    red lines; and a heat map per metric when the sweep is a two-parameter grid (log colours when its
    range spans more than 20×). Labels in words with engineering units, titles "sweep: what"."""
    paths = []
    ok = [r for r in rows if r["status"] == "completed"]
    bad = [r for r in rows if r["status"] != "completed"]
    for m in metrics:
        m_label, m_scale = quantity(m, [r[m] for r in ok if _num(r.get(m))])
        fig, axes = plt.subplots(1, len(varied), figsize=(4.8 * len(varied), 4.0), squeeze=False)
        for ax, k in zip(axes[0], varied):
            k_label, k_scale = quantity(k, [r[k] for r in rows if _num(r.get(k))])
            others = [o for o in varied if o != k]
            groups = {}
            for r in ok:
                if _num(r.get(k)) and _num(r.get(m)):
                    groups.setdefault(tuple(r[o] for o in others) if len(others) == 1 else (), []).append(r)
            for j, (g, rs) in enumerate(sorted(groups.items(), key=lambda kv: kv[0])):
                rs = sorted(rs, key=lambda r: r[k])
                if g:
                    o_label, o_scale = quantity(others[0], [r[others[0]] for r in rows if _num(r.get(others[0]))])
                    lab = f"{o_label.rsplit(' [', 1)[0]} {g[0] * o_scale:.3g}{' ' + o_label.rsplit('[', 1)[1][:-1] if '[' in o_label else ''}"
                else:
                    lab = None
                xs = [r[k] * k_scale for r in rs]
                ys = [r[m] * m_scale for r in rs]
                ax.plot(xs, ys, "o-" if g else "o", ms=4, lw=0.9, color=f"C{j % 10}", label=lab)
                bx = [r[k] * k_scale for r in rs if _unstable(r)]
                by = [r[m] * m_scale for r in rs if _unstable(r)]
                if bx:
                    ax.plot(bx, by, "x", color="r", ms=9, mew=2, label="unstable design" if j == 0 else None)
            for r in bad:
                if _num(r.get(k)):
                    ax.axvline(r[k] * k_scale, color="r", alpha=0.3, lw=0.8)
            ax.set_xlabel(k_label)
            ax.set_ylabel(m_label)
            vals = [r[m] for r in ok if _num(r.get(m))]
            if vals and min(vals) > 0 and max(vals) / min(vals) > 20:
                ax.set_yscale("log")
            ax.grid(True, which="both", alpha=0.3)
            if any(lbl for lbl in ax.get_legend_handles_labels()[1]):
                ax.legend(**LEGEND)
        fig.suptitle(f"{name}: {m_label.rsplit(' [', 1)[0]}" + (f" ({len(bad)} failed point(s): red lines)" if bad else ""),
                     fontsize=TITLE_SIZE)
        paths.append(save(fig, folder / f"summary_{m}.png"))
    if len(grid) == 2:
        paths += [_sweep_heatmap(ok, grid, m, name, folder) for m in metrics]
    return paths


def _sweep_heatmap(ok: list[dict], grid: dict, m: str, name: str, folder: Path) -> Path:
    """The heat map of metric ``m`` over a two-parameter grid (:func:`sweep_figures`)."""
    (k1, v1), (k2, v2) = grid.items()
    l1, s1 = quantity(k1, v1)
    l2, s2 = quantity(k2, v2)
    Z = np.full((len(v2), len(v1)), np.nan)
    U = np.zeros((len(v2), len(v1)), bool)
    for r in ok:
        if r[k1] in v1 and r[k2] in v2:
            Z[v2.index(r[k2]), v1.index(r[k1])] = r[m] if _num(r.get(m)) else np.nan
            U[v2.index(r[k2]), v1.index(r[k1])] = _unstable(r)
    m_label, m_scale = quantity(m, Z[np.isfinite(Z)].ravel())
    fig, ax = plt.subplots(figsize=(6.8, 5))
    norm = colour_norm((Z * m_scale).ravel())
    im = ax.imshow(Z * m_scale, origin="lower", aspect="auto", cmap="viridis", norm=norm)
    ax.set_xticks(range(len(v1)), [f"{v * s1:.3g}" for v in v1])
    ax.set_yticks(range(len(v2)), [f"{v * s2:.3g}" for v in v2])
    ax.set_xlabel(l1)
    ax.set_ylabel(l2)
    for (a, b), z in np.ndenumerate(Z):
        txt = "failed" if np.isnan(z) else f"{z * m_scale:.3g}" + ("\nunstable" if U[a, b] else "")
        ax.text(b, a, txt, ha="center", va="center", fontsize=7, color="r" if U[a, b] else "w")
    fig.colorbar(im, ax=ax, label=m_label + (" (log scale)" if type(norm).__name__ == "LogNorm" else ""))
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
