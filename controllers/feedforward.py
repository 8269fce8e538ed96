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
H(z) = C (zI - Φ + L C)⁻¹ Γ, the discrete form of Eq. 15. Learning (gradient descent on e²/2):

- H strictly positive real: Θ += η·T·e·Â / H(1) (the law of Fig. 7 as drawn);
- otherwise (the rig's H has relative degree > 1, so it is not SPR): the filtered-activation form,
  ζ = H·Â (each activation through H), Θ += η·T·e·ζ / (ε + ζᵀζ) (normalised gradient: e ≈ ζᵀ(Θ* - Θ)).

η [1/s] is the rate at which a fully active neuron takes in the error. Weights stay bounded by
projection onto |Θ_i| <= ``weight_limit_m`` and, optionally, leakage toward the initial weights.

Observer gain L: the steady-state discrete Kalman gain (predictor form) for a white input disturbance
of ``observer_disturbance_m`` per rig tick against the load cells' noise, solved in the scaled
coordinates of the feedback design. It makes Φ - L C Schur stable (asymptotically stable estimation
error) for any positive weights, and trades observer speed against noise by a physical ratio.
"""

from __future__ import annotations

import math
import json
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from rigsim.errors import ScenarioError
from rigsim.jit import kernel
from rigsim.pi import clip
from rigsim.params import RigParameters
from rigsim.scenario import GrnnSettings

from .grnn import Grnn, GrnnInput, activations_into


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
    from scipy.linalg import expm, solve_discrete_are

    from rigsim.linear import difference_model

    from .feedback import characteristic_scales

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


# scalar state and parameters of the feedforward (float arrays, so the compiled rig loop carries them)
HIST_INDEX, ESTIMATE, ERROR = range(3)
ETA_T, LIMIT, LEAK_T, EPS, STATIC_GAIN, SPR, LEARNING = range(7)


@kernel
def ff_correction(theta, q, ranges, exponents, grid, inv2s2, scratch, a_now, sc):
    """Δx*_GRNN [m] = -NN(q) for the physical inputs q; keeps Â in ``a_now`` and NN in ``sc[ESTIMATE]``."""
    activations_into(q, ranges, exponents, grid, inv2s2, scratch, a_now)
    est = 0.0
    for i in range(theta.shape[0]):
        est += theta[i] * a_now[i]
    sc[ESTIMATE] = est
    return -est


@kernel
def ff_learn(y_meas_N, u_applied_m, theta, theta0, M, work, Phi, Gamma, L, hist_u, hist_a, a_now, sc, fp):
    """One tick: record the applied input, take the gradient step on the observer error, advance
    the observer and the filtered activations (see the module docstring)."""
    nx, ncol = M.shape
    N = theta.shape[0]
    # the inputs that produced what the load cells show now: d ticks ago
    idx = int(sc[HIST_INDEX])
    hist_u[idx] = u_applied_m
    hist_a[idx, :] = a_now
    idx = (idx + 1) % hist_u.shape[0]
    sc[HIST_INDEX] = idx
    u_d = hist_u[idx]
    e = y_meas_N - M[nx - 1, 0]  # C selects the load-cell filter state
    sc[ERROR] = e
    if fp[LEARNING] != 0.0:
        if fp[SPR] != 0.0:
            g = fp[ETA_T] * e / fp[STATIC_GAIN]
            for i in range(N):
                theta[i] += g * hist_a[idx, i]
        else:  # filtered activations ζ = H·Â: the observer-matrix row of the load-cell state
            zz = 0.0
            for i in range(N):
                zz += M[nx - 1, 1 + i] * M[nx - 1, 1 + i]
            g = fp[ETA_T] * e / (fp[EPS] + zz)
            for i in range(N):
                theta[i] += M[nx - 1, 1 + i] * g
        lim, leak = fp[LIMIT], fp[LEAK_T]
        for i in range(N):
            if leak != 0.0:
                theta[i] -= leak * (theta[i] - theta0[i])
            theta[i] = clip(theta[i], lim)  # projection onto the bounds
    # M <- Φ M + Γ [u_d + Θᵀâ_d, â_dᵀ] + L y e_0ᵀ
    nn = u_d
    for i in range(N):
        nn += theta[i] * hist_a[idx, i]
    for r in range(nx):
        for j in range(ncol):
            acc = 0.0
            for c in range(nx):
                acc += Phi[r, c] * M[c, j]
            work[r, j] = acc + Gamma[r] * (nn if j == 0 else hist_a[idx, j - 1])
        work[r, 0] += L[r] * y_meas_N
    M[:, :] = work


class GrnnFeedforward:
    """Runtime feedforward: :meth:`correction` (Δx*_GRNN for the current operating point) and
    :meth:`learn` (one observer + gradient step with the tick's measurement and applied input).

    A Python face on :func:`ff_correction` and :func:`ff_learn`; the compiled rig loop calls them on
    the same arrays (:meth:`correction_arrays`, :meth:`learn_arrays`). The network's weights ``net.theta`` are learnt in place."""

    def __init__(self, net: Grnn, em: ErrorModel, learning_rate_per_s: float, weight_limit_m: float,
                 latency_ticks: int, learning: bool = True, leakage_per_s: float = 0.0):
        self.net = net
        self.em = em
        n, N = len(em.Gamma), net.n_neurons
        self.theta0 = net.theta.copy()
        # observer state x̂ (column 0) and the filtered activations' states (columns 1..N) advance
        # with the same Φ
        self.M = np.zeros((n, 1 + N))
        self._work = np.zeros_like(self.M)
        self.hist_u = np.zeros(latency_ticks + 1)
        self.hist_a = np.zeros((latency_ticks + 1, N))
        self.a_now = np.zeros(N)
        self.sc = np.zeros(3)
        self.fp = np.array([learning_rate_per_s * em.period_s, weight_limit_m, leakage_per_s * em.period_s,
                            (1e-3 * em.static_gain_N_per_m) ** 2, em.static_gain_N_per_m, float(em.spr),
                            float(learning)])
        self._q = np.zeros(len(net.inputs))

    estimate_m = property(lambda self: float(self.sc[ESTIMATE]))  # NN at the current operating point
    error_N = property(lambda self: float(self.sc[ERROR]))  # observer output error e

    def correction(self, q) -> float:
        """Δx*_GRNN [m] = -NN(q); q are the physical inputs (force [N], stroke [m], ...)."""
        self._q[:] = q
        return ff_correction(self.net.theta, self._q, *self.correction_arrays())

    def learn(self, y_meas_N: float, u_applied_m: float) -> None:
        """Advance the observer with this tick's measurement and record this tick's applied input."""
        ff_learn(y_meas_N, u_applied_m, *self.learn_arrays())

    def learn_arrays(self) -> tuple:
        """The arrays :func:`ff_learn` takes after (y, u), in order."""
        em = self.em
        return (self.net.theta, self.theta0, self.M, self._work, em.Phi, em.Gamma, em.L, self.hist_u,
                self.hist_a, self.a_now, self.sc, self.fp)

    def correction_arrays(self) -> tuple:
        """The network arrays :func:`ff_correction` takes after theta and q, in order."""
        net = self.net
        return (net.ranges, net.exponents, net.grid, net.inv_2sigma2, net.scratch, self.a_now, self.sc)

    @staticmethod
    def placeholder_arrays() -> tuple[tuple, tuple]:
        """Arrays of the same kinds as (:meth:`correction_arrays`, :meth:`learn_arrays`), for a rig
        loop without the feedforward (one compiled loop serves both)."""
        v, m = np.zeros(1), np.zeros((1, 1))
        return (v, v, v, 0.0, m, v, np.zeros(3)), (v, v, m, m, m, v, v, v, m, v, np.zeros(3), np.zeros(7))


def cached_error_model(rig: RigParameters, disturbance_m: float) -> ErrorModel:
    return _error_model_cached(rig.model_dump_json(), disturbance_m)


@lru_cache(maxsize=32)
def _error_model_cached(rig_json: str, disturbance_m: float) -> ErrorModel:
    return error_model(RigParameters.model_validate(json.loads(rig_json)), disturbance_m)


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
