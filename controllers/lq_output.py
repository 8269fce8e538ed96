"""Optimal static output feedback: the LQ output regulator of Eq. 12-14 (Levine-Athans conditions).

For dx/dt = A x + B u, y = C x, u = -K y, minimise J = E[∫ xᵀQx + uᵀRu dt] over initial states
with covariance X. At an optimum the three coupled conditions of Eq. 14 hold:

    (A - BKC)ᵀ P + P (A - BKC) + Cᵀ Kᵀ R K C + Q = 0          (cost Lyapunov equation)
    (A - BKC) L + L (A - BKC)ᵀ + X = 0                         (state-covariance Lyapunov equation)
    K = R⁻¹ Bᵀ P L Cᵀ (C L Cᵀ)⁻¹                               (stationarity)

and J = trace(P X). The paper writes X = I; here X is an argument (the rig design passes the squares
of the states' characteristic magnitudes, i.e. X = I in scaled coordinates).

Method: from a stabilising K, solve both Lyapunov equations and take K̄ = R⁻¹BᵀPLCᵀ(CLCᵀ)⁻¹.
Since ∂J/∂K = 2R(K - K̄)CLCᵀ, the Moerder-Calise direction ΔK = K̄ - K is a descent direction
(⟨∂J/∂K, ΔK⟩ = -2 tr(ΔKᵀRΔK·CLCᵀ) < 0). It converges only linearly, so it is the first step of a
BFGS iteration whose initial inverse Hessian reproduces it; a backtracking (Armijo) step keeps
A - BKC Hurwitz and J decreasing. With C = I the first step (α = 1) is Kleinman's Newton step for
the Riccati equation. Converged when the stationarity residuals |K - K̄|/|K| < tol. The problem is solved in scaled coordinates (states, inputs and outputs divided by their
characteristic magnitudes) so that newtons, metres and amperes in one matrix do not ruin the
conditioning of the Lyapunov solves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_continuous_lyapunov
from scipy.optimize import minimize

from rigsim.errors import RigsimError


class DesignError(RigsimError):
    """The output-feedback design failed (no stabilising gain, or the iteration stalled)."""

    exit_code = 2


@dataclass(frozen=True)
class OutputRegulatorResult:
    K: np.ndarray            # gain, u = -K y (physical units)
    P: np.ndarray            # cost matrix (physical coordinates)
    L: np.ndarray            # state covariance integral (physical coordinates)
    cost: float              # J = trace(P X)
    residuals: tuple[float, float, float]  # relative residuals of the three conditions of Eq. 14
    iterations: int
    closed_loop_poles: np.ndarray


def _spectral_abscissa(M: np.ndarray) -> float:
    return float(np.max(np.linalg.eigvals(M).real))


def _evaluate(A, B, C, Q, R, X, K):
    """P, L, J and the stationarity gain K̄ at a stabilising K (scaled coordinates)."""
    Ac = A - B @ K @ C
    P = solve_continuous_lyapunov(Ac.T, -(C.T @ K.T @ R @ K @ C + Q))
    L = solve_continuous_lyapunov(Ac, -X)
    CLC = C @ L @ C.T
    Kbar = np.linalg.solve(R, B.T @ P @ L @ C.T) @ np.linalg.inv(CLC)
    return P, L, float(np.trace(P @ X)), Kbar


def residuals(A, B, C, Q, R, X, K, P, L) -> tuple[float, float, float]:
    """Relative residuals of the three conditions of Eq. 14 (each normalised by its largest term)."""
    Ac = A - B @ K @ C
    W = C.T @ K.T @ R @ K @ C + Q
    r1 = Ac.T @ P + P @ Ac + W
    r2 = Ac @ L + L @ Ac.T + X
    Kbar = np.linalg.solve(R, B.T @ P @ L @ C.T) @ np.linalg.inv(C @ L @ C.T)
    n1 = max(np.linalg.norm(Ac.T @ P), np.linalg.norm(W), 1e-300)
    n2 = max(np.linalg.norm(Ac @ L), np.linalg.norm(X), 1e-300)
    return (float(np.linalg.norm(r1) / n1), float(np.linalg.norm(r2) / n2),
            float(np.linalg.norm(K - Kbar) / max(np.linalg.norm(K), 1e-300)))


def stabilising_gain(A, B, C, K0: np.ndarray | None = None) -> np.ndarray:
    """A K with A - BKC Hurwitz: K0 if it already is, else a minimiser of the spectral abscissa."""
    p, m = C.shape[0], B.shape[1]
    K0 = np.zeros((m, p)) if K0 is None else np.asarray(K0, float)
    if _spectral_abscissa(A - B @ K0 @ C) < 0:
        return K0
    # Nelder-Mead on the spectral abscissa (non-smooth, low dimensional: m*p gains)
    def f(k):
        return _spectral_abscissa(A - B @ k.reshape(m, p) @ C)

    best = K0.ravel()
    for scale in (1.0, 10.0, 0.1):
        res = minimize(f, best + scale * (np.abs(best) + 1.0) * 0.1, method="Nelder-Mead",
                       options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 4000})
        if res.fun < 0:
            return res.x.reshape(m, p)
        if res.fun < f(best):
            best = res.x
    raise DesignError("LQ output regulator: no stabilising output-feedback gain found "
                      f"(best spectral abscissa {f(best):.3g} 1/s >= 0)")


def solve(A, B, C, Q, R, X=None, K0=None, *, state_scale=None, input_scale=None, output_scale=None,
          tol: float = 1e-9, max_iter: int = 500) -> OutputRegulatorResult:
    """Solve Eq. 14 for u = -K y. ``*_scale``: characteristic magnitudes (default 1) used for conditioning.

    ``K0``: a starting gain (physical units); when it does not stabilise, one is searched for.
    Raises :class:`DesignError` when no stabilising gain exists or the iteration stalls.
    """
    A, B, C = (np.atleast_2d(np.asarray(M, float)) for M in (A, B, C))
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    Q = np.asarray(Q, float)
    R = np.atleast_2d(np.asarray(R, float))
    X = np.eye(n) if X is None else np.asarray(X, float)
    Sx = np.diag(np.ones(n) if state_scale is None else np.asarray(state_scale, float))
    Su = np.diag(np.ones(m) if input_scale is None else np.asarray(input_scale, float))
    Sy = np.diag(np.ones(p) if output_scale is None else np.asarray(output_scale, float))
    Sx_inv, Sy_inv = np.linalg.inv(Sx), np.linalg.inv(Sy)
    # x = Sx z, u = Su v, y = Sy w  ->  K_z = Su⁻¹ K Sy
    Az, Bz, Cz = Sx_inv @ A @ Sx, Sx_inv @ B @ Su, Sy_inv @ C @ Sx
    Qz, Rz, Xz = Sx @ Q @ Sx, Su @ R @ Su, Sx_inv @ X @ Sx_inv
    to_z = lambda K: np.linalg.solve(Su, K) @ Sy  # noqa: E731
    to_phys = lambda Kz: Su @ Kz @ Sy_inv  # noqa: E731

    Kz = stabilising_gain(Az, Bz, Cz, None if K0 is None else to_z(np.atleast_2d(K0)))
    P, L, J, Kbar = _evaluate(Az, Bz, Cz, Qz, Rz, Xz, Kz)
    # quasi-Newton on vec(K): the first direction is Moerder-Calise's ΔK = K̄ - K (H0 below), later
    # ones BFGS-corrected; every direction is a descent direction (H stays positive definite).
    grad = lambda K, Kb, L: 2.0 * Rz @ (K - Kb) @ (Cz @ L @ Cz.T)  # noqa: E731  ∂J/∂K
    H = 0.5 * np.kron(np.linalg.inv(Rz), np.linalg.inv(Cz @ L @ Cz.T))
    g = grad(Kz, Kbar, L).ravel()
    it = 0
    for it in range(1, max_iter + 1):
        if np.linalg.norm(Kbar - Kz) <= tol * max(np.linalg.norm(Kz), 1e-300):
            break
        d = -(H @ g)
        slope = float(g @ d)
        alpha = 1.0
        while True:
            Kt = Kz + alpha * d.reshape(m, p)
            if _spectral_abscissa(Az - Bz @ Kt @ Cz) < 0:
                Pt, Lt, Jt, Kbart = _evaluate(Az, Bz, Cz, Qz, Rz, Xz, Kt)
                if Jt <= J + 1e-4 * alpha * slope:
                    break
                # Close to the optimum the cost decrease (second order in the step) drowns in the
                # rounding of J (~1e-10 relative); the directional derivative is first order and
                # still resolves: accept a step that does not overshoot the 1-D minimum.
                if Jt <= J * (1.0 + 1e-9) and abs(float(grad(Kt, Kbart, Lt).ravel() @ d)) <= 0.5 * abs(slope):
                    break
            alpha *= 0.5
            if alpha < 1e-14:
                res = residuals(Az, Bz, Cz, Qz, Rz, Xz, Kz, P, L)
                raise DesignError(f"LQ output regulator: the iteration stalled at step {it} (no step along the "
                                  f"descent direction lowers the cost J = {J:.6g}); residuals of Eq. 14: "
                                  f"{res[0]:.2e}, {res[1]:.2e}, {res[2]:.2e}")
        gt = grad(Kt, Kbart, Lt).ravel()
        s_, y_ = (Kt - Kz).ravel(), gt - g
        sy = float(s_ @ y_)
        if sy > 1e-300:  # curvature condition: keep H positive definite
            rho = 1.0 / sy
            V = np.eye(len(s_)) - rho * np.outer(s_, y_)
            H = V @ H @ V.T + rho * np.outer(s_, s_)
        Kz, P, L, J, Kbar, g = Kt, Pt, Lt, Jt, Kbart, gt
    else:
        res = residuals(Az, Bz, Cz, Qz, Rz, Xz, Kz, P, L)
        raise DesignError(f"LQ output regulator: not converged after {max_iter} iterations; relative residuals "
                          f"of Eq. 14: {res[0]:.2e}, {res[1]:.2e}, {res[2]:.2e} (tolerance {tol:.1e})")
    res = residuals(Az, Bz, Cz, Qz, Rz, Xz, Kz, P, L)
    K = to_phys(Kz)
    P_phys = Sx_inv @ P @ Sx_inv
    L_phys = Sx @ L @ Sx
    poles = np.linalg.eigvals(A - B @ K @ C)
    return OutputRegulatorResult(K=K, P=P_phys, L=L_phys, cost=float(np.trace(P_phys @ X)), residuals=res,
                                 iterations=it, closed_loop_poles=poles[np.argsort(poles.real)])


def cost(A, B, C, Q, R, X, K) -> float:
    """J(K) = trace(P X), +inf when A - BKC is not Hurwitz (for checks of optimality)."""
    A, B, C = (np.atleast_2d(np.asarray(M, float)) for M in (A, B, C))
    K = np.atleast_2d(K)
    R = np.atleast_2d(R)
    Ac = A - B @ K @ C
    if _spectral_abscissa(Ac) >= 0:
        return float("inf")
    P = solve_continuous_lyapunov(Ac.T, -(C.T @ K.T @ R @ K @ C + Q))
    return float(np.trace(P @ X))
