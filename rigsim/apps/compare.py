"""A run against measured rig data (the paper's Fig. 10 sets its model against test data the same way).

``rigsim compare RUN MEASURED``:

1. **Reads** the measured data: a CSV (a header row: ``name`` headers as ``rigsim export`` writes
   them, or ``name [unit]``) or a MAT file (top-level variables, or fields of structs by dotted path:
   ``signals.ema1.force_N`` as ``rigsim export --format mat`` writes them), with a column map from
   rigsim's signal names to the file's columns (``--map force_fight/measured_N=dF_meas``); columns
   already named as rigsim's signals need no map. The time column is ``time_s`` unless mapped.
2. **Aligns** it in time: the measured samples are interpolated onto the run's time base, and the
   lag is the peak of the cross-correlation of one common signal (``ALIGN_PREFERENCE``; a chirp
   reference correlates sharply), refined to a fraction of a sample by a parabola through the peak.
3. **Compares** each common signal over the overlap: RMS of the difference, the same relative to the
   simulated RMS, correlation coefficient; figure ``compare_signals.png`` (overlay and difference).
4. **For a chirp** (the run's ΔF* is a chirp and both sides have ΔF* and a force fight): the H1
   frequency response ΔF/ΔF* of the measured and of the simulated data (as the run's own analysis:
   :mod:`rigsim.model.frequency_response`), the closed-loop linear model, their -3 dB bandwidths and the
   largest magnitude deviation over the band where both coherences exceed ``MIN_COHERENCE``; and the
   **attachment stiffness the measured data imply**: the scale σ of the surface (or structure)
   attachment stiffness for which the model's *change* T_σ/T_1 best explains the measured response
   relative to the simulated one, min Σ |ln(H_meas/H_sim) − ln(T_σ/T_1)|² over the band. Fitting the
   ratio cancels what the linear model leaves out and the simulation has (dry friction, saturation,
   sampling): fitted to the absolute response (with the load-cell path), the model alone misjudges even
   the nominal simulated rig's σ; the ratio fit finds a σ = 0.7 rig within 2 % and the nominal one at 1
   within 1 % (tests/test_compare.py).
   Figure ``compare_frf.png``.

Everything is written into one folder (``comparison.json``, figures), whole or not at all.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
import csv
import tomllib

import numpy as np

from rigsim.base.errors import ScenarioError
from rigsim.base.plugins import DESIGN_GROUP, entry_point
from rigsim.model.params import RigParameters
from rigsim.outputs.export import load
from rigsim.outputs.runfolder import lifecycle, strict_json_values
from rigsim.simulation.scenario import scenario_from_dict

ALIGN_PREFERENCE = ("force_fight/reference_N", "force_fight/measured_N", "ema1/position_ref_m",
                    "ema1/load_cell/force_N", "surface/hinge_moment_N_m")
MAX_LAG_S = 2.0
FIT_BAND_HZ = (1.0, 100.0)  # where the chirp's H1 estimate and the model are both trustworthy
FIT_ATTACHMENTS = ("surface", "structure")
_UNIT_SUFFIX = re.compile(r"\s*\[[^\]]*\]\s*$")


@dataclass
class Measured:
    """Measured rig data under rigsim's names: time [s] and signals (equal length)."""

    source: str
    time_s: np.ndarray
    signals: dict[str, np.ndarray]


def parse_map(items: list[str]) -> dict[str, str]:
    """``["rigsim/name=column", ...]`` -> {rigsim name: column}."""
    out = {}
    for item in items:
        name, sep, col = item.partition("=")
        if not sep or not name.strip() or not col.strip():
            raise ScenarioError(f"--map {item!r}: expected SIGNAL=COLUMN (e.g. force_fight/measured_N=dF)")
        out[name.strip()] = col.strip()
    return out


def _csv_columns(path: Path) -> dict[str, np.ndarray]:
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{path}: not a text CSV file ({exc.reason})") from None
    if len(rows) < 3:
        raise ScenarioError(f"{path}: a header row and at least two rows of samples are needed")
    header = [_UNIT_SUFFIX.sub("", h).strip() for h in rows[0]]
    try:
        data = np.array([[float(v) for v in r] for r in rows[1:] if r], float)
    except ValueError as exc:
        raise ScenarioError(f"{path}: a value is not a number ({exc})") from None
    if data.ndim != 2 or data.shape[1] != len(header):
        raise ScenarioError(f"{path}: rows of unequal length (the header has {len(header)} columns)")
    return {h: data[:, k] for k, h in enumerate(header)}


def _mat_columns(path: Path) -> dict[str, np.ndarray]:
    import scipy.io  # scipy: loaded only where needed

    try:
        mat = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)
    except (ValueError, OSError, NotImplementedError) as exc:
        raise ScenarioError(f"{path}: not a MAT file scipy reads ({exc})") from None
    out: dict[str, np.ndarray] = {}

    def walk(prefix: str, v) -> None:
        if hasattr(v, "_fieldnames"):  # a struct: its fields by dotted path
            for k in v._fieldnames:
                walk(f"{prefix}.{k}" if prefix else k, getattr(v, k))
        elif isinstance(v, np.ndarray) and v.dtype.kind in "fiu" and v.ndim == 1:
            out[prefix] = v.astype(float)

    for k, v in mat.items():
        if not k.startswith("__"):
            walk(k, v)
    return out


def load_measured(path: Path, column_map: dict[str, str] | None = None, known: tuple[str, ...] = ()) -> Measured:
    """Measured data as rigsim's signals: mapped columns, and columns already named as one of ``known``
    (a MAT file of ``rigsim export``: ``signals.<path with dots>``)."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"{path}: no such file")
    cols = _mat_columns(path) if path.suffix.lower() == ".mat" else _csv_columns(path)
    column_map = dict(column_map or {})
    for name in known:  # unmapped: the same name, or rigsim's own MAT layout
        if name not in column_map:
            for cand in (name, "signals." + name.replace("/", ".")):
                if cand in cols:
                    column_map[name] = cand
                    break
    missing = [f"{n}={c}" for n, c in column_map.items() if c not in cols]
    if missing:
        raise ScenarioError(f"{path}: no column {', '.join(missing)} (the file has: {', '.join(sorted(cols)[:20])})")
    if "time_s" not in column_map:
        raise ScenarioError(f"{path}: no time column (a column time_s, or --map time_s=COLUMN)")
    t = cols[column_map["time_s"]]
    if len(t) < 3 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise ScenarioError(f"{path}: the time column {column_map['time_s']} must be finite and increasing")
    sig = {n: cols[c] for n, c in column_map.items() if n != "time_s"}
    for n, v in sig.items():
        if not np.all(np.isfinite(v)):
            raise ScenarioError(f"{path}: column {column_map[n]} ({n}) holds NaN or inf")
    return Measured(str(path), t, sig)


def estimate_lag_s(t: np.ndarray, sim: np.ndarray, t_meas: np.ndarray, meas: np.ndarray,
                   max_lag_s: float = MAX_LAG_S) -> float:
    """The time by which the measured signal lags the simulated one [s] (measured(t + lag) ≈ sim(t)),
    from the peak of their cross-correlation on the run's uniform time base, refined by a parabola."""
    from scipy import signal  # scipy: loaded only where needed

    dt = float(np.median(np.diff(t)))
    grid = np.arange(t_meas[0], t_meas[-1], dt)
    m = np.interp(grid, t_meas, meas) - np.mean(meas)
    s = sim - np.mean(sim)
    c = signal.correlate(m, s, mode="full", method="fft")
    lags = signal.correlation_lags(len(m), len(s), mode="full") * dt + (grid[0] - t[0])
    ok = np.abs(lags) <= max_lag_s
    if not np.any(ok):
        raise ScenarioError(f"the measured and simulated time bases do not overlap within ±{max_lag_s:g} s")
    idx = np.flatnonzero(ok)
    k = idx[np.argmax(c[ok])]
    if 0 < k < len(c) - 1:  # parabola through the peak and its neighbours
        y0, y1, y2 = c[k - 1], c[k], c[k + 1]
        den = y0 - 2 * y1 + y2
        frac = 0.5 * (y0 - y2) / den if den != 0 else 0.0
        return float(lags[k] + frac * dt)
    return float(lags[k])


def _scaled_rig(rig, attachment: str, sigma: float):
    side = f"{attachment}_attachment"
    att = getattr(rig, side)
    return rig.model_copy(update={side: att.model_copy(update={"stiffness_N_per_m": att.stiffness * sigma,
                                                                 "beam": None})})


def fit_stiffness_scale(f, H_meas, H_sim, band, rig, design, attachment: str = "surface") -> float:
    """σ minimising Σ |ln(H_meas/H_sim) − ln(T_σ/T_1)|² over ``band`` (module docstring): the closed
    loop of ``design`` (the feedback designed for the nominal rig: the gains that ran), its plant with the
    attachment stiffness × σ."""
    from scipy.optimize import minimize_scalar  # scipy: loaded only where needed

    w = 2 * math.pi * f[band]
    T1 = design.loop(rig).closed_loop(w)
    target = np.log(H_meas[band] / H_sim[band])

    def cost(log_sigma: float) -> float:
        T = design.loop(rig, plant=_linear_plant(rig, attachment, math.exp(log_sigma))).closed_loop(w)
        return float(np.sum(np.abs(target - np.log(T / T1)) ** 2))

    res = minimize_scalar(cost, bounds=(math.log(0.1), math.log(10.0)), method="bounded",
                          options={"xatol": 1e-5})
    return float(math.exp(res.x))


def compare(run_folder: Path, measured: Measured, attachment: str = "surface") -> tuple[dict, dict]:
    """(comparison numbers, data for the figures) of a run folder against measured data."""
    if attachment not in FIT_ATTACHMENTS:
        raise ScenarioError(f"--fit {attachment!r}: one of {', '.join(FIT_ATTACHMENTS)}")
    run = load(run_folder)
    sim = run["signals"]
    t = sim["time_s"]
    common = [n for n in sim if n in measured.signals and n != "time_s"]
    if not common:
        raise ScenarioError(f"{measured.source}: no column matches a signal of the run (map them: --map "
                            f"SIGNAL=COLUMN; the run's signals: rigsim signals, or {run_folder}/signals.json)")
    # the first preferred signal that varies on both sides (a constant one has no lag to find)
    varies = [n for n in common if np.ptp(sim[n]) > 0 and np.ptp(measured.signals[n]) > 0]
    if not varies:
        raise ScenarioError(f"{measured.source}: no signal both sides have varies (compared: {', '.join(common)}): "
                            "nothing to align the data on; map a varying signal (a position reference, a load cell)")
    align_on = next((n for n in ALIGN_PREFERENCE if n in varies), varies[0])
    lag = estimate_lag_s(t, sim[align_on], measured.time_s, measured.signals[align_on])
    tm = measured.time_s - lag
    over = (t >= tm[0]) & (t <= tm[-1])
    if np.count_nonzero(over) < 3:
        raise ScenarioError(f"{measured.source}: after aligning (lag {lag:.4g} s) it overlaps the run in fewer than 3 samples")
    tt = t[over]
    aligned = {n: np.interp(tt, tm, measured.signals[n]) for n in common}
    out = {"run": str(run_folder), "measured": measured.source, "aligned_on": align_on, "lag_s": lag,
           "overlap_s": [float(tt[0]), float(tt[-1])], "signals": {}}
    for n in common:
        s, m = sim[n][over], aligned[n]
        rms_s = float(np.sqrt(np.mean(s ** 2)))
        diff = float(np.sqrt(np.mean((m - s) ** 2)))
        corr = float(np.corrcoef(s, m)[0, 1]) if np.std(s) > 0 and np.std(m) > 0 else math.nan
        unit = run["catalogue"].get(n, {}).get("unit", "")
        out["signals"][n] = {"unit": unit, "rms_simulated": rms_s, "rms_difference": diff,
                             "rms_difference_relative": diff / rms_s if rms_s > 0 else math.nan,
                             "correlation": corr}
    data = {"t": tt, "sim": {n: sim[n][over] for n in common}, "meas": aligned}
    sc = scenario_from_dict(tomllib.loads(run["scenario_toml"]), source=str(run_folder / "scenario.toml"))
    ref = sc.controllers.force_fight_reference
    y = next((n for n in ("force_fight/measured_N", "force_fight/true_N") if n in common), None)
    if getattr(ref, "kind", "") == "chirp" and "force_fight/reference_N" in common and y is not None:
        frf, frf_data = _chirp_comparison(run, sc, data, aligned, tt, y, measured, attachment)
        out["frequency_response"] = frf
        data.update(frf_data)
    return out, data


def _chirp_comparison(run: dict, sc, data: dict, aligned: dict, tt: np.ndarray, y: str, measured: Measured,
                      attachment: str) -> tuple[dict, dict]:
    """A chirp's part of :func:`compare`: the measured and simulated frequency responses of ``y`` over the
    force-fight reference, the loop model's, their bandwidths, and the attachment stiffness fit."""
    from rigsim.model.frequency_response import MIN_COHERENCE, h1_estimate, measured_bandwidth_Hz  # scipy.signal

    ref = sc.controllers.force_fight_reference
    fs = sc.log_rate_Hz
    win = (tt >= ref.start_s) & (tt <= ref.start_s + ref.duration_s)
    if np.count_nonzero(win) < 8 * fs:
        raise ScenarioError(f"{measured.source}: the aligned data cover {np.count_nonzero(win) / fs:.3g} s of the "
                            "chirp; its frequency response needs at least 8 s")
    u = "force_fight/reference_N"
    f, Hs, cs = h1_estimate(data["sim"][u][win], data["sim"][y][win], fs)
    _, Hm, cm = h1_estimate(aligned[u][win], aligned[y][win], fs)
    f_lo, f_hi = sorted((ref.start_frequency_Hz, ref.end_frequency_Hz))
    band = (f >= max(FIT_BAND_HZ[0], 2 * f_lo)) & (f <= min(FIT_BAND_HZ[1], f_hi)) & (np.minimum(cs, cm) >= MIN_COHERENCE)
    if np.count_nonzero(band) < 10:
        raise ScenarioError(f"{measured.source}: fewer than 10 frequencies of the chirp with coherence >= "
                            f"{MIN_COHERENCE} on both sides: no frequency response to compare")
    design = entry_point(DESIGN_GROUP, "feedback_model")
    rig = RigParameters.model_validate(tomllib.loads(run["rig_toml"]))
    d = design(rig, sc.controllers.feedback)  # once: the LQ design is the costly part
    loop = d.loop(rig)
    sigma = fit_stiffness_scale(f, Hm, Hs, band, rig, d, attachment)
    loop_fit = d.loop(rig, plant=_linear_plant(rig, attachment, sigma))
    T, T_fit = (_model_response(lp, f, y, rig.rates.bus_latency_s) for lp in (loop, loop_fit))
    dev_ms = 20 * np.log10(np.abs(Hm[band]) / np.abs(Hs[band]))
    dev_mm = 20 * np.log10(np.abs(Hm[band]) / np.abs(T[band]))
    frf = {
        "output": y, "band_Hz": [float(f[band][0]), float(f[band][-1])], "frequencies": int(np.count_nonzero(band)),
        "bandwidth_3db_measured_Hz": measured_bandwidth_Hz(f, Hm, cm, f_lo, f_hi),
        "bandwidth_3db_simulated_Hz": measured_bandwidth_Hz(f, Hs, cs, f_lo, f_hi),
        "bandwidth_3db_model_Hz": _model_bandwidth_Hz(loop, f_lo, f_hi, y, rig.rates.bus_latency_s),
        "max_deviation_measured_vs_simulated_dB": float(np.max(np.abs(dev_ms))),
        "max_deviation_measured_vs_model_dB": float(np.max(np.abs(dev_mm))),
        "fit": {"parameter": f"{attachment}_attachment stiffness scale (both EMAs)", "scale": sigma,
                "stiffness_N_per_m": getattr(rig, f"{attachment}_attachment").stiffness * sigma,
                "nominal_stiffness_N_per_m": getattr(rig, f"{attachment}_attachment").stiffness},
    }
    return frf, dict(f=f, Hs=Hs, Hm=Hm, band=band, T=T, T_fit=T_fit, sigma=sigma, attachment=attachment)


def _linear_plant(rig, attachment: str, sigma: float):
    from rigsim.model.linear import difference_model  # MuJoCo, numba, matplotlib, python-control, scipy: loaded only where needed

    return difference_model(_scaled_rig(rig, attachment, sigma))


def _model_response(loop, f: np.ndarray, output: str, bus_latency_s: float) -> np.ndarray:
    """The linear model of the compared output over ΔF*: the closed loop's true ΔF, and for the load
    cells' ΔF (``force_fight/measured_N``, what a rig measures) that through the load-cell filter and the
    bus latency as the rig computer sees it. NaN at 0 Hz (the PI's integrator)."""
    out = np.full(f.shape, np.nan + 0j)
    pos = f > 0
    w = 2 * math.pi * f[pos]
    out[pos] = loop.closed_loop(w)
    if output == "force_fight/measured_N":
        out[pos] *= loop.sensor(w) * np.exp(-1j * w * bus_latency_s)
    return out


def _model_bandwidth_Hz(loop, f_lo: float, f_hi: float, output: str, bus_latency_s: float) -> float:
    fm = np.logspace(np.log10(f_lo), np.log10(f_hi), 2000)
    mag = 20 * np.log10(np.abs(_model_response(loop, fm, output, bus_latency_s)))
    idx = np.nonzero((mag[:-1] >= -3.0) & (mag[1:] < -3.0))[0]
    return float(fm[idx[0] + 1]) if len(idx) else math.nan


def signals_figure(data: dict, out: dict, path: Path, title: str) -> None:
    from rigsim.outputs.figures import save  # MuJoCo, matplotlib: loaded only where needed
    import matplotlib.pyplot as plt  # matplotlib: loaded only where needed

    names = list(data["sim"])[:6]
    fig, axes = plt.subplots(len(names), 2, figsize=(11, 2.2 * len(names) + 0.8), squeeze=False,
                             gridspec_kw={"width_ratios": [3, 1.3]})
    t = data["t"]
    for (a, b), n in zip(axes, names):
        unit = out["signals"][n]["unit"]
        a.plot(t, data["sim"][n], lw=1.0, label="simulated")
        a.plot(t, data["meas"][n], lw=0.8, ls="--", label="measured (aligned)")
        a.set_ylabel(f"{n}\n[{unit}]")
        b.plot(t, data["meas"][n] - data["sim"][n], lw=0.8, color="C3")
        b.set_ylabel(f"measured − simulated [{unit}]")
        for ax in (a, b):
            ax.grid(True, alpha=0.3)
    axes[0][0].legend()
    axes[-1][0].set_xlabel("time [s]")
    axes[-1][1].set_xlabel("time [s]")
    fig.suptitle(title)
    save(fig, path)


def frf_figure(data: dict, out: dict, path: Path, title: str) -> None:
    from rigsim.outputs.figures import save  # MuJoCo, matplotlib: loaded only where needed
    import matplotlib.pyplot as plt  # matplotlib: loaded only where needed

    f, band = data["f"], data["band"]
    fr = out["frequency_response"]
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    for H, lab, st in ((data["Hm"], "measured (H1)", "o"), (data["Hs"], "simulated (H1)", ".")):
        a1.semilogx(f[band], 20 * np.log10(np.abs(H[band])), st, ms=3, label=lab)
        a2.semilogx(f[band], np.degrees(np.unwrap(np.angle(H[band]))), st, ms=3)
    for T, lab, st in ((data["T"], "linear model, nominal", "k-"),
                       (data["T_fit"], f"linear model, {data['attachment']} stiffness × {data['sigma']:.3f} (fit)", "k--")):
        a1.semilogx(f[band], 20 * np.log10(np.abs(T[band])), st, lw=1, label=lab + f" ({fr['output']})")
        a2.semilogx(f[band], np.degrees(np.unwrap(np.angle(T[band]))), st, lw=1)
    a1.axhline(-3, color="0.5", ls=":", lw=0.8)
    a1.set_ylabel("|ΔF/ΔF*| [dB]")
    a1.set_title(f"{title}\nbandwidth: measured {fr['bandwidth_3db_measured_Hz']:.1f} Hz, simulated "
                 f"{fr['bandwidth_3db_simulated_Hz']:.1f} Hz, model {fr['bandwidth_3db_model_Hz']:.1f} Hz", fontsize=10)
    a1.legend()
    a2.set_ylabel("phase [deg]")
    a2.set_xlabel("frequency [Hz]")
    for a in (a1, a2):
        a.grid(True, which="both", alpha=0.3)
    save(fig, path)


def write(run_folder: Path, measured: Measured, out_dir: Path, attachment: str = "surface",
          figures: bool = True, force: bool = False, notify=lambda message: None) -> dict:
    """The comparison into ``out_dir`` (comparison.json, figures), whole or not at all, through the run
    folders' one lifecycle (:func:`rigsim.outputs.runfolder.lifecycle`): ``force`` replaces only a folder
    rigsim made, and never the run being compared."""
    out_dir, run_folder = Path(out_dir), Path(run_folder)
    if run_folder.resolve().is_relative_to(out_dir.resolve()):
        raise ScenarioError(f"--out {out_dir}: holds the run being compared ({run_folder}); choose another folder")
    with lifecycle(out_dir, force, notify=notify) as folder:  # the target is checked before the work
        result, data = compare(run_folder, measured, attachment)
        if figures:
            title = f"{run_folder.name} against {Path(measured.source).name}"
            signals_figure(data, result, folder.path / "compare_signals.png", f"{title}: signals, aligned (lag "
                           f"{result['lag_s'] * 1e3:.1f} ms)")
            if "frequency_response" in result:
                frf_figure(data, result, folder.path / "compare_frf.png", f"{title}: force-fight frequency response")
        (folder.path / "comparison.json").write_text(json.dumps(strict_json_values(result), indent=2,
                                                                allow_nan=False) + "\n")
    return result
