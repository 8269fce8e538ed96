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
conditioning of the Lyapunov solves; the magnitudes not given are computed from the plant
(:func:`default_scales`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_continuous_are, solve_continuous_lyapunov
from scipy.optimize import minimize

from rigsim.base.errors import RigsimError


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
    if not np.all(np.isfinite(M)):
        return float("inf")
    return float(np.max(np.linalg.eigvals(M).real))


def _hurwitz_margin(M: np.ndarray) -> float:
    """How far left of the imaginary axis the closed loop must sit to count as stable [1/s]: a relative
    margin (1e-9 of the matrix's size), so that a pole at -1e-14 1/s — stable only in exact arithmetic,
    with a Lyapunov solution of size 1e14 — is not called stable."""
    return 1e-9 * max(float(np.linalg.norm(M, 2)) if np.all(np.isfinite(M)) else 0.0, 1e-300)


def is_stable(M: np.ndarray) -> bool:
    """A - BKC Hurwitz, with the margin of :func:`_hurwitz_margin`."""
    return _spectral_abscissa(M) < -_hurwitz_margin(M)


def _evaluate(A, B, C, Q, R, X, K):
    """P, L, J and the stationarity gain K̄ at a stabilising K (scaled coordinates); J = inf when a
    Lyapunov solve fails or gives a non-finite result (the caller takes that as a failed step)."""
    Ac = A - B @ K @ C
    try:
        P = solve_continuous_lyapunov(Ac.T, -(C.T @ K.T @ R @ K @ C + Q))
        L = solve_continuous_lyapunov(Ac, -X)
        CLC = C @ L @ C.T
        Kbar = np.linalg.solve(R, B.T @ P @ L @ C.T) @ np.linalg.inv(CLC)
    except (np.linalg.LinAlgError, ValueError):
        return None, None, float("inf"), None
    J = float(np.trace(P @ X))
    if not (np.isfinite(J) and np.all(np.isfinite(Kbar))):
        return None, None, float("inf"), None
    return P, L, J, Kbar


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


def _state_feedback_start(A, B, C, Q, R, X) -> np.ndarray | None:
    """The full-state LQ gain K_x (Riccati; Q made positive definite, a start needs no optimality)
    fitted to output feedback, K = K_x X Cᵀ (C X Cᵀ)⁻¹ (the K for which K C is closest to K_x in the
    X-weighted sense; K_x itself when C = I). None when the Riccati equation has no solution."""
    n = A.shape[0]
    try:
        Qp = Q + 1e-6 * max(float(np.linalg.norm(Q, 2)), 1.0) * np.eye(n)
        Px = solve_continuous_are(A, B, Qp, R)
        Kx = np.linalg.solve(R, B.T @ Px)
        K = Kx @ X @ C.T @ np.linalg.inv(C @ X @ C.T)
    except (np.linalg.LinAlgError, ValueError):
        return None
    return K if np.all(np.isfinite(K)) else None


def stabilising_gain(A, B, C, K0: np.ndarray | None = None, Q=None, R=None, X=None) -> np.ndarray:
    """A K with A - BKC Hurwitz (:func:`is_stable`): ``K0`` if it is one; else the full-state LQ gain
    fitted to the outputs (:func:`_state_feedback_start`; the answer itself when C = I) if it is one;
    else a search that lowers the spectral abscissa plus the margin of :func:`is_stable` until it is below
    -δ and stops there.

    Why stop at -δ: the abscissa of A - BKC has no lower bound in many plants (more gain, faster
    poles), and a search that keeps going returns a gain of 1e7 whose cost is 1e14, from which the
    cost iteration cannot recover. δ = 1 % of the largest |eigenvalue| of A (at least 1e-6 1/s in
    the scaled coordinates the solver works in): stable with a margin, not aggressive."""
    n, p, m = A.shape[0], C.shape[0], B.shape[1]
    Q = np.eye(n) if Q is None else Q
    R = np.eye(m) if R is None else R
    X = np.eye(n) if X is None else X
    candidates = [] if K0 is None else [np.asarray(K0, float)]
    lq = _state_feedback_start(A, B, C, Q, R, X)
    if lq is not None:
        candidates.append(lq)
    for K in candidates:
        if is_stable(A - B @ K @ C):
            return K
    delta = max(0.01 * float(np.max(np.abs(np.linalg.eigvals(A)))), 1e-6)

    def f(k):
        # the abscissa plus is_stable's margin, so that f < 0 is what is_stable accepts (the margin,
        # 1e-9·‖A - BKC‖₂, can exceed δ); floored: a simplex all below -δ has converged
        M = A - B @ k.reshape(m, p) @ C
        return max(_spectral_abscissa(M) + _hurwitz_margin(M), -delta)

    starts = candidates + [np.zeros((m, p))]
    best = min((K.ravel() for K in starts), key=f)
    for scale in (1.0, 10.0, 0.1):
        res = minimize(f, best + scale * (np.abs(best) + 1.0) * 0.1, method="Nelder-Mead",
                       options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 4000})
        if res.fun < f(best):
            best = res.x
        if is_stable(A - B @ best.reshape(m, p) @ C):
            return best.reshape(m, p)
    M = A - B @ best.reshape(m, p) @ C
    raise DesignError("LQ output regulator: no stabilising output-feedback gain found (the gain closest to "
                      f"stable found has spectral abscissa {_spectral_abscissa(M):.3g} 1/s, which had to be "
                      f"below {-_hurwitz_margin(M):.3g} 1/s, the stability margin 1e-9·‖A - BKC‖₂: an unstable "
                      "mode is not reachable from u or not seen in y, or the outputs do not suffice for static "
                      "feedback)")


def _check_problem(A, B, C, Q, R, X) -> None:
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    shapes = {"A": (A.shape, (n, n)), "B": (B.shape, (n, m)), "C": (C.shape, (p, n)), "Q": (Q.shape, (n, n)),
              "R": (R.shape, (m, m)), "X": (X.shape, (n, n))}
    for name, (got, want) in shapes.items():
        if got != want:
            raise DesignError(f"LQ output regulator: {name} is {got[0]} x {got[1] if len(got) > 1 else 1}, "
                              f"expected {want[0]} x {want[1]}")
    for name, M in (("A", A), ("B", B), ("C", C), ("Q", Q), ("R", R), ("X", X)):
        if not np.all(np.isfinite(M)):
            raise DesignError(f"LQ output regulator: {name} has non-finite entries")
    for name, M, strict in (("Q", Q, False), ("R", R, True), ("X", X, True)):
        if not np.allclose(M, M.T, rtol=1e-10, atol=1e-300):
            raise DesignError(f"LQ output regulator: {name} is not symmetric")
        # judged with unit diagonal (D^-½ M D^-½, D = diag M): X = diag(1e-8, 1e8) m² is a fine covariance, and
        # the verdict must not depend on the units the solver's own diagonal scaling removes
        d = np.diag(M)
        w = np.where(d > 0, 1.0 / np.sqrt(np.where(d > 0, d, 1.0)), 1.0)
        N = w[:, None] * (0.5 * (M + M.T)) * w[None, :]
        lo = float(np.min(np.linalg.eigvalsh(N)))
        scale = max(float(np.max(np.abs(N))), 1e-300)
        if lo < -1e-12 * scale or (strict and lo <= 1e-14 * scale):
            raise DesignError(f"LQ output regulator: {name} must be positive {'definite' if strict else 'semi-definite'} "
                              f"(least eigenvalue {lo:.3g} with its diagonal scaled to 1)")
    if np.linalg.matrix_rank(C) < p:
        raise DesignError(f"LQ output regulator: the {p} outputs are linearly dependent (rank of C "
                          f"{np.linalg.matrix_rank(C)})")


def solve(A, B, C, Q, R, X=None, K0=None, *, state_scale=None, input_scale=None, output_scale=None,
          tol: float = 1e-9, max_iter: int = 3000) -> OutputRegulatorResult:
    """Solve Eq. 14 for u = -K y. ``*_scale``: characteristic magnitudes of the states, inputs and outputs
    (physical units), used for conditioning only; those not given are :func:`default_scales`. K, P and L are
    returned in physical units whatever the scaling.

    ``K0``: a starting gain (physical units); when it does not stabilise, one is searched for.
    Raises :class:`DesignError` (and no other exception) when the problem is malformed, no stabilising
    gain exists, or the iteration stalls short of the optimum.

    Converged when the stationarity residual |K̄ - K|/|K| < ``tol``, or when it has stopped improving
    for 20 iterations at a level rounding explains (< 1e-6, with the cost flat to within
    rounding): the Lyapunov solves of an ill-conditioned plant hold the residual there.
    """
    pb = _scaled_problem(A, B, C, Q, R, X, state_scale, input_scale, output_scale)
    Az, Bz, Cz, Qz, Rz, Xz = pb.Az, pb.Bz, pb.Cz, pb.Qz, pb.Rz, pb.Xz
    m, p = Bz.shape[1], Cz.shape[0]
    Kz = stabilising_gain(Az, Bz, Cz, None if K0 is None else pb.to_z(np.atleast_2d(K0)), Qz, Rz, Xz)
    P, L, J, Kbar = _evaluate(Az, Bz, Cz, Qz, Rz, Xz, Kz)
    if not np.isfinite(J):
        raise DesignError("LQ output regulator: the cost of the stabilising start gain cannot be evaluated "
                          "(its closed loop is too close to instability for the Lyapunov solves)")
    # quasi-Newton on vec(K): the first direction is Moerder-Calise's ΔK = K̄ - K (H0 below), later
    # ones BFGS-corrected; every direction is a descent direction (H stays positive definite).
    H = 0.5 * np.kron(np.linalg.inv(Rz), np.linalg.inv(Cz @ L @ Cz.T))
    g = pb.grad(Kz, Kbar, L).ravel()
    best_res, since_best, J_hist = np.inf, 0, []
    it = 0
    for it in range(1, max_iter + 1):
        res_k = np.linalg.norm(Kbar - Kz) / max(np.linalg.norm(Kz), 1e-300)
        if res_k <= tol:
            break
        if res_k < 0.5 * best_res:
            best_res, since_best = res_k, 0
        else:
            since_best += 1
        J_hist.append(J)
        if since_best >= 20 and res_k < 1e-6 and abs(J_hist[-20] - J) <= 1e-12 * abs(J):
            break  # held at the rounding floor of the Lyapunov solves
        d = -(H @ g)
        slope = float(g @ d)
        if not slope < 0:  # rounding spoilt the quasi-Newton matrix: restart on the plain direction
            H = 0.5 * np.kron(np.linalg.inv(Rz), np.linalg.inv(Cz @ L @ Cz.T))
            d = -(H @ g)
            slope = float(g @ d)
        step = _line_search(pb, Kz, J, d.reshape(m, p), slope, it, P, L)
        if step is None:
            break  # at the rounding floor: no step resolves below it
        Kt, Pt, Lt, Jt, Kbart = step
        gt = pb.grad(Kt, Kbart, Lt).ravel()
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
    K = pb.to_phys(Kz)
    P_phys = pb.Sx_inv @ P @ pb.Sx_inv
    L_phys = pb.Sx @ L @ pb.Sx
    poles = np.linalg.eigvals(pb.A - pb.B @ K @ pb.C)
    return OutputRegulatorResult(K=K, P=P_phys, L=L_phys, cost=float(np.trace(P_phys @ pb.X)), residuals=res,
                                 iterations=it, closed_loop_poles=poles[np.argsort(poles.real)])


@dataclass(frozen=True)
class _Scaled:
    """The problem in the scaled coordinates x = Sx z, u = Su v, y = Sy w (K_z = Su⁻¹ K Sy), with the
    physical one it came from."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    X: np.ndarray
    Sx: np.ndarray
    Su: np.ndarray
    Sy: np.ndarray
    Sx_inv: np.ndarray
    Sy_inv: np.ndarray
    Az: np.ndarray
    Bz: np.ndarray
    Cz: np.ndarray
    Qz: np.ndarray
    Rz: np.ndarray
    Xz: np.ndarray

    def to_z(self, K):
        return np.linalg.solve(self.Su, K) @ self.Sy

    def to_phys(self, Kz):
        return self.Su @ Kz @ self.Sy_inv

    def grad(self, K, Kb, L):
        """∂J/∂K at K (K̄ and L of K)."""
        return 2.0 * self.Rz @ (K - Kb) @ (self.Cz @ L @ self.Cz.T)


def default_scales(A, B, C, R, state_scale=None, input_scale=None, output_scale=None):
    """(state, input, output scales): each the one given, or when None computed from the problem, in powers
    of 2 (so that the scaled problem is the physical one exactly, without rounding):

    - inputs: R_jj^-½ (each input in the units in which it costs 1);
    - outputs: the norm of C's row in the scaled states;
    - states: the balancing of the system matrix [A B; C 0] in those input and output units (Osborne's
      iteration, as LAPACK's gebal does for A alone and SLICOT's TB01ID for the system matrix): each state's
      row [A B] and column [A; C] of equal norm.

    Why the system matrix and not A alone: a triangular A or a chain of integrators leaves states that A
    does not tie to the others (a zero row or column: gebal leaves them as given), B and C do; and in these
    input and output units the result does not depend on the units u and y are given in, only on the plant."""
    n = A.shape[0]
    state_scale, input_scale, output_scale = (None if s is None else np.asarray(s, float)
                                              for s in (state_scale, input_scale, output_scale))
    su = 2.0 ** np.rint(-0.5 * np.log2(np.diag(R))) if input_scale is None else input_scale

    def outputs(sx):
        if output_scale is not None:
            return output_scale
        return 2.0 ** np.rint(np.log2(np.linalg.norm(C * sx[None, :], axis=1)))

    if state_scale is not None:
        return state_scale, su, outputs(state_scale)
    Aa = np.abs(A) * (1.0 - np.eye(n))  # a similarity leaves the diagonal alone
    Ba = np.abs(B * su[None, :])
    e = np.zeros(n)  # log2 of the state scales
    for _ in range(10):  # the outputs' units follow the states': alternate (2-5 rounds on random plants)
        sy = outputs(2.0 ** e)
        Ca = np.abs(C / sy[:, None])
        for _ in range(100):
            changed = False
            for i in range(n):
                d = 2.0 ** e
                r = np.hypot(np.linalg.norm(Aa[i] * d / d[i]), np.linalg.norm(Ba[i] / d[i]))
                c = np.hypot(np.linalg.norm(Aa[:, i] * d[i] / d), np.linalg.norm(Ca[:, i] * d[i]))
                if r == 0.0 or c == 0.0:
                    continue  # nothing to balance against
                f = np.rint(0.5 * np.log2(r / c))
                if f != 0.0 and c * 2.0 ** f + r * 2.0 ** -f < 0.95 * (c + r):  # gebal's test: a 5 % gain, so it ends
                    e[i] += f
                    changed = True
            if not changed:
                break
        if np.array_equal(outputs(2.0 ** e), sy):
            break
    sx = 2.0 ** e
    return sx, su, outputs(sx)


def _scaled_problem(A, B, C, Q, R, X, state_scale, input_scale, output_scale) -> _Scaled:
    """The checked problem and its scaled form (:class:`DesignError` when it is malformed)."""
    try:
        A, B, C = (np.atleast_2d(np.asarray(M, float)) for M in (A, B, C))
        n, m, p = A.shape[0], B.shape[1], C.shape[0]
        Q = np.atleast_2d(np.asarray(Q, float))
        R = np.atleast_2d(np.asarray(R, float))
        X = np.eye(n) if X is None else np.atleast_2d(np.asarray(X, float))
        given = [None if s is None else np.asarray(s, float).ravel() for s in (state_scale, input_scale, output_scale)]
    except (TypeError, ValueError) as exc:
        raise DesignError(f"LQ output regulator: the problem's matrices are not numeric: {exc}") from None
    _check_problem(A, B, C, Q, R, X)
    for name, s, k in zip(("state_scale", "input_scale", "output_scale"), given, (n, m, p)):
        if s is not None and not (s.shape == (k,) and np.all(np.isfinite(s)) and np.all(s > 0)):
            raise DesignError(f"LQ output regulator: {name} must be {k} positive finite numbers")
    Sx, Su, Sy = (np.diag(s) for s in default_scales(A, B, C, R, *given))
    Sx_inv, Sy_inv = np.linalg.inv(Sx), np.linalg.inv(Sy)
    return _Scaled(A=A, B=B, C=C, X=X, Sx=Sx, Su=Su, Sy=Sy, Sx_inv=Sx_inv, Sy_inv=Sy_inv,
                   Az=Sx_inv @ A @ Sx, Bz=Sx_inv @ B @ Su, Cz=Sy_inv @ C @ Sx,
                   Qz=Sx @ Q @ Sx, Rz=Su @ R @ Su, Xz=Sx_inv @ X @ Sx_inv)


def _line_search(pb: _Scaled, Kz, J: float, dK, slope: float, it: int, P, L):
    """(K, P, L, J, K̄) of the first step along ``dK`` (halved from 1) that keeps the loop stable and
    lowers the cost enough (Armijo), or None at the rounding floor; :class:`DesignError` when it stalls."""
    alpha = 1.0
    while True:
        Kt = Kz + alpha * dK
        if is_stable(pb.Az - pb.Bz @ Kt @ pb.Cz):
            Pt, Lt, Jt, Kbart = _evaluate(pb.Az, pb.Bz, pb.Cz, pb.Qz, pb.Rz, pb.Xz, Kt)
            if Jt <= J + 1e-4 * alpha * slope:
                return Kt, Pt, Lt, Jt, Kbart
            # Close to the optimum the cost decrease (second order in the step) drowns in the
            # rounding of J (~1e-10 relative); the directional derivative is first order and
            # still resolves: accept a step that does not overshoot the 1-D minimum.
            if (np.isfinite(Jt) and Jt <= J * (1.0 + 1e-9)
                    and abs(float(pb.grad(Kt, Kbart, Lt).ravel() @ dK.ravel())) <= 0.5 * abs(slope)):
                return Kt, Pt, Lt, Jt, Kbart
        alpha *= 0.5
        if alpha < 1e-14:
            res = residuals(pb.Az, pb.Bz, pb.Cz, pb.Qz, pb.Rz, pb.Xz, Kz, P, L)
            if res[2] < 1e-6:
                return None
            raise DesignError(f"LQ output regulator: the iteration stalled at step {it} (no step along the "
                              f"descent direction lowers the cost J = {J:.6g}); residuals of Eq. 14: "
                              f"{res[0]:.2e}, {res[1]:.2e}, {res[2]:.2e}")


def cost(A, B, C, Q, R, X, K) -> float:
    """J(K) = trace(P X), +inf when A - BKC is not Hurwitz (for checks of optimality)."""
    A, B, C = (np.atleast_2d(np.asarray(M, float)) for M in (A, B, C))
    K = np.atleast_2d(K)
    R = np.atleast_2d(R)
    Ac = A - B @ K @ C
    if not is_stable(Ac):
        return float("inf")
    P = solve_continuous_lyapunov(Ac.T, -(C.T @ K.T @ R @ K @ C + Q))
    return float(np.trace(P @ X))
