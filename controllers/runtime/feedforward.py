"""GRNN feedforward with online learning through an error transfer function (Eq. 15, Fig. 7).

The force fight the load cells measure is the difference plant driven by the commanded position
difference u (feedback + feedforward corrections) and the unknown mismatch m(F, x_rod) acting at the
same input (the static mismatch shifts the outputs as a reference offset would):

    ΔF_meas = H_lc(s)·G(s)·(u + m) + noise, delayed by the bus latency.

The network estimates m: NN = Θᵀ·Â(F, x_rod), and the feedforward adds Δx*_GRNN = -NN to the
position difference. The Luenberger observer runs the reduced model (Eq. 9, extended by the load-cell
filter; A_ff, B_ff, C_ff) on the known input plus the network's estimate:

    x̂[k+1] = Φ x̂[k] + Γ·(u[k-d] + Θᵀ Â[k-d]) + L·(y[k] - C x̂[k])

where d is the bus latency in rig ticks (the observer runs on the inputs delayed as the measurement
is). The output error e = y - C x̂ obeys e = H·(m - Θᵀ Â) with the error transfer function
H(z) = C (zI - Φ + L C)⁻¹ Γ, the discrete form of Eq. 15.

The law of Fig. 7 as drawn, Θ += η·T·e·Â, needs H strictly positive real. A ZOH-discretised
strictly proper H never is (Re H(e^{jω}) < 0 somewhere on the unit circle: the rig's reaches
-0.16·H(1), even a first-order lag's -0.012), so it is not offered. Learning works on the filtered
activations ζ = H·Â (each activation through H; e = ζᵀ(Θ* - Θ) while Θ is constant), with ε either

- ``augmented`` (default): the augmented error ε = e + H·(ΘᵀÂ) - Θᵀζ = ζᵀ(Θ* - Θ) exactly, also while
  Θ moves (H·(ΘᵀÂ) is one more filter state driven by the network's output): an exact linear
  regression, with no condition on H;
- ``filtered``: ε = e, which equals ζᵀ(Θ* - Θ) only while Θ changes slowly against H: on a 20 ms
  lag it diverges between η = 60 and 80 1/s with the normalised step (tested). Kept to compare.

and the gain either

- ``least_squares`` (default): recursive least squares on the normalised regression x = ζ/|ζ|,
  ε/|ζ| = xᵀ(Θ* - Θ): Θ += P x (ε/|ζ|)/(1 + xᵀPx), P -= P x xᵀP/(1 + xᵀPx), P₀ = η·T·I. Its first step
  is the normalised step; P then falls in each direction of the weights as that direction is excited
  (a per-direction 1/t schedule), and Θ ends at the least-squares fit of every point seen, where the
  constant step leaves the final weights fitted to the unrepresentable residual of the last points
  visited (its error grows with η). It does not track a mismatch that changes within a run;
- ``normalised``: the constant step, Θ += η·T·ε·ζ / (ε₀ + ζᵀζ), a normalised LMS: stable on the
  augmented error for any η·T < 2 (η < 4000 1/s at 2 kHz).

η [1/s] is the rate at which a fully active neuron takes in the error at the start. Weights stay bounded
by projection onto |Θ_i| <= ``weight_limit_m`` and, optionally, leakage toward the initial weights.

Observer gain L: the steady-state discrete Kalman gain (predictor form) for a white input disturbance
of ``observer_disturbance_m`` per rig tick against the load cells' noise, solved in the scaled
coordinates of the feedback design. It makes Φ - L C Schur stable (asymptotically stable estimation
error) for any positive weights, and trades observer speed against noise by a physical ratio.
"""

from __future__ import annotations

import json
import math
from collections import namedtuple
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from rigsim.base.errors import ScenarioError
from rigsim.base.jit import inline_kernel, kernel
from rigsim.model.params import RigParameters
from rigsim.blocks.pi import clip
from rigsim.base.records import Record
from rigsim.blocks.rig_computer import map_coordinates, measured_coordinate_N
from rigsim.engine.signals import Signal
from rigsim.controllers.runtime.grnn import Grnn, GrnnInput, activations_into
from rigsim.simulation.controller import CompiledController, Kernels, MismatchMap
from rigsim.controllers.settings import GrnnSettings
from rigsim.controllers.design.design_cache import record



@dataclass(frozen=True)
class ErrorModel:
    """Discrete observer and error transfer function at the rig-computer period."""

    Phi: np.ndarray        # Φ - L C: the observer (estimation-error) dynamics
    Gamma: np.ndarray      # Γ: input matrix (ZOH)
    L: np.ndarray          # observer gain
    C: np.ndarray          # output row (load-cell filter state)
    period_s: float
    static_gain_N_per_m: float  # H(z=1)
    spr: bool
    min_real_part: float   # min over the unit circle of Re H, relative to H(1)

    @property
    def observer_poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.Phi)


def error_model(rig: RigParameters, disturbance_m: float, n_freq: int = 4000) -> ErrorModel:
    # the design tools (python-control, scipy.linalg) load here, not with the runtime kernels
    from scipy.linalg import expm, solve_discrete_are  # scipy: loaded only where needed

    from rigsim.model.linear import difference_model  # MuJoCo, numba, matplotlib, python-control, scipy: loaded only where needed

    from rigsim.controllers.design.feedback import characteristic_scales  # MuJoCo, numba, matplotlib, python-control, scipy: loaded only where needed

    G = difference_model(rig)
    A, B, C = (np.asarray(M, float) for M in (G.A, G.B, G.C))
    n = A.shape[0]
    wl = 2 * math.pi * rig.sensors.load_cell_bandwidth_Hz
    Aa = np.zeros((n + 1, n + 1))
    Aa[:n, :n] = A
    Aa[n, :n] = wl * C[0]
    Aa[n, n] = -wl
    Ba = np.vstack([B, [[0.0]]])
    Ca = np.zeros((1, n + 1))
    Ca[0, n] = 1.0
    T = 1.0 / rig.rates.rig_rate_Hz
    # exact ZOH discretisation
    M = np.zeros((n + 2, n + 2))
    M[: n + 1, : n + 1] = Aa * T
    M[: n + 1, n + 1:] = Ba * T
    E = expm(M)
    Ad, Bd = E[: n + 1, : n + 1], E[: n + 1, n + 1:]
    # Kalman gain in scaled coordinates (x = S z)
    xs, _, ys = characteristic_scales(G, 1.0 / (2 * math.pi * rig.cascade.position_bandwidth_Hz))
    S = np.concatenate([xs[:n], [ys[0]]])
    Si = 1.0 / S
    Az = Si[:, None] * Ad * S[None, :]
    Bz = Si[:, None] * Bd
    Cz = Ca * S[None, :] / ys[0]
    W = (Bz @ Bz.T) * disturbance_m ** 2 + 1e-12 * np.eye(n + 1)
    V = np.array([[(rig.sensors.load_cell_noise_N / ys[0]) ** 2]])
    P = solve_discrete_are(Az.T, Cz.T, W, V)
    Lz = Az @ P @ Cz.T @ np.linalg.inv(Cz @ P @ Cz.T + V)
    L = S[:, None] * Lz / ys[0]
    Phi = Ad - L @ Ca
    if np.max(np.abs(np.linalg.eigvals(Phi))) >= 1.0:
        raise RuntimeError("GRNN observer: the Kalman gain does not stabilise the estimation error")
    # error transfer function on the unit circle, H(e^{jωT})
    w = np.linspace(0.0, math.pi, n_freq)
    z = np.exp(1j * w)
    Hz = np.array([(Ca @ np.linalg.solve(zk * np.eye(n + 1) - Phi, Bd))[0, 0] for zk in z[:: max(1, n_freq // 800)]])
    h1 = float(np.real(Hz[0]))
    min_re = float(np.min(Hz.real) / h1)
    return ErrorModel(Phi, Bd[:, 0].copy(), L[:, 0].copy(), Ca[0].copy(), T, h1, bool(min_re > 0), min_re)


FF_PARAMETERS = Record("GRNN feedforward parameters", {
    "eta_T": "η·T: the learning rate per rig tick",
    "limit_m": "projection bound |Θ_i|",
    "leak_T": "leakage rate per rig tick (pull toward the initial weights)",
    "eps": "ε of the normalised gradient [N²]",
    "static_gain_N_per_m": "H(1)",
    "augmented": "1: the augmented-error law; 0: the filtered-activation law on e",
    "least_squares": "1: the recursive least-squares gain P (from η·T·I); 0: the constant normalised step η·T",
    "learning": "1: learning on; 0: the weights are played back frozen",
    "inv_n_ema": "1/N: the inputs are the means over the EMAs",
    "ratio_m_per_rad": "r: rod speed per motor speed (the speed input)",
    "weights_div": "rig ticks per logged weights sample",
}, integers=("augmented", "least_squares", "learning", "weights_div"))
FF_STATE = Record("GRNN feedforward state (per force-fight coordinate)", {
    "hist_index": "the input history's ring position",
    "estimate_m": "NN: the network's mismatch estimate at the current operating point",
    "error_N": "e = y - C x̂: the observer's output error",
    "correction_m": "Δx*_GRNN = -NN",
}, integers=("hist_index",))
WEIGHTS_LOG = Record("GRNN weights log state", {"n": "weight samples written"}, integers=("n",))
# the feedforward's arrays, by name (the compiled kernels take them as one ``data``)
GrnnNet = namedtuple("GrnnNet", "input_codes ranges exponents grid inv_2sigma2 scratch q")
GrnnObserver = namedtuple("GrnnObserver", "Phi Gamma L M work hist_u a_now hist_a P Pz")
# one force-fight coordinate's arrays of the learning law (ff_learn): its weights and their start, its
# observer matrix M, the shared work array, Φ, Γ, L, its input history, the activations' history and now,
# its least-squares gain matrix P (N x N) and a work vector for P·x (N)
LearnArrays = namedtuple("LearnArrays", "theta theta0 M work Phi Gamma L hist_u hist_a a_now P Pz")
GrnnData = namedtuple("GrnnData", "params state net observer theta theta0 S T scratch weights_time_s weights_m "
                      "weights_log")  # S, T: the rig's, live (RigContext)
# the network's possible inputs, as the loop computes them from the rig computer's inputs
GRNN_INPUTS = ("force", "stroke", "speed")
GRNN_FORCE, GRNN_STROKE, GRNN_SPEED = range(3)


@kernel
def ff_estimate(theta, a_now):
    """NN = Θᵀ·Â [m]."""
    est = 0.0
    for i in range(theta.shape[0]):
        est += theta[i] * a_now[i]
    return est


# the observer matrix M's columns: x̂ (M_XHAT), the filtered activations ζ_1..ζ_N (from M_ZETA), then
# H·(ΘᵀÂ), the augmented error's term (M_ZETA + N)
M_XHAT, M_ZETA = 0, 1


@kernel
def ff_learn(y_meas_N, u_applied_m, arrays, st, p):
    """One tick: record the applied input, take the gradient step on the observer error, advance
    the observer and the filtered activations (see the module docstring). ``arrays``: one coordinate's
    :data:`LearnArrays`; ``st``, ``p``: rows of :data:`FF_STATE`, :data:`FF_PARAMETERS`."""
    theta, theta0, M, work, Phi, Gamma, L = (arrays.theta, arrays.theta0, arrays.M, arrays.work, arrays.Phi,
                                            arrays.Gamma, arrays.L)
    hist_u, hist_a, a_now = arrays.hist_u, arrays.hist_a, arrays.a_now
    nx, ncol = M.shape
    N = theta.shape[0]
    cell = nx - 1  # the row of the load-cell filter state: what C selects
    aug = M_ZETA + N  # the column of H·(ΘᵀÂ), after ζ_1..ζ_N
    # the inputs that produced what the load cells show now: d ticks ago
    idx = st.hist_index
    hist_u[idx] = u_applied_m
    # element loops, not slice copies: for a slice copy numba compiles its shape-mismatch message
    # (string formatting), seconds of a first run's compile
    for i in range(a_now.shape[0]):
        hist_a[idx, i] = a_now[i]
    idx = (idx + 1) % hist_u.shape[0]
    st.hist_index = idx
    u_d = hist_u[idx]
    e = y_meas_N - M[cell, M_XHAT]
    st.error_N = e
    if p.learning != 0:
        # filtered activations ζ = H·Â: the observer-matrix row of the load-cell state
        zz = 0.0
        for i in range(N):
            zz += M[cell, M_ZETA + i] * M[cell, M_ZETA + i]
        err = e
        if p.augmented != 0:  # ε = e + H·(ΘᵀÂ) - Θᵀζ
            err += M[cell, aug]
            for i in range(N):
                err -= theta[i] * M[cell, M_ZETA + i]
        if p.least_squares != 0:
            # recursive least squares on the normalised regression x = ζ/|ζ|, ε/|ζ| = xᵀ(Θ* - Θ):
            # Θ += P x ε/|ζ| / (1 + xᵀPx), P -= P x xᵀP / (1 + xᵀPx)
            P, Pz = arrays.P, arrays.Pz
            inv = 1.0 / math.sqrt(p.eps + zz)
            den = 1.0
            for r in range(N):
                acc = 0.0
                for c in range(N):
                    acc += P[r, c] * M[cell, M_ZETA + c]
                Pz[r] = acc * inv
                den += M[cell, M_ZETA + r] * inv * Pz[r]
            g = err * inv / den
            for i in range(N):
                theta[i] += Pz[i] * g
            for r in range(N):  # v vᵀ: P stays exactly symmetric
                pr = Pz[r] / den
                for c in range(N):
                    P[r, c] -= pr * Pz[c]
        else:
            g = p.eta_T * err / (p.eps + zz)
            for i in range(N):
                theta[i] += M[cell, M_ZETA + i] * g
        lim, leak = p.limit_m, p.leak_T
        for i in range(N):
            if leak != 0.0:
                theta[i] -= leak * (theta[i] - theta0[i])
            theta[i] = clip(theta[i], lim)  # projection onto the bounds
    # M <- Φ M + Γ [u_d + Θᵀâ_d, â_dᵀ, Θᵀâ_d] + L y e_0ᵀ
    nn = u_d
    for i in range(N):
        nn += theta[i] * hist_a[idx, i]
    # row by row with the column index innermost (contiguous, so it vectorises); each element sums
    # Φ[r, c]·M[c, j] over c in the same order as the plain triple loop: the same rounding
    for r in range(nx):
        for j in range(ncol):
            work[r, j] = 0.0
        for c in range(nx):
            phi = Phi[r, c]
            for j in range(ncol):
                work[r, j] += phi * M[c, j]
        g = Gamma[r]
        work[r, M_XHAT] += g * nn
        for i in range(N):
            work[r, M_ZETA + i] += g * hist_a[idx, i]
        work[r, aug] += g * (nn - u_d)
        work[r, M_XHAT] += L[r] * y_meas_N
    for r in range(nx):
        for j in range(ncol):
            M[r, j] = work[r, j]


@kernel
def network_inputs_into(q, inputs_code, p, ema_inputs):
    """The network's inputs (means over the EMAs driven: load-cell force, measured position, rod speed)
    into q. Over the driven EMAs only: once one is passivated the others share its load, and the
    mismatch a driven EMA shows follows the load it carries."""
    n = ema_inputs.shape[0]
    driven = 0
    for i in range(n):
        driven += 1 - ema_inputs[i].passivated
    for k in range(inputs_code.shape[0]):
        code = inputs_code[k]
        s = 0.0
        for i in range(n):
            if ema_inputs[i].passivated:
                continue
            if code == GRNN_FORCE:
                s += ema_inputs[i].load_cell_force_N
            elif code == GRNN_STROKE:
                s += ema_inputs[i].position_meas_m
            else:
                s += ema_inputs[i].motor_speed_rad_s
        scale = p.inv_n_ema if driven == n else 1.0 / max(driven, 1)
        q[k] = scale * s if code != GRNN_SPEED else scale * p.ratio_m_per_rad * s


@kernel
def map_grnn_coordinates(T, theta, theta0, M, hist_u, w):
    """At a reconfiguration: every per-coordinate quantity ← T·it (weights, their start, the observer's
    x̂ and the augmented error's state, the input history); the filtered activations ζ are the same in
    every coordinate (H·Â) and stay."""
    for i in range(theta.shape[1]):
        map_coordinates(T, theta[:, i], w)
        map_coordinates(T, theta0[:, i], w)
    for r in range(M.shape[1]):
        map_coordinates(T, M[:, r, M_XHAT], w)
        map_coordinates(T, M[:, r, M.shape[2] - 1], w)
    for k in range(hist_u.shape[1]):
        map_coordinates(T, hist_u[:, k], w)


@inline_kernel
def grnn_correct(data, inputs, ema_inputs, u, c):
    """u_j += -NN_j(F, x, ...) in every force-fight coordinate j."""
    p, st, net, theta, a_now = data.params[0], data.state, data.net, data.theta, data.observer.a_now
    if inputs.reconfigured:
        obs = data.observer
        map_grnn_coordinates(data.T, theta, data.theta0, obs.M, obs.hist_u, data.scratch)
    network_inputs_into(net.q, net.input_codes, p, ema_inputs)
    activations_into(net.q, net.ranges, net.exponents, net.grid, net.inv_2sigma2[0], net.scratch, a_now)
    for j in range(theta.shape[0]):
        est = ff_estimate(theta[j], a_now)
        st[j].estimate_m = est
        st[j].correction_m = -est
        u[j] += -est


@inline_kernel
def grnn_update(data, inputs, ema_inputs, u, c):
    """Observer and gradient step of every coordinate with the applied totals; the weights log. Once the
    monitors stop the compensation (``inputs.compensation_on`` 0) the network learns no more: its
    inputs may be a faulty sensor's, and its output has stopped reaching the EMAs."""
    p, st, obs, theta, theta0, S = data.params[0], data.state, data.observer, data.theta, data.theta0, data.S
    w_t, w_buf, w_st = data.weights_time_s, data.weights_m, data.weights_log[0]
    for j in range(theta.shape[0] if inputs.compensation_on else 0):
        applied = 0.0
        for i in range(S.shape[1]):
            applied += S[j, i] * c[i]
        arrays = LearnArrays(theta=theta[j], theta0=theta0[j], M=obs.M[j], work=obs.work, Phi=obs.Phi,
                             Gamma=obs.Gamma, L=obs.L, hist_u=obs.hist_u[j], hist_a=obs.hist_a, a_now=obs.a_now,
                             P=obs.P[j], Pz=obs.Pz)
        ff_learn(measured_coordinate_N(S, j, ema_inputs), u[j] + applied, arrays, st[j], p)
    if inputs.tick % p.weights_div == 0 and w_st.n < w_t.shape[0]:
        w_t[w_st.n] = inputs.time_s
        for j in range(theta.shape[0]):  # element loops: see ff_learn
            for i in range(theta.shape[1]):
                w_buf[w_st.n, j, i] = theta[j, i]
        w_st.n += 1


@inline_kernel
def grnn_log(data, row):
    st = data.state[0]
    row.correction_m = st.correction_m
    row.identified_mismatch_m = st.estimate_m
    row.observer_error_N = st.error_N


class GrnnFeedforward(CompiledController):
    """The GRNN feedforward on the compiled-controller protocol: one network and observer per
    force-fight coordinate (one for two EMAs); ``net`` is coordinate 1's network (its weights are
    the learnt ones, in place)."""

    name = "feedforward"
    signals = (Signal("correction_m", "m", "Δx*_GRNN = -NN of the feedforward (coordinate 1)", "feedforward"),
               Signal("identified_mismatch_m", "m", "NN: the network's mismatch estimate (coordinate 1)",
                      "feedforward"),
               Signal("observer_error_N", "N", "e = y - C x̂ of the learning observer (coordinate 1)",
                      "feedforward"))
    kernels = Kernels(correct=grnn_correct, update=grnn_update, log=grnn_log)
    metrics = (  # what analyse() adds to metrics.json (controllers.learning.learning_metrics)
        Signal("identification_error_rms_m", "m", "final network against the true mismatch at the visited points",
               "feedforward"),
        Signal("identification_error_relative", "", "the same over the RMS of the true mismatch there", "feedforward"),
        Signal("identification_floor_relative", "", "the best any weights of the network reach there (least "
               "squares), over the same RMS", "feedforward"),
        Signal("true_mismatch_rms_visited_m", "m", "RMS of the true mismatch at the visited points", "feedforward"),
        Signal("identification_time_to_90pct_s", "s", "time to 90 % of the final identification (null: none)",
               "feedforward"),
        Signal("handover_ratio_last10pct", "", "RMS feedback over RMS feedforward correction, last 10 %", "feedforward"),
        Signal("feedback_correction_rms_last10pct_m", "m", "RMS feedback correction, last 10 %", "feedforward"),
        Signal("feedforward_correction_rms_last10pct_m", "m", "RMS feedforward correction, last 10 %", "feedforward"),
        Signal("weights_change_last10pct_relative", "", "largest weight change over the last 10 %, of the largest",
               "feedforward"),
        Signal("weights_max_abs_m", "m", "largest |Θ_i| over the run", "feedforward"),
        Signal("identified_surface_change_last10pct_relative", "", "how far the identified surface moved, last 10 %",
               "feedforward"),
        Signal("identified_backlash_step_m", "m", "m(x, +F_s) - m(x, -F_s) identified", "feedforward"),
        Signal("true_backlash_step_m", "m", "the same of the true mismatch", "feedforward"),
        Signal("backlash_step_force_N", "N", "F_s: the first force centre", "feedforward"),
        Signal("observer_error_rms_last10pct_N", "N", "RMS of the observer's output error, last 10 %", "feedforward"),
    )

    def __init__(self, net: Grnn, em: ErrorModel, settings: GrnnSettings, latency_ticks: int, S: np.ndarray,
                 ratio_m_per_rad: float, rig_rate_Hz: float, n_rig_ticks: int, initial_weights_m=None,
                 T: np.ndarray | None = None):
        """``initial_weights_m``: Θ of every force-fight coordinate (a previous stage's); None: the network's.
        ``S``, ``T``: the rig's coordinates and reconfiguration map (kept, not copied: :class:`RigContext`)."""
        n_c, n_ema = S.shape
        N, nx = net.n_neurons, len(em.Gamma)
        theta = np.zeros((n_c, N))
        if initial_weights_m is None:
            theta[:] = net.theta
        else:
            init = np.asarray(initial_weights_m, float)
            if init.size != theta.size:
                raise ScenarioError(f"controllers.grnn: initial weights have {init.size} values, the network "
                                    f"{n_c} x {N} (force-fight coordinates x neurons)")
            theta[:] = init.reshape(n_c, N)
        net.theta = theta[0]  # coordinate 1's network learns in place
        self.series = (Signal("grnn/weights_m", "m", f"the network's weights Θ ({N} a force-fight coordinate, "
                              "coordinate after coordinate)", "feedforward", rate_Hz=settings.weights_log_rate_Hz),)
        self.net, self.em, self.settings, self.theta = net, em, settings, theta
        w_div = max(1, int(round(rig_rate_Hz / settings.weights_log_rate_Hz)))
        n_w = n_rig_ticks // w_div + 1
        self.params = FF_PARAMETERS.pack(
            eta_T=settings.learning_rate_per_s * em.period_s, limit_m=settings.weight_limit_m,
            leak_T=settings.leakage_per_s * em.period_s, eps=(1e-3 * em.static_gain_N_per_m) ** 2,
            static_gain_N_per_m=em.static_gain_N_per_m, augmented=int(settings.learning_law == "augmented"),
            least_squares=int(settings.learning_gain == "least_squares"),
            learning=int(settings.learning),
            inv_n_ema=1.0 / n_ema, ratio_m_per_rad=ratio_m_per_rad, weights_div=w_div)
        self.state = FF_STATE.zeros(n_c)
        codes = np.array([GRNN_INPUTS.index(i.name) for i in settings.inputs], np.int64)
        net_arrays = GrnnNet(input_codes=codes, ranges=net.ranges, exponents=net.exponents, grid=net.grid,
                             inv_2sigma2=np.array([net.inv_2sigma2]), scratch=net.scratch, q=np.zeros(len(codes)))
        # observer state x̂ (column 0 of M), the filtered activations' states (columns 1..N) and the
        # network output's (column N+1, the augmented error's) advance with Φ
        observer = GrnnObserver(Phi=em.Phi, Gamma=em.Gamma, L=em.L, M=np.zeros((n_c, nx, 2 + N)),
                                work=np.zeros((nx, 2 + N)), hist_u=np.zeros((n_c, latency_ticks + 1)), a_now=np.zeros(N),
                                hist_a=np.zeros((latency_ticks + 1, N)),
                                P=initial_gain(settings.learning_rate_per_s * em.period_s, n_c, N), Pz=np.zeros(N))
        self.weights_time_s, self.weights_m = np.zeros(n_w), np.zeros((n_w, n_c, N))
        self.weights_log = WEIGHTS_LOG.zeros()
        self.data = GrnnData(params=self.params, state=self.state, net=net_arrays, observer=observer, theta=theta,
                             theta0=theta.copy(), S=S, T=np.eye(n_c) if T is None else T, scratch=np.zeros(n_c),
                             weights_time_s=self.weights_time_s,
                             weights_m=self.weights_m, weights_log=self.weights_log)

    @classmethod
    def from_settings(cls, ctx, settings: GrnnSettings) -> "GrnnFeedforward":
        net = build_network(settings)
        em = cached_error_model(ctx.rig, settings.observer_disturbance_m)
        return cls(net, em, settings, ctx.latency_ticks, ctx.S, ctx.rig.ema.drivetrain.ratio_m_per_rad,
                   ctx.rig.rates.rig_rate_Hz, ctx.n_rig_ticks, ctx.handover.get(cls.name), ctx.T)

    estimate_m = property(lambda self: float(self.state[0].estimate_m))  # NN at the current operating point
    error_N = property(lambda self: float(self.state[0].error_N))  # observer output error e

    def static_correction(self, inputs, ema_inputs) -> np.ndarray:
        """−NN(F, x, ...) of every coordinate at these inputs (its correct kernel on scratch arrays: what it
        writes, the estimate and the activations, it writes again at the first tick)."""
        u = np.zeros(self.theta.shape[0])
        # executed as Python (once a run): compiled on its own it would add seconds to a first run's compile
        getattr(grnn_correct, "py_func", grnn_correct)(self.data, inputs, ema_inputs, u, np.zeros(ema_inputs.shape[0]))
        return u

    @classmethod
    def summary(cls, metrics: dict) -> list[str]:
        if "identification_error_relative" not in metrics:
            return []
        return [f"GRNN identification error {metrics['identification_error_rms_m'] * 1e6:.2f} µm "
                f"({metrics['identification_error_relative'] * 100:.1f} %)"]

    @classmethod
    def memory_estimate_bytes(cls, settings, scenario, n_ema):
        # the weight trajectory, and the result's copy of it
        n_w = scenario.duration_s * settings.weights_log_rate_Hz + 1
        n = settings.centres_per_input ** len(settings.inputs)
        return {"GRNN weights": 2.0 * n_w * (n_ema - 1) * n * 8,
                "GRNN least-squares gain": (n_ema - 1) * n * n * 8.0 if settings.learning_gain == "least_squares" else 0.0}

    def series_samples(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        if name != "grnn/weights_m":
            raise KeyError(name)
        n = int(self.weights_log[0].n)
        return self.weights_time_s[:n], self.weights_m[:n].reshape(n, -1)

    def arrays(self) -> dict[str, np.ndarray]:
        t, w = self.series_samples("grnn/weights_m")
        return {"grnn/weights_time_s": t.copy(), "grnn/weights_m": w.copy(), "grnn/final_weights_m": self.theta.copy()}

    def handover(self) -> np.ndarray:
        """Θ of every coordinate as the run ended: the next stage's network starts from it."""
        return self.theta.copy()

    def save(self, folder: Path) -> list[Path]:
        """``grnn_weights.json``: coordinate 1's network (``controllers.grnn.initial_weights`` of a later run)."""
        path = Path(folder) / "grnn_weights.json"
        self.net.save(path)
        return [path]

    def mismatch_map(self) -> MismatchMap:
        """The network's output over (stroke, force), the other inputs at 0: the identified mismatch."""
        net = self.net
        ranges = {i.name: i.range for i in net.inputs}

        def evaluate(theta, stroke_m, force_N):
            pts = np.zeros(np.shape(stroke_m) + (len(net.inputs),))
            for k, inp in enumerate(net.inputs):
                pts[..., k] = {"force": force_N, "stroke": stroke_m}.get(inp.name, 0.0)
            return net.output(pts, theta)

        return MismatchMap(series="grnn/weights_m", n_parameters=net.n_neurons, evaluate=evaluate,
                           force_range_N=ranges.get("force", 12000.0), stroke_range_m=ranges.get("stroke", 0.05))

    def analyse(self, result) -> tuple[dict, dict]:
        from rigsim.controllers.analysis.learning import learning_metrics  # MuJoCo, numba, scipy: loaded only where needed

        return learning_metrics(result), {}

    def figures(self, result, data, folder):
        from rigsim.controllers.analysis.learning import write_figures  # MuJoCo, numba, scipy: loaded only where needed

        return write_figures(result, folder)

    @classmethod
    def stage_figures(cls, results, folder):
        """Fig. 15 over the stages: the identified mismatch of every stage with a GRNN."""
        from rigsim.controllers.analysis.learning import stages_figure  # MuJoCo, numba, scipy: loaded only where needed

        out = stages_figure(results, folder / "stages_identified.png")
        return [out] if out else []


def initial_gain(eta_T: float, n_coordinates: int, n_neurons: int) -> np.ndarray:
    """P₀ = η·T·I of every coordinate: the least-squares law's first step is the normalised step η·T."""
    return np.repeat(eta_T * np.eye(n_neurons)[None], n_coordinates, axis=0)


def cached_error_model(rig: RigParameters, disturbance_m: float) -> ErrorModel:
    """The error model, from memory, from its record on disk (:mod:`.design_cache`: a run then does not
    import python-control, seconds of imports) or computed."""
    return _error_model_cached(rig.model_dump_json(), float(disturbance_m))


_ERROR_MODEL_ARRAYS = ("Phi", "Gamma", "L", "C")


def error_model_inputs(rig_json: str, disturbance_m: float) -> tuple[str, str]:
    """What the error model's record (kind ``grnn-error-model``) is keyed by."""
    return rig_json, repr(float(disturbance_m))


@lru_cache(maxsize=32)
def _error_model_cached(rig_json: str, disturbance_m: float) -> ErrorModel:
    def compute() -> dict:
        em = error_model(RigParameters.model_validate(json.loads(rig_json)), disturbance_m)
        return {k: (v.tolist() if k in _ERROR_MODEL_ARRAYS else v) for k, v in asdict(em).items()}

    rec = record("grnn-error-model", error_model_inputs(rig_json, disturbance_m), compute)
    return ErrorModel(**{k: (np.asarray(v, dtype=float) if k in _ERROR_MODEL_ARRAYS else v) for k, v in rec.items()})


def build_network(settings: GrnnSettings, initial_weights_m: np.ndarray | None = None) -> Grnn:
    """The network of the scenario; weights from ``initial_weights_m``, else the scenario's file, else zero."""
    inputs = [GrnnInput(i.name, i.range, i.centre_exponent) for i in settings.inputs]
    net = Grnn(inputs, settings.centres_per_input, settings.width)
    if initial_weights_m is not None:
        theta = np.asarray(initial_weights_m, float)
        if theta.shape != net.theta.shape:
            raise ScenarioError(f"controllers.grnn: initial weights have {theta.size} values, the network "
                                f"{net.n_neurons} neurons")
        net.theta = theta.copy()
    elif settings.initial_weights:
        try:
            loaded = Grnn.load(settings.initial_weights)
        except (OSError, ValueError, KeyError) as exc:
            raise ScenarioError(f"controllers.grnn.initial_weights: {settings.initial_weights}: {exc}") from None
        if not loaded.compatible(net):
            raise ScenarioError(f"controllers.grnn.initial_weights: {settings.initial_weights} was trained for a "
                                "different network (inputs, ranges, centres or width differ)")
        net.theta = loaded.theta.copy()
    return net
