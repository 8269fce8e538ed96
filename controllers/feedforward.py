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
from scipy.linalg import expm, solve_discrete_are

from rigsim.linear import difference_model
from rigsim.params import RigParameters

from rigsim.errors import ScenarioError
from rigsim.scenario import GrnnSettings

from .feedback import characteristic_scales
from .grnn import Grnn, GrnnInput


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


class GrnnFeedforward:
    """Runtime feedforward: :meth:`correction` (Δx*_GRNN for the current operating point) and
    :meth:`learn` (one observer + gradient step with the tick's measurement and applied input)."""

    def __init__(self, net: Grnn, em: ErrorModel, learning_rate_per_s: float, weight_limit_m: float,
                 latency_ticks: int, learning: bool = True, leakage_per_s: float = 0.0):
        self.net = net
        self.em = em
        self.eta_T = learning_rate_per_s * em.period_s
        self.limit = weight_limit_m
        self.learning = learning
        self.leak_T = leakage_per_s * em.period_s
        self.theta0 = net.theta.copy()
        n = len(em.Gamma)
        # observer state x̂ (column 0) and the filtered activations' states (columns 1..N) advance
        # with the same Φ: one matrix product per tick
        self.M = np.zeros((n, 1 + net.n_neurons))
        self._drive = np.zeros(1 + net.n_neurons)
        self._M_alt = np.zeros_like(self.M)
        self._outer = np.zeros_like(self.M)
        self._Phi, self._Gamma, self._L = em.Phi, em.Gamma, em.L
        self._Gamma_col = em.Gamma[:, None]
        self.lat = latency_ticks
        self.hist_u = [0.0] * (latency_ticks + 1)
        self.hist_a = [np.zeros(net.n_neurons)] * (latency_ticks + 1)
        self.idx = 0
        self.eps = (1e-3 * em.static_gain_N_per_m) ** 2
        self.a_now = np.zeros(net.n_neurons)
        self.estimate_m = 0.0          # NN at the current operating point (the identified mismatch)
        self.error_N = 0.0             # observer output error e

    def correction(self, q) -> float:
        """Δx*_GRNN [m] = -NN(q); q are the physical inputs (force [N], stroke [m], ...)."""
        self.a_now = a = self.net.activations_one(q)
        self.estimate_m = float(self.net.theta @ a)
        return -self.estimate_m

    def learn(self, y_meas_N: float, u_applied_m: float) -> None:
        """Advance the observer with this tick's measurement and record this tick's applied input."""
        em, th, M = self.em, self.net.theta, self.M
        # the inputs that produced what the load cells show now: d ticks ago
        self.hist_u[self.idx] = u_applied_m
        self.hist_a[self.idx] = self.a_now
        self.idx = (self.idx + 1) % (self.lat + 1)
        u_d = self.hist_u[self.idx]
        a_d = self.hist_a[self.idx]
        e = y_meas_N - float(M[-1, 0])  # C selects the load-cell filter state
        self.error_N = e
        if self.learning:
            if em.spr:
                th += (self.eta_T * e / em.static_gain_N_per_m) * a_d
            else:
                zeta = M[-1, 1:]
                th += zeta * (self.eta_T * e / (self.eps + zeta @ zeta))
            if self.leak_T:
                th -= self.leak_T * (th - self.theta0)
            np.minimum(th, self.limit, out=th)  # projection onto the bounds
            np.maximum(th, -self.limit, out=th)
        # M <- Φ M + Γ [u_d + Θᵀâ_d, â_dᵀ] + L y e_0ᵀ, in preallocated buffers (double-buffered)
        drive = self._drive
        drive[0] = u_d + th @ a_d
        drive[1:] = a_d
        nxt = self._M_alt
        np.dot(self._Phi, M, out=nxt)
        np.multiply(self._Gamma_col, drive, out=self._outer)
        nxt += self._outer
        nxt[:, 0] += self._L * y_meas_N
        self._M_alt = M
        self.M = nxt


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
