"""The output-feedback LQ solver on random plants: equal to python-control's LQR where the state is the
output, a stationary point of Eq. 14 that is a local minimum elsewhere, and a DesignError (never another
exception) where there is nothing to find."""

import re
import warnings

import control
import numpy as np
import pytest

from rigsim.controllers.design import lq_output
from rigsim.controllers.design.lq_output import DesignError

pytestmark = pytest.mark.blocks  # the block tier: kernels and models against closed forms, no simulation


def _spd(rng, n, floor=0.1):
    G = rng.normal(size=(n, n))
    return G @ G.T + floor * np.eye(n)


def _full_state_case(rng):
    """Random (A, B): stabilisable with probability one; A's scale over three decades."""
    n, m = int(rng.integers(2, 7)), int(rng.integers(1, 4))
    A = rng.normal(size=(n, n)) * rng.choice([0.1, 1.0, 10.0])
    return A, rng.normal(size=(n, m)), np.eye(n), _spd(rng, n), _spd(rng, m)


def _output_feedback_case(rng):
    """Random (A, B, C, Q, R) with a known stabilising static output feedback K*: A = M + B K* C, M Hurwitz."""
    n, m = int(rng.integers(2, 7)), int(rng.integers(1, 4))
    p = int(rng.integers(1, n + 1))
    B, C = rng.normal(size=(n, m)), rng.normal(size=(p, n))
    M = rng.normal(size=(n, n))
    M -= (np.max(np.linalg.eigvals(M).real) + rng.uniform(0.1, 2.0)) * np.eye(n)
    A = M + B @ rng.normal(size=(m, p)) @ C
    return A, B, C, _spd(rng, n), np.eye(m) * rng.choice([0.1, 1.0, 10.0])


def test_with_the_state_as_output_it_is_python_controls_lqr_on_60_random_plants():
    rng = np.random.default_rng(2026)
    for case in range(60):
        A, B, C, Q, R = _full_state_case(rng)
        K_lqr, _, _ = control.lqr(A, B, Q, R)
        res = lq_output.solve(A, B, C, Q, R)
        rel = np.linalg.norm(res.K - K_lqr) / np.linalg.norm(K_lqr)
        assert rel < 1e-6, (case, rel)
        assert np.max(res.closed_loop_poles.real) < 0


def test_on_60_random_output_feedback_plants_it_satisfies_eq14_and_no_nearby_gain_is_cheaper():
    rng = np.random.default_rng(14)
    for case in range(60):
        A, B, C, Q, R = _output_feedback_case(rng)
        X = np.eye(A.shape[0])
        res = lq_output.solve(A, B, C, Q, R, X=X)
        assert max(res.residuals) < 1e-8, (case, res.residuals)
        # recomputed here from the returned K, P, L
        assert max(lq_output.residuals(A, B, C, Q, R, X, res.K, res.P, res.L)) < 1e-8, case
        for _ in range(8):
            dK = rng.normal(size=res.K.shape)
            dK *= 1e-3 * np.linalg.norm(res.K) / np.linalg.norm(dK)
            assert lq_output.cost(A, B, C, Q, R, X, res.K + dK) > res.cost * (1 - 1e-12), case


# 12 cases, solved and refused alike, in the default tier (a refusal searches for up to 5 s); the slow tier runs 200
@pytest.mark.parametrize("n_cases, seed", [(12, 5), pytest.param(200, 6, marks=pytest.mark.slow)])
def test_arbitrary_random_plants_are_solved_or_refused_with_a_design_error(n_cases, seed):
    """Random unstable plants with fewer outputs than states, A's scale over five decades: many have no
    stabilising static output feedback. Each is either solved (Eq. 14 to 1e-8) or a DesignError that
    says why; no other exception escapes (no raw LinAlgError, no overflow)."""
    rng = np.random.default_rng(seed)
    solved = refused = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an overflow or a singular solve is not to pass silently either
        for case in range(n_cases):
            n, m = int(rng.integers(2, 7)), int(rng.integers(1, 3))
            p = int(rng.integers(1, n))
            A = rng.normal(size=(n, n)) * 10 ** rng.uniform(-2, 3)
            B, C = rng.normal(size=(n, m)), rng.normal(size=(p, n))
            try:
                res = lq_output.solve(A, B, C, np.eye(n), np.eye(m))
            except DesignError as exc:
                assert any(w in str(exc) for w in ("no stabilising", "stalled", "not converged")), str(exc)
                refused += 1
                continue
            assert max(res.residuals) < 1e-8, case
            solved += 1
    assert solved > n_cases // 4 and refused > n_cases // 10  # both branches are exercised


@pytest.mark.parametrize("change, match", [
    (lambda p: p.update(A=p["A"] * np.nan), "A has non-finite"),
    (lambda p: p.update(B=np.ones((3, 1))), "B is 3 x 1, expected 2 x 1"),
    (lambda p: p.update(R=[[0.0]]), "R must be positive definite"),
    (lambda p: p.update(Q=-np.eye(2)), "Q must be positive semi-definite"),
    (lambda p: p.update(Q=np.array([[1.0, 1.0], [0.0, 1.0]])), "Q is not symmetric"),
    (lambda p: p.update(C=np.array([[1.0, 0.0], [2.0, 0.0]])), "linearly dependent"),
    (lambda p: p.update(A=[["a", 1], [0, 1]]), "not numeric"),
])
def test_a_malformed_problem_is_a_design_error_naming_what_is_wrong(change, match):
    p = dict(A=np.array([[0.0, 1.0], [-1.0, -0.1]]), B=np.array([[0.0], [1.0]]), C=np.eye(2), Q=np.eye(2), R=[[1.0]])
    change(p)
    with pytest.raises(DesignError, match=match):
        lq_output.solve(p["A"], p["B"], p["C"], p["Q"], p["R"])


def test_stability_has_a_margin():
    """A pole at -1e-14 1/s is stable only in exact arithmetic (its Lyapunov solution is 1e14): not stable."""
    assert not lq_output.is_stable(np.diag([-1e-14, -1.0]))
    assert lq_output.is_stable(np.diag([-1e-6, -1.0]))
    assert lq_output.cost(np.diag([-1e-14, -1.0]), np.zeros((2, 1)), np.eye(2), np.eye(2), [[1.0]], np.eye(2),
                          np.zeros((1, 2))) == float("inf")


def test_the_start_gain_search_stops_once_stable_instead_of_running_away():
    """A double integrator with a position and a speed output: more gain always moves the poles further
    left, so minimising the spectral abscissa has no bound (a search that keeps going returns |K| ~ 1e7); the search
    stops at a modest margin and the iteration then converges to the LQR."""
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    K0 = lq_output.stabilising_gain(A, B, np.eye(2), np.array([[-1.0, -1.0]]))
    assert lq_output.is_stable(A - B @ K0) and np.linalg.norm(K0) < 1e3
    res = lq_output.solve(A, B, np.eye(2), np.eye(2), [[1.0]], K0=[[-1.0, -1.0]])
    np.testing.assert_allclose(res.K, control.lqr(A, B, np.eye(2), [[1.0]])[0], rtol=1e-8)


def _badly_scaled_case(rng, output_feedback):
    """A random problem of the families above seen in bad units, x = T z, u = U v, y = V w (diagonal, entries
    10^U(-4, 4)): the same problem, hence the same optimum, in other coordinates. X = T X0 T, X0 random
    positive definite. With C = I the outputs are the states, V = T. Returns the problem and (T, U, V)."""
    A0, B0, C0, Q0, R0 = _output_feedback_case(rng) if output_feedback else _full_state_case(rng)
    n, m, p = A0.shape[0], B0.shape[1], C0.shape[0]
    t, tu = 10 ** rng.uniform(-4, 4, n), 10 ** rng.uniform(-4, 4, m)
    ty = 10 ** rng.uniform(-4, 4, p) if output_feedback else t
    problem = dict(A=t[:, None] * A0 / t[None, :], B=t[:, None] * B0 / tu[None, :], C=ty[:, None] * C0 / t[None, :],
                   Q=Q0 / np.outer(t, t), R=R0 / np.outer(tu, tu), X=_spd(rng, n) * np.outer(t, t))
    return problem, (t, tu, ty)


def test_badly_scaled_random_plants_are_solved_without_scales_as_with_their_true_ones():
    """12 plants whose states, inputs and outputs span eight decades of units: the default scaling solves
    each (given unit scales, i.e. none, the iteration stalls on 3 of them) at the optimum found with
    the true magnitudes given, to 1e-7 in the well-scaled coordinates."""
    rng = np.random.default_rng(31)
    for case in range(12):
        pb, (t, tu, ty) = _badly_scaled_case(rng, output_feedback=case % 2 == 1)
        res = lq_output.solve(pb["A"], pb["B"], pb["C"], pb["Q"], pb["R"], X=pb["X"])
        ref = lq_output.solve(pb["A"], pb["B"], pb["C"], pb["Q"], pb["R"], X=pb["X"], state_scale=t,
                              input_scale=tu, output_scale=ty)
        assert max(res.residuals) < 1e-8, (case, res.residuals)
        W = ty[None, :] / tu[:, None]  # K in the well-scaled coordinates: every entry matters alike
        rel = np.linalg.norm((res.K - ref.K) * W) / np.linalg.norm(ref.K * W)
        assert rel < 1e-7, (case, rel)
        assert res.cost == pytest.approx(ref.cost, rel=1e-9), case


def test_default_scales_are_powers_of_two_and_a_given_scale_is_kept():
    pb, (t, tu, ty) = _badly_scaled_case(np.random.default_rng(3), output_feedback=True)
    for s in lq_output.default_scales(pb["A"], pb["B"], pb["C"], pb["R"]):
        assert np.all(np.log2(s) == np.rint(np.log2(s)))
    sx, su, sy = lq_output.default_scales(pb["A"], pb["B"], pb["C"], pb["R"], state_scale=t, output_scale=ty)
    assert np.array_equal(sx, t) and np.array_equal(sy, ty)
    np.testing.assert_array_equal(su, 2.0 ** np.rint(-0.5 * np.log2(np.diag(pb["R"]))))


def test_positive_definiteness_does_not_depend_on_the_units():
    """X = diag(1e-8, 1e8) is a covariance (eigenvalues 1e16 apart: a scale, not a near-singularity);
    a singular X is refused in any units."""
    A, B = np.array([[0.0, 1.0], [-1.0, -0.1]]), np.array([[0.0], [1.0]])
    lq_output.solve(A, B, np.eye(2), np.eye(2), [[1.0]], X=np.diag([1e-8, 1e8]))
    T = np.diag([1e-4, 1e4])
    with pytest.raises(DesignError, match="X must be positive definite"):
        lq_output.solve(A, B, np.eye(2), np.eye(2), [[1.0]], X=T @ np.ones((2, 2)) @ T)


_REFUSAL = re.compile(r"spectral abscissa (\S+) 1/s, which had to be below (\S+) 1/s")


def test_a_double_integrator_seen_through_its_position_is_refused_with_the_criterion_it_failed():
    """u = -k·x1 on x1'' = u: the poles ±√(-k) are never both in the open left half-plane, so no static
    output feedback stabilises. The refusal names the least abscissa found (0 up to rounding) and the
    margin it had to be below, and the first is not below the second."""
    A, B, C = np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]])
    for T in (np.eye(2), np.diag([1e-6, 1e3])):  # also in bad units
        Ti = np.linalg.inv(T)
        with pytest.raises(DesignError, match="no stabilising") as exc:
            lq_output.solve(T @ A @ Ti, T @ B, C @ Ti, Ti @ np.eye(2) @ Ti, [[1.0]])
        abscissa, bound = (float(v) for v in _REFUSAL.search(str(exc.value)).groups())
        assert bound < 0 and abscissa >= bound and abs(abscissa) < 1e-6, str(exc.value)


def test_a_refused_negative_abscissa_is_stated_against_the_margin_it_missed():
    """A stable plant (poles -1 ± 1j 1/s) in units 1e10 apart: A's norm is 1e10 1/s, so is_stable's margin
    1e-9·‖A - BKC‖₂ is 10 1/s, and the gains the search can reach have abscissae near -1 to -2 1/s. Searched
    in these coordinates the start gain is refused, the message saying that its negative abscissa was not
    below that margin; the solver's own scaling finds the optimum of the well-scaled problem."""
    t = np.array([1.0, 1e10])
    A0, B0, C0 = np.array([[-1.0, 1.0], [-1.0, -1.0]]), np.array([[0.0], [1.0]]), np.array([[0.0, 1.0]])
    A, B, C = t[:, None] * A0 / t[None, :], t[:, None] * B0, C0 / t[None, :]  # y and u as in the good units
    with pytest.raises(DesignError, match="no stabilising") as exc:
        lq_output.stabilising_gain(A, B, C)
    abscissa, bound = (float(v) for v in _REFUSAL.search(str(exc.value)).groups())
    assert abscissa < 0 and abscissa >= bound, str(exc.value)
    res = lq_output.solve(A, B, C, np.eye(2) / np.outer(t, t), [[1.0]], X=np.diag(t ** 2))
    np.testing.assert_allclose(res.K, lq_output.solve(A0, B0, C0, np.eye(2), [[1.0]]).K, rtol=1e-9)
