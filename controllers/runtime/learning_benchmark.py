"""A synthetic identification benchmark for the GRNN learning law, with the project's own network and kernel.

A known static mismatch surface m(F, x) [m] (a backlash-like step in force, a slope in stroke, an
offset) is seen through a first-order lag H(s) = k / (1 + s·τ) (k [N/m]: a load-path stiffness, τ: the
lag, 20 ms by default), as the rig's force fight sees a position mismatch. The operating point (F, x)
sweeps the network's input ranges on a Lissajous path. Every tick (2 kHz), exactly as in the rig loop:
the network's correction u = -ΘᵀÂ is applied, the measurement y = H·(u + m) (+ noise) comes back, and
:func:`rigsim.controllers.runtime.feedforward.ff_learn` takes its observer and gradient step (observer: the
exact ZOH model of H, gain L = 0 by default: the error transfer function is then the lag itself, the
hardest case for a law that ignores it).

What it gives (:func:`run_benchmark`): the identification error of the network against m at the
visited points over time, against the least-squares floor (the best any weights of this network
reach on the same points), and |Θ| over time.
"""

from __future__ import annotations

import math
from collections import namedtuple
from dataclasses import dataclass

import numpy as np

from rigsim.base.jit import kernel
from rigsim.controllers.runtime.feedforward import FF_PARAMETERS, FF_STATE, LearnArrays, ff_learn
from rigsim.controllers.runtime.grnn import Grnn, GrnnInput, activations_into

FORCE_RANGE_N, STROKE_RANGE_M = 12000.0, 0.05  # the default network's ranges


def true_mismatch_m(force_N, stroke_m):
    """The benchmark's mismatch surface [m]: 20 µm offset, a 40 µm backlash-like step across F = 0
    (width 600 N), 1e-3 m/m of stroke."""
    return 20e-6 + 20e-6 * np.tanh(np.asarray(force_N) / 600.0) + 1e-3 * np.asarray(stroke_m)


@dataclass(frozen=True)
class BenchmarkResult:
    time_s: np.ndarray             # at the report points
    error_rms_m: np.ndarray        # RMS of Θᵀ Â - m over the last second's visited points, at each report point
    theta_max_abs_m: np.ndarray    # max |Θ_i| at each report point
    floor_rms_m: float             # least-squares floor on the same points
    final_ratio: float             # final error / floor
    finite: bool

    @property
    def bounded(self) -> bool:
        return self.finite and bool(np.all(np.isfinite(self.theta_max_abs_m)))


# the benchmark loop's arguments, by name: the operating path and the true mismatch along it, the lag
# H(s) as its ZOH pole and gain, the learning law's arrays (as the rig loop's feedforward has them), the
# network, and where the activations and Θ's snapshots go
BenchmarkPath = namedtuple("BenchmarkPath", "F x m noise")
BenchmarkLag = namedtuple("BenchmarkLag", "a gamma")
BenchmarkLearner = namedtuple("BenchmarkLearner", "theta theta0 M work Phi Gamma L hist_u hist_a a_now P Pz state params")
BenchmarkNet = namedtuple("BenchmarkNet", "q ranges exponents grid inv_2sigma2 scratch")
BenchmarkOut = namedtuple("BenchmarkOut", "activations every snapshots")


@kernel
def _run_ticks(path, lag, learner, net, out):
    """Every tick of the benchmark (see the module docstring); Θ into ``out.snapshots`` every
    ``out.every`` ticks. Returns the ticks run (fewer when |Θ| passed a metre: diverged). The arguments
    are the named tuples :data:`BenchmarkPath`, :data:`BenchmarkLag`, :data:`BenchmarkLearner`,
    :data:`BenchmarkNet`, :data:`BenchmarkOut`."""
    F, x, m, noise = path.F, path.x, path.m, path.noise
    a, gamma = lag.a, lag.gamma
    theta, theta0, M, work, Phi, Gam, Lv = (learner.theta, learner.theta0, learner.M, learner.work, learner.Phi,
                                            learner.Gamma, learner.L)
    hist_u, hist_a, a_now, st, p = learner.hist_u, learner.hist_a, learner.a_now, learner.state, learner.params
    arrays = LearnArrays(theta=theta, theta0=theta0, M=M, work=work, Phi=Phi, Gamma=Gam, L=Lv, hist_u=hist_u,
                         hist_a=hist_a, a_now=a_now, P=learner.P, Pz=learner.Pz)
    q, ranges, exponents, grid, inv2s2, scratch = net.q, net.ranges, net.exponents, net.grid, net.inv_2sigma2, net.scratch
    A, every, snapshots = out.activations, out.every, out.snapshots
    plant = 0.0
    for k in range(F.shape[0]):
        q[0], q[1] = F[k], x[k]
        activations_into(q, ranges, exponents, grid, inv2s2, scratch, a_now)
        A[k, :] = a_now
        est = 0.0
        for i in range(theta.shape[0]):
            est += theta[i] * a_now[i]
        u = -est
        ff_learn(plant + noise[k], u, arrays, st, p)
        plant = a * plant + gamma * (u + m[k])
        if (k + 1) % every == 0:
            snapshots[(k + 1) // every - 1, :] = theta
            big = 0.0
            for i in range(theta.shape[0]):
                big = max(big, abs(theta[i]))
            if not big < 1.0:
                return k + 1
    return F.shape[0]


def run_benchmark(learning_rate_per_s: float, law: str = "augmented", *, duration_s: float = 10.0,
                  lag_s: float = 0.02, stiffness_N_per_m: float = 5e7, rate_Hz: float = 2000.0,
                  noise_N: float = 0.0, weight_limit_m: float | None = 5e-4, seed: int = 0,
                  report_every_s: float = 0.5, observer_gain: float = 0.0,
                  gain: str = "least_squares") -> BenchmarkResult:
    """One run of the benchmark (``weight_limit_m=None``: no projection; ``gain``: ``learning_gain``)."""
    rng = np.random.default_rng(seed)
    net = Grnn([GrnnInput("force", FORCE_RANGE_N, 2.0), GrnnInput("stroke", STROKE_RANGE_M)], 7, 0.6)
    N, T = net.n_neurons, 1.0 / rate_Hz
    a = math.exp(-T / lag_s)
    gamma = stiffness_N_per_m * (1.0 - a)
    L = observer_gain  # 0: the error transfer function is the lag itself
    p = FF_PARAMETERS.pack(eta_T=learning_rate_per_s * T, limit_m=weight_limit_m or 1e300, leak_T=0.0,
                           eps=(1e-3 * stiffness_N_per_m) ** 2, static_gain_N_per_m=stiffness_N_per_m,
                           augmented=int(law == "augmented"),
                           least_squares=int(gain == "least_squares"), learning=1, inv_n_ema=1.0, ratio_m_per_rad=1.0,
                           weights_div=1)[0]
    n = int(round(duration_s * rate_Hz))
    t = np.arange(n) * T
    F = 0.8 * FORCE_RANGE_N * np.sin(2 * math.pi * 0.37 * t)
    x = 0.8 * STROKE_RANGE_M * np.sin(2 * math.pi * 0.13 * t + 0.5)
    m = true_mismatch_m(F, x)
    every = int(round(report_every_s * rate_Hz))
    A, snaps = np.zeros((n, N)), np.zeros((n // every, N))
    theta = np.zeros(N)
    done = _run_ticks(
        BenchmarkPath(F=F, x=x, m=m, noise=noise_N * rng.standard_normal(n)), BenchmarkLag(a=a, gamma=gamma),
        BenchmarkLearner(theta=theta, theta0=np.zeros(N), M=np.zeros((1, N + 2)), work=np.zeros((1, N + 2)),
                         Phi=np.array([[a - L]]), Gamma=np.array([gamma]), L=np.array([L]), hist_u=np.zeros(1),
                         hist_a=np.zeros((1, N)), a_now=np.zeros(N),
                         P=learning_rate_per_s * T * np.eye(N), Pz=np.zeros(N), state=FF_STATE.zeros(1)[0], params=p),
        BenchmarkNet(q=np.zeros(2), ranges=net.ranges, exponents=net.exponents, grid=net.grid,
                     inv_2sigma2=net.inv_2sigma2, scratch=np.zeros((2, 7))),
        BenchmarkOut(activations=A, every=every, snapshots=snaps))
    n_rep = done // every
    window = int(rate_Hz)  # the last second's points, with the weights of the report point
    errors = np.array([np.sqrt(np.mean((A[max(0, (r + 1) * every - window):(r + 1) * every] @ snaps[r]
                                        - m[max(0, (r + 1) * every - window):(r + 1) * every]) ** 2))
                       for r in range(n_rep)])
    floor_theta, *_ = np.linalg.lstsq(A[:done], m[:done], rcond=None)
    w = slice(max(0, done - window), done)
    floor = float(np.sqrt(np.mean((A[w] @ floor_theta - m[w]) ** 2)))
    finite = done == n and bool(np.all(np.isfinite(theta)))
    return BenchmarkResult(t[every - 1:n_rep * every:every], errors, np.max(np.abs(snaps[:n_rep]), axis=1), floor,
                           float(errors[-1] / floor) if n_rep and floor > 0 else math.nan, finite)
