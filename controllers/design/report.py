"""The design report of the force-fight feedback: gains, poles, bandwidth, margins, robustness table, figures.

Used by ``rigsim design`` and by the run folders of scenarios with the feedback on. Parameter
variations keep the cascade and force-fight gains at their nominal design and change the plant only,
as a manufacturing spread or a wrong parameter estimate would.
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass
from pathlib import Path
import json

import control
import numpy as np

from rigsim.model.tuning import design_gains
from rigsim.model.linear import difference_model, rig_model
from rigsim.model.params import RigParameters, load_rig
from rigsim.controllers.settings import FeedbackSettings
from rigsim.controllers.design.feedback import FeedbackDesign, design, design_metrics, margin_warnings
from rigsim.controllers.design.robustness import DEFAULT_GRID_HZ, Loop, Margins, bandwidth_3db_Hz, margins
from rigsim.outputs.runfolder import strict_json_values

NYQUIST_DELAYS_S = (0.0, 1.0e-3, 2.0e-3, 4.0e-3, 6.0e-3)
TABLE_DELAYS_S = (0.0, 0.5e-3, 1.0e-3, 2.0e-3, 3.0e-3, 4.0e-3)
# (label, rig parameter paths scaled together, model): "diff" = Eq. 9, "rig" = differential channel of
# the coupled two-EMA + surface model (the only one that sees the load side: J_s, l)
VARIATIONS = (
    ("attachment stiffness k_s, k_h", ("surface_attachment.stiffness_N_per_m", "structure_attachment.stiffness_N_per_m"), "diff"),
    ("gearbox stiffness k_GB", ("ema.drivetrain.stiffness_N_per_m",), "diff"),
    ("motor resistance R", ("ema.motor.resistance_ohm",), "diff"),
    ("motor inductance L", ("ema.motor.inductance_q_H",), "diff"),
    ("motor torque constant k_t", ("ema.motor.pm_flux_Wb",), "diff"),
    ("rotor inertia J", ("ema.motor.rotor_inertia_kg_m2",), "diff"),
    ("surface inertia J_s", ("surface.inertia_kg_m2",), "rig"),
    ("hinge lever arm l", ("surface.lever_arm_m",), "rig"),
)
VARIATION_FACTORS = (0.8, 1.2)


def _get(rig: RigParameters, path: str) -> float:
    node = rig
    for part in path.split("."):
        node = getattr(node, part)
    return float(node)


def _override(rig: RigParameters, paths: tuple[str, ...], factor: float) -> RigParameters:
    data = rig.model_dump()
    for path in paths:
        node = data
        *head, last = path.split(".")
        for part in head:
            node = node[part]
        node[last] = _get(rig, path) * factor
    if "surface_attachment.stiffness_N_per_m" in paths:
        data["surface_attachment"].pop("beam", None)
        data["structure_attachment"].pop("beam", None)
    return RigParameters.model_validate(data)


def differential_channel(rig: RigParameters, gains=None) -> control.StateSpace:
    """z_1/u_1 of the coupled rig model (force-fight coordinate 1, ΔF/Δx* split ±1/2 for two EMAs):
    the surface free, not held as in Eq. 9."""
    from rigsim.blocks.rig_computer import force_fight_coordinates  # numba, scipy: loaded only where needed

    sys = rig_model(rig, gains=gains)
    A, B, C = (np.asarray(M, float) for M in (sys.A, sys.B, sys.C))
    n = rig.ema_count
    S, Dist = force_fight_coordinates(n)
    b = B[:, :n] @ Dist[:, :1]
    c = S[:1] @ C[:n]
    return control.ss(A, b, c, np.zeros((1, 1)))


@dataclass
class DesignReport:
    rig: RigParameters
    design: FeedbackDesign
    loop: Loop
    bandwidth_3db_Hz: float
    margins: Margins
    delay_table: list[dict]
    variation_table: list[dict]
    warnings: tuple[str, ...] = ()  # unstable at the rig's latency, margins below the settings' minimum

    @property
    def critical_bus_latency_s(self) -> float:
        """Bus latency at which the loop reaches the stability limit."""
        return self.rig.rates.bus_latency_s + self.margins.delay_margin_s

    def metrics(self) -> dict[str, float]:
        return design_metrics(self.design, self.rig, self.margins, self.bandwidth_3db_Hz, self.warnings)

    def text(self) -> str:
        d, m = self.design, self.margins
        lines = [
            f"force-fight PI ({'LQ output regulator' if d.designed else 'explicit gains'}; "
            f"rho1={d.weights[0]:.3g} 1/N^2, rho2={d.weights[1]:.3g} 1/(N s)^2, rho3={d.weights[2]:.3g} 1/m^2)",
            f"  K_P = {d.kp_m_per_N:.6g} m/N    K_I = {d.ki_m_per_N_s:.6g} m/(N s)",
            f"  loop gain K_P*k_stat = {d.kp_m_per_N * abs(float(np.squeeze(d.plant.dcgain()))):.3g}",
        ]
        if d.designed:
            lines.append(f"  cost J = {d.cost:.6g}, {d.iterations} iterations, residuals of Eq. 14: "
                         + ", ".join(f"{r:.1e}" for r in d.residuals))
        poles = d.closed_loop_poles
        lines.append("  closed-loop poles (no delay) [1/s]: "
                     + ", ".join(f"{p.real:.4g}{p.imag:+.4g}j" if abs(p.imag) > 0 else f"{p.real:.4g}"
                                 for p in poles if p.imag >= 0))
        lines.append(f"  loop delay {self.loop.delay_s * 1e3:.3g} ms (bus {self.rig.rates.bus_latency_s * 1e3:.3g} ms + "
                     f"half a rig period), load cells {self.rig.sensors.load_cell_bandwidth_Hz:g} Hz")
        lines.append(f"  -3 dB bandwidth of dF/dF*: {_hz(self.bandwidth_3db_Hz) + ' Hz' if m.stable else 'none (the loop is unstable)'}")
        lines.append(f"  gain margin {m.gain_margin_dB:.2f} dB at {m.phase_crossover_Hz:.2f} Hz, "
                     f"phase margin {m.phase_margin_deg:.1f} deg at {m.gain_crossover_Hz:.2f} Hz, "
                     f"delay margin {m.delay_margin_s * 1e3:.3f} ms")
        lines.append(f"  unstable beyond a bus latency of {self.critical_bus_latency_s * 1e3:.3f} ms")
        lines += [f"  WARNING: {w}" for w in self.warnings]
        lines.append("")
        lines.append(f"  {'bus latency [ms]':>18} {'GM [dB]':>8} {'PM [deg]':>9} {'DM [ms]':>8} {'BW [Hz]':>8} stable")
        for r in self.delay_table:
            lines.append(f"  {r['bus_latency_s'] * 1e3:18.2f} {r['gain_margin_dB']:8.2f} {r['phase_margin_deg']:9.1f} "
                         f"{r['delay_margin_s'] * 1e3:8.3f} {_hz(r['bandwidth_3db_Hz'], 8)} {r['stable']}")
        lines.append("")
        lines.append("  a plant parameter x its nominal value, the gains nominal:")
        w = max([len("plant parameter")] + [len(r["parameter"]) for r in self.variation_table])
        lines.append(f"  {'plant parameter':>{w}} {'x':>4} {'GM [dB]':>8} {'PM [deg]':>9} {'DM [ms]':>8} "
                     f"{'BW [Hz]':>8} stable")
        for r in self.variation_table:
            lines.append(f"  {r['parameter']:>{w}} {r['factor']:4.2f} {r['gain_margin_dB']:8.2f} {r['phase_margin_deg']:9.1f} "
                         f"{r['delay_margin_s'] * 1e3:8.3f} {_hz(r['bandwidth_3db_Hz'], 8)} {r['stable']}")
        # in TEXT_WIDTH columns (a terminal's, design.txt's): a long line goes on, indented, on the next
        return "\n".join(out for line in lines for out in textwrap.wrap(
            line, TEXT_WIDTH, subsequent_indent=" " * (len(line) - len(line.lstrip()) + 2),
            break_on_hyphens=False, break_long_words=False) or [""])


TEXT_WIDTH = 80  # the report's columns


def _hz(f: float, width: int = 0) -> str:
    """A bandwidth for the tables: '-' where there is none (an unstable loop has no bandwidth)."""
    return f"{f:{width}.2f}" if math.isfinite(f) else f"{'-':>{width}}"


def _row(loop: Loop) -> dict:
    m = margins(loop)
    return {"gain_margin_dB": m.gain_margin_dB, "phase_margin_deg": m.phase_margin_deg, "delay_margin_s": m.delay_margin_s,
            "bandwidth_3db_Hz": bandwidth_3db_Hz(loop) if m.stable else math.nan, "stable": m.stable}


def build_report(rig: RigParameters | None = None, settings: FeedbackSettings | None = None) -> DesignReport:
    rig = rig or load_rig()
    settings = settings or FeedbackSettings(enabled=True)
    d = design(rig, settings)
    loop = d.loop(rig)
    m = margins(loop)
    delays = [_row(d.loop(rig, bus_latency_s=t)) | {"bus_latency_s": t} for t in TABLE_DELAYS_S]
    gains = design_gains(rig)
    variations = []
    for label, paths, kind in VARIATIONS:
        for f in VARIATION_FACTORS:
            rp = _override(rig, paths, f)
            plant = difference_model(rp, gains=gains) if kind == "diff" else differential_channel(rp, gains=gains)
            variations.append({"parameter": label, "factor": f} | _row(d.loop(rig, plant=plant)))
    bw = bandwidth_3db_Hz(loop) if m.stable else math.nan
    return DesignReport(rig, d, loop, bw, m, delays, variations, margin_warnings(m, settings))


def write_figures(report: DesignReport, out: Path) -> list[Path]:
    """nyquist.png (Fig. 4), closed_loop_bode.png; returns the paths written."""
    import matplotlib  # matplotlib: loaded only where needed

    matplotlib.use("Agg")
    from rigsim.outputs.figures import save  # MuJoCo, matplotlib: loaded only where needed
    import matplotlib.pyplot as plt  # matplotlib: loaded only where needed

    out = Path(out)
    paths = []
    d, rig = report.design, report.rig
    f = DEFAULT_GRID_HZ[(DEFAULT_GRID_HZ > 0.05) & (DEFAULT_GRID_HZ < 3000)]
    w = 2 * math.pi * f
    fig, ax = plt.subplots(figsize=(7, 6))
    for tau in NYQUIST_DELAYS_S:
        Lw = d.loop(rig, bus_latency_s=tau).open_loop(w)
        keep = np.abs(Lw) < 20
        ax.plot(Lw.real[keep], Lw.imag[keep], lw=1.2, label=f"bus latency {tau * 1e3:g} ms")
    crit = report.critical_bus_latency_s
    Lw = d.loop(rig, bus_latency_s=crit).open_loop(w)
    keep = np.abs(Lw) < 20
    ax.plot(Lw.real[keep], Lw.imag[keep], "k--", lw=1.0, label=f"critical {crit * 1e3:.2f} ms")
    ax.plot([-1], [0], "r+", ms=14, mew=2, label="stability limit (-1, 0)")
    th = np.linspace(0, 2 * np.pi, 200)
    ax.plot(np.cos(th), np.sin(th), color="0.8", lw=0.8)
    ax.set_xlim(-3, 2)
    ax.set_ylim(-3, 2)
    ax.set_aspect("equal")
    ax.set_xlabel("Re L(jω)")
    ax.set_ylabel("Im L(jω)")
    ax.set_title(r"Force-fight loop: Nyquist with bus delays (exact $e^{-j\omega\tau}$)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right")
    p = out / "nyquist.png"
    p = save(fig, p, tight_layout=False, bbox_inches="tight")
    paths.append(p)

    fig, ax = plt.subplots(figsize=(7, 4))
    T = report.loop.closed_loop(w)
    ax.semilogx(f, 20 * np.log10(np.abs(T)), label="closed-loop model ΔF/ΔF*")
    ax.axhline(-3, color="0.5", ls=":", lw=0.8)
    if math.isfinite(report.bandwidth_3db_Hz):
        ax.axvline(report.bandwidth_3db_Hz, color="0.5", ls=":", lw=0.8)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("|ΔF/ΔF*| [dB]")
    ax.set_title(f"-3 dB bandwidth {report.bandwidth_3db_Hz:.1f} Hz" if math.isfinite(report.bandwidth_3db_Hz)
                 else "closed-loop model ΔF/ΔF*: UNSTABLE at the rig's latency (no bandwidth)")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_ylim(-30, 10)
    ax.legend()
    p = out / "closed_loop_bode.png"
    p = save(fig, p, tight_layout=False, bbox_inches="tight")
    paths.append(p)
    return paths


class DesignCommand:
    """What ``rigsim design`` runs (entry point ``rigsim.designs``: ``feedback``): the report of the
    feedback design for ``rig`` and ``settings``, its refusal of a loop unstable at the rig's latency, and
    the files it writes."""

    def __init__(self, rig: RigParameters, settings: FeedbackSettings):
        self.settings = settings
        self.report = build_report(rig, settings)

    def text(self) -> str:
        return self.report.text()

    def check(self) -> None:
        """Raise :class:`DesignError` for a loop unstable at the rig's bus latency (unless allowed)."""
        from rigsim.controllers.design.lq_output import DesignError  # scipy: loaded only where needed

        if not self.report.margins.stable and not self.settings.allow_unstable:
            raise DesignError("the designed force-fight loop is unstable at the rig's bus latency (above); "
                              "set controllers.feedback.allow_unstable = true to write its report anyway")

    def write(self, folder: Path) -> None:
        """design.txt, design.json and the figures into ``folder``."""
        report = self.report
        (folder / "design.txt").write_text(report.text() + "\n")
        write_figures(report, folder)
        data = {"metrics": report.metrics(), "margins": report.margins.as_dict(), "delay_table": report.delay_table,
                "variation_table": report.variation_table,
                "closed_loop_poles": [[p.real, p.imag] for p in report.design.closed_loop_poles],
                "weights": list(report.design.weights)}
        (folder / "design.json").write_text(json.dumps(strict_json_values(data), indent=2, allow_nan=False) + "\n")

