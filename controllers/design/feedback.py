"""Force-fight PI feedback (Chapter 3.1): designed as an LQ output regulator on Eq. 11, run in the rig computer.

Design (:func:`design`):

- plant: the 9-state difference model Δx*_rod -> ΔF (Eq. 9, :func:`rigsim.model.linear.difference_model`),
  extended with the integral of the force fight (Eq. 11): outputs y = [ΔF, ∫ΔF];
- weights of Eq. 13: Q = Cᵀ·diag(ρ1, ρ2)·C, R = ρ3 (scenario ``controllers.feedback``);
- static output feedback u = -K·y, K = [K_P, K_I], from the conditions of Eq. 14
  (:mod:`rigsim.controllers.design.lq_output`);
- initial-state covariance X (the paper's I): the squares of the states' characteristic magnitudes,
  i.e. X = I in scaled coordinates. Each state's magnitude is its peak in the response to a 10 µm step
  of Δx*_rod (a typical correction), ∫ΔF's is the resulting ΔF times the position-loop time
  constant. This makes J independent of the units the states happen to be written in.

Runtime (:class:`rigsim.controllers.runtime.force_fight_pi.ForceFightPI`), every rig-computer tick: e = ΔF* - ΔF_measured (load cells through the
bus latency), Δx* = K_P·e + K_I·∫e, limited to ±``correction_limit_m`` with clamping anti-windup
(the integrator holds while the output is saturated and e drives it further out).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache

import control
import numpy as np

from rigsim.model.linear import difference_model
from rigsim.model.params import RigParameters
from rigsim.controllers.settings import FeedbackSettings
from rigsim.controllers.design import lq_output
from rigsim.controllers.design.robustness import Loop, Margins

CHARACTERISTIC_CORRECTION_M = 1.0e-5


def extended_plant(G: control.StateSpace) -> control.StateSpace:
    """Eq. 11: the difference model with ∫ΔF appended as a state; outputs [ΔF, ∫ΔF]."""
    A, B, C = (np.asarray(M, float) for M in (G.A, G.B, G.C))
    n = A.shape[0]
    Ae = np.block([[A, np.zeros((n, 1))], [C, np.zeros((1, 1))]])
    Be = np.vstack([B, np.zeros((1, 1))])
    Ce = np.block([[C, np.zeros((1, 1))], [np.zeros((1, n)), np.ones((1, 1))]])
    return control.ss(Ae, Be, Ce, np.zeros((2, 1)), inputs=["position_difference_m"],
                      outputs=["force_fight_N", "force_fight_integral_N_s"],
                      states=list(G.state_labels) + ["force_fight_integral_N_s"], name="extended")


def step_state_peaks(A: np.ndarray, b: np.ndarray, t_end_s: float, n_steps: int) -> np.ndarray:
    """max over k of |x_i(k·T)|, T = t_end_s/n_steps, k = 0..n_steps, for the unit-step response of
    dx/dt = A x + b u from rest: what ``control.step_response`` on that grid gives (tested), in a small
    fraction of its time (it is on the path of every design a controlled run makes).

    Exact sampling (ZOH of a constant input): x[k+1] = Φ x[k] + γ. With B samples per block,
    x[k+B] = Φ^B x[k] + x[B], so the response advances a whole block per matrix product."""
    from scipy.linalg import expm  # scipy: loaded only where needed

    n = len(b)
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A * (t_end_s / n_steps)
    M[:n, n] = b * (t_end_s / n_steps)
    E = expm(M)
    Phi, gamma = E[:n, :n], E[:n, n]
    B = max(1, int(math.isqrt(n_steps)))
    X = np.zeros((n, B))  # x[0 .. B-1]
    for k in range(1, B):
        X[:, k] = Phi @ X[:, k - 1] + gamma
    x_B = Phi @ X[:, B - 1] + gamma
    Phi_B = np.linalg.matrix_power(Phi, B)
    peak = np.abs(X).max(axis=1)
    done = B  # samples 0 .. done-1 are in peak
    while done <= n_steps:
        X = Phi_B @ X + x_B[:, None]  # x[done .. done+B-1]
        take = min(B, n_steps + 1 - done)
        peak = np.maximum(peak, np.abs(X[:, :take]).max(axis=1))
        done += B
    return peak


def characteristic_scales(G: control.StateSpace, position_time_constant_s: float,
                          u0_m: float = CHARACTERISTIC_CORRECTION_M) -> tuple[np.ndarray, float, np.ndarray]:
    """(state scales of the extended plant, input scale [m], output scales [N, N*s]); see the module docstring."""
    poles = np.linalg.eigvals(np.asarray(G.A))
    t_end = 10.0 / min(abs(p.real) for p in poles if p.real < 0)
    xs = step_state_peaks(np.asarray(G.A, float), np.asarray(G.B, float)[:, 0] * u0_m, t_end, 20000)
    f0 = abs(float(np.squeeze(G.dcgain()))) * u0_m
    xs = np.where(xs > 0, xs, 1.0)
    s_int = f0 * position_time_constant_s
    return np.concatenate([xs, [s_int]]), u0_m, np.array([f0, s_int])


@dataclass(frozen=True)
class FeedbackDesign:
    kp_m_per_N: float
    ki_m_per_N_s: float
    designed: bool                      # False: explicit gains from the scenario
    weights: tuple[float, float, float]  # ρ1, ρ2, ρ3
    closed_loop_poles: np.ndarray       # of the extended plant under u = -K y (no delay)
    cost: float
    residuals: tuple[float, float, float]
    iterations: int
    plant: control.StateSpace           # the 9-state difference model designed on

    def loop(self, rig: RigParameters, plant: control.StateSpace | None = None,
             bus_latency_s: float | None = None) -> Loop:
        """The loop as run in the rig: bus latency + half a rig period (ZOH), load-cell filter."""
        lat = rig.rates.bus_latency_s if bus_latency_s is None else bus_latency_s
        return Loop(plant if plant is not None else self.plant, self.kp_m_per_N, self.ki_m_per_N_s,
                    lat + 0.5 / rig.rates.rig_rate_Hz, rig.sensors.load_cell_bandwidth_Hz)


def design_metrics(d: FeedbackDesign, rig: RigParameters, m: Margins, bandwidth_Hz: float,
                   warnings: tuple[str, ...] = ()) -> dict[str, float]:
    """The design figures a run's metrics.json and `rigsim design` report, with the same names. The
    bandwidth of a loop that is unstable at the rig's latency is not a number (null)."""
    return {
        "feedback_kp_m_per_N": d.kp_m_per_N,
        "feedback_ki_m_per_N_s": d.ki_m_per_N_s,
        "bandwidth_3db_predicted_Hz": bandwidth_Hz if m.stable else math.nan,
        "gain_margin_dB": m.gain_margin_dB,
        "phase_margin_deg": m.phase_margin_deg,
        "delay_margin_s": m.delay_margin_s,
        "critical_bus_latency_s": rig.rates.bus_latency_s + m.delay_margin_s,
        "feedback_stable": bool(m.stable),
        "feedback_margin_warnings": list(warnings),
    }


def margin_warnings(m: Margins, settings: FeedbackSettings) -> tuple[str, ...]:
    """What is unsafe about the loop as run: unstable, or a margin below the settings' minimum."""
    out = []
    if not m.stable:
        out.append(f"the force-fight loop is UNSTABLE at the rig's bus latency (phase margin {m.phase_margin_deg:.1f} deg, "
                   f"delay margin {m.delay_margin_s * 1e3:.3f} ms)")
    if m.gain_margin_dB < settings.min_gain_margin_dB:
        out.append(f"gain margin {m.gain_margin_dB:.2f} dB is below the minimum "
                   f"controllers.feedback.min_gain_margin_dB = {settings.min_gain_margin_dB:g} dB")
    if m.phase_margin_deg < settings.min_phase_margin_deg:
        out.append(f"phase margin {m.phase_margin_deg:.1f} deg is below the minimum "
                   f"controllers.feedback.min_phase_margin_deg = {settings.min_phase_margin_deg:g} deg")
    return tuple(out)


def check_design(rig: RigParameters, settings: FeedbackSettings) -> tuple[Margins, tuple[str, ...]]:
    """(margins of the loop as run, warnings); a :class:`~.lq_output.DesignError` when the loop is unstable at
    the rig's latency and ``settings.allow_unstable`` is false (a run and ``rigsim design`` refuse it)."""
    return _check_cached(rig.model_dump_json(), settings.model_dump_json())


@lru_cache(maxsize=64)
def _check_cached(rig_json: str, settings_json: str) -> tuple[Margins, tuple[str, ...]]:
    from rigsim.controllers.design.robustness import margins  # matplotlib, python-control, scipy: loaded only where needed

    rig = RigParameters.model_validate(json.loads(rig_json))
    st = FeedbackSettings.model_validate(json.loads(settings_json))
    d = design(rig, st)
    m = margins(d.loop(rig))
    if not m.stable and not st.allow_unstable:
        raise lq_output.DesignError(
            f"controllers.feedback: the designed PI (K_P = {d.kp_m_per_N:.4g} m/N, K_I = {d.ki_m_per_N_s:.4g} m/(N s)) "
            f"makes the force-fight loop unstable at the rig's bus latency of {rig.rates.bus_latency_s * 1e3:.3g} ms "
            f"(phase margin {m.phase_margin_deg:.1f} deg, stable only up to "
            f"{(rig.rates.bus_latency_s + m.delay_margin_s) * 1e3:.3g} ms): raise rho_effort_per_m2 or lower the "
            "gains; set controllers.feedback.allow_unstable = true to run it anyway (to study the instability)")
    return m, margin_warnings(m, st)


def run_outcome(rig: RigParameters, settings: FeedbackSettings) -> tuple[FeedbackDesign, Loop, dict]:
    """What a run reports of its design: the design, its loop as run and the design metrics (a
    :class:`~.lq_output.DesignError` when the design fails or the loop is refused)."""
    from rigsim.controllers.design.robustness import bandwidth_3db_Hz  # matplotlib, python-control, scipy: loaded only where needed

    d = design(rig, settings)
    loop = d.loop(rig)
    m, warnings = check_design(rig, settings)
    metrics = design_metrics(d, rig, m, bandwidth_3db_Hz(loop), warnings)
    metrics.update(friction_metrics(d, rig, settings))
    return d, loop, metrics


def friction_metrics(d: FeedbackDesign, rig: RigParameters, settings: FeedbackSettings) -> dict[str, float]:
    """The design's loop with and without the dry friction's describing function at the settings'
    operating point: the quasi-linear bandwidth and the margins of the plant with b_eq at it (NaN with
    the friction off)."""
    from rigsim.controllers.design.friction import friction_plant, friction_term_at_bandwidth  # python-control, scipy: loaded only where needed
    from rigsim.controllers.design.robustness import margins  # python-control, scipy: loaded only where needed

    frictionless = d.loop(rig, difference_model(rig))
    without = margins(frictionless)
    out = {"gain_margin_without_friction_dB": without.gain_margin_dB,
           "phase_margin_without_friction_deg": without.phase_margin_deg}
    nan = dict(bandwidth_3db_predicted_with_friction_Hz=math.nan, friction_viscous_equivalent_N_m_s_per_rad=math.nan,
               gain_margin_with_friction_dB=math.nan, phase_margin_with_friction_deg=math.nan)
    if not (rig.ema.drivetrain.friction and without.stable):
        return {**out, **nan}
    bw, b = friction_term_at_bandwidth(frictionless, rig, settings.design_force_fight_amplitude_N,
                                       settings.design_rod_load_N)
    if not math.isfinite(bw):
        return {**out, **nan}
    with_ = margins(d.loop(rig, friction_plant(rig, b)))
    return {**out, "bandwidth_3db_predicted_with_friction_Hz": bw, "friction_viscous_equivalent_N_m_s_per_rad": b,
            "gain_margin_with_friction_dB": with_.gain_margin_dB, "phase_margin_with_friction_deg": with_.phase_margin_deg}


def design(rig: RigParameters, settings: FeedbackSettings) -> FeedbackDesign:
    """The PI gains for ``rig`` from the weights in ``settings`` (cached: sweeps design once per rig)."""
    return _design_cached(rig.model_dump_json(), settings.model_dump_json())


@lru_cache(maxsize=64)
def _design_cached(rig_json: str, settings_json: str) -> FeedbackDesign:
    rig = RigParameters.model_validate(json.loads(rig_json))
    st = FeedbackSettings.model_validate(json.loads(settings_json))
    d = _design_on(rig, st, difference_model(rig))
    if not (st.friction_in_design and rig.ema.drivetrain.friction and d.designed):
        return d
    # the dry friction's describing function at the design's own bandwidth: design, take b_eq there,
    # design on the plant with it, until b_eq settles (a few rounds: it moves little with the gains)
    from rigsim.controllers.design.friction import friction_plant, friction_term_at_bandwidth  # python-control, scipy: loaded only where needed

    b = 0.0
    for _ in range(8):
        _, b_new = friction_term_at_bandwidth(d.loop(rig, difference_model(rig)), rig,
                                              st.design_force_fight_amplitude_N, st.design_rod_load_N)
        if abs(b_new - b) <= 1e-3 * b_new:
            break
        b = b_new
        d = _design_on(rig, st, friction_plant(rig, b))
    return d


def _design_on(rig: RigParameters, st: FeedbackSettings, G: control.StateSpace) -> FeedbackDesign:
    """The LQ design (or the explicit gains) of ``st`` on the difference model ``G``."""
    Ge = extended_plant(G)
    A, B, C = (np.asarray(M, float) for M in (Ge.A, Ge.B, Ge.C))
    weights = (st.rho_dynamic_per_N2, st.rho_static_per_N2_s2, st.rho_effort_per_m2)
    if st.proportional_gain_m_per_N is not None:
        K = np.array([[st.proportional_gain_m_per_N, st.integral_gain_m_per_N_s]])
        poles = np.linalg.eigvals(A - B @ K @ C)
        return FeedbackDesign(float(K[0, 0]), float(K[0, 1]), False, weights, poles[np.argsort(poles.real)],
                              math.nan, (math.nan,) * 3, 0, G)
    Q = C.T @ np.diag(weights[:2]) @ C
    R = np.array([[weights[2]]])
    xs, us, ys = characteristic_scales(G, 1.0 / (2 * math.pi * rig.cascade.position_bandwidth_Hz))
    res = lq_output.solve(A, B, C, Q, R, X=np.diag(xs ** 2), state_scale=xs, input_scale=[us], output_scale=ys)
    return FeedbackDesign(float(res.K[0, 0]), float(res.K[0, 1]), True, weights, res.closed_loop_poles, res.cost,
                          res.residuals, res.iterations, G)
