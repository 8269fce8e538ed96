"""Redundancy management on three or more EMAs: once one is passivated the others go on in active/active
mode with the force-fight compensation of their set (rigsim.blocks.rig_computer, rigsim.blocks.monitors)."""

import itertools

import numpy as np
import pytest

from rigsim import load_scenario, run
from rigsim.blocks.rig_computer import (EMA_INPUTS, RIG_INPUTS, force_fight_coordinates, reconfigure,
                                        reduced_coordinates)
from rigsim.simulation.metrics import driven_force_fights


def _projector(driven: np.ndarray) -> np.ndarray:
    """P·c: a per-EMA correction with its mean over the driven EMAs removed, 0 on the others."""
    d = driven.astype(float)
    return np.diag(d) - np.outer(d, d) / d.sum()


@pytest.mark.parametrize("n", [3, 4])
def test_every_reduced_set_has_coordinates_that_see_only_its_emas_and_leave_the_surface_alone(n):
    S_sets, D_sets = reduced_coordinates(n)
    S_full, D_full = force_fight_coordinates(n)
    np.testing.assert_array_equal(S_sets[0], S_full)
    np.testing.assert_array_equal(D_sets[0], D_full)
    rng = np.random.default_rng(3)
    for mask in range(2 ** n):
        driven = np.array([not (mask >> i) & 1 for i in range(n)])
        S, D = S_sets[mask], D_sets[mask]
        m = int(driven.sum())
        if m < 2:
            assert not S.any() and not D.any()
            continue
        eye = np.zeros((n - 1, n - 1))
        eye[: m - 1, : m - 1] = np.eye(m - 1)
        np.testing.assert_allclose(S @ D, eye, atol=1e-15)        # u_j reaches z_j alone
        np.testing.assert_allclose(D.sum(axis=0), 0.0, atol=1e-15)  # Σ x* unchanged: the surface stays
        assert not S[:, ~driven].any() and not D[~driven].any()     # the passivated EMAs neither seen nor moved
        np.testing.assert_allclose(S.sum(axis=1), 0.0, atol=1e-15)  # a common force is no fight
        # the set's coordinate 1 of a pair is F_a - F_b, as a two-EMA rig's ΔF
        if m == 2:
            a, b = np.flatnonzero(driven)
            F = rng.normal(size=n)
            assert S[0] @ F == pytest.approx(F[a] - F[b], rel=1e-14)


@pytest.mark.parametrize("n", [3, 4])
def test_the_coordinate_map_carries_the_forces_difference_part_into_the_new_set(n):
    """z_new = T·z_old for every force vector, T = S_new·D_old as the loop's kernel makes it in place."""
    S_sets, D_sets = reduced_coordinates(n)
    rng = np.random.default_rng(5)
    for first, second in itertools.permutations(range(n), 2):
        S, D = S_sets[0].copy(), D_sets[0].copy()
        T = np.zeros((n - 1, n - 1))
        for mask in (1 << first, (1 << first) | (1 << second)):
            driven = np.array([not (mask >> i) & 1 for i in range(n)])
            if driven.sum() < 2:
                break
            S_old = S.copy()
            reconfigure(mask, S, D, S_sets, D_sets, T, 0)
            np.testing.assert_array_equal(S, S_sets[mask])
            np.testing.assert_array_equal(D, D_sets[mask])
            for _ in range(3):
                F = rng.normal(scale=1e4, size=n)
                np.testing.assert_allclose(S @ F, T @ (S_old @ F), rtol=1e-12, atol=1e-9)


def test_two_switches_in_one_tick_map_the_state_once_from_the_set_before():
    """Two EMAs of four passivated in the same tick: the composed map is S_final·D_0, as one switch."""
    n = 4
    S_sets, D_sets = reduced_coordinates(n)
    S, D, T = S_sets[0].copy(), D_sets[0].copy(), np.zeros((n - 1, n - 1))
    reconfigure(1 << 0, S, D, S_sets, D_sets, T, 0)
    reconfigure((1 << 0) | (1 << 2), S, D, S_sets, D_sets, T, 1)
    np.testing.assert_allclose(T, S_sets[0b101] @ D_sets[0], atol=1e-15)
    F = np.random.default_rng(9).normal(scale=1e4, size=n)
    np.testing.assert_allclose(S @ F, T @ (S_sets[0] @ F), rtol=1e-12)


def test_the_design_for_a_reduced_set_is_the_design_for_n():
    """The LQ design is made on one force-fight coordinate's 9-state model (Eq. 9), the same for every set
    of identical EMAs: the gains a pair needs after a passivation are the triplex's."""
    from rigsim.controllers.design.feedback import design
    from rigsim.controllers.settings import FeedbackSettings

    sc = load_scenario("triplex")
    rig3 = sc.rig_parameters()
    rig2 = rig3.model_copy(update={"ema_count": 2})
    d3, d2 = design(rig3, FeedbackSettings()), design(rig2, FeedbackSettings())
    assert (d3.kp_m_per_N, d3.ki_m_per_N_s) == (d2.kp_m_per_N, d2.ki_m_per_N_s)
    np.testing.assert_array_equal(np.asarray(d3.plant.A), np.asarray(d2.plant.A))


def _inputs(n, passivated=()):
    inputs, ema = RIG_INPUTS.zeros(), EMA_INPUTS.zeros(n)
    inputs[0].compensation_on = 1
    for i in passivated:
        ema[i].passivated = 1
    return inputs, ema


def test_the_pi_integrals_carry_the_driven_emas_correction_over_a_reconfiguration():
    from rigsim.controllers.runtime.force_fight_pi import ForceFightPI, pi_correct

    n = 3
    S_sets, D_sets = reduced_coordinates(n)
    S, D, T = S_sets[0].copy(), D_sets[0].copy(), np.eye(n - 1)
    pi = ForceFightPI(2e-8, 4e-7, 5e-4, 5e-4, S=S, T=T)
    pi.state.integral_N_s[:] = [300.0, -120.0]  # a held correction; zero force-fight error below
    inputs, ema = _inputs(n)
    u_old = np.zeros(n - 1)
    pi_correct(pi.data, inputs[0], ema, u_old, np.zeros(n))
    c_old = D @ u_old
    reconfigure(1 << 2, S, D, S_sets, D_sets, T, 0)  # EMA 3 passivated
    inputs, ema = _inputs(n, passivated=(2,))
    inputs[0].reconfigured = 1
    u_new = np.zeros(n - 1)
    pi_correct(pi.data, inputs[0], ema, u_new, np.zeros(n))
    np.testing.assert_allclose(D @ u_new, _projector(np.array([True, True, False])) @ c_old, rtol=1e-12)
    assert c_old[0] - c_old[1] == pytest.approx((D @ u_new)[0] - (D @ u_new)[1], rel=1e-12)


def test_the_grnn_weights_carry_the_driven_emas_correction_over_a_reconfiguration():
    from rigsim.controllers.runtime.feedforward import GrnnFeedforward, grnn_correct

    sc = load_scenario("triplex", ["controllers.grnn.enabled=true", "stages=[]"])
    rig, settings = sc.rig_parameters(), sc.controllers.grnn
    from rigsim.controllers.runtime.feedforward import build_network, cached_error_model

    n = 3
    S_sets, D_sets = reduced_coordinates(n)
    S, D, T = S_sets[0].copy(), D_sets[0].copy(), np.eye(n - 1)
    ff = GrnnFeedforward(build_network(settings), cached_error_model(rig, settings.observer_disturbance_m), settings,
                         4, S, rig.ema.drivetrain.ratio_m_per_rad, rig.rates.rig_rate_Hz, 100, T=T)
    rng = np.random.default_rng(7)
    ff.theta[:] = rng.normal(scale=1e-4, size=ff.theta.shape)
    ff.data.theta0[:] = ff.theta
    inputs, ema = _inputs(n)
    for i in range(n):  # an operating point: every EMA at 10 mm and 8 kN
        ema[i].position_meas_m, ema[i].load_cell_force_N = 0.01, 8000.0
    run_correct = getattr(grnn_correct, "py_func", grnn_correct)
    u_old = np.zeros(n - 1)
    run_correct(ff.data, inputs[0], ema, u_old, np.zeros(n))
    c_old = D @ u_old
    reconfigure(1 << 0, S, D, S_sets, D_sets, T, 0)  # EMA 1 passivated: it carries no load now
    inputs, _ = _inputs(n)
    ema[0].passivated, ema[0].load_cell_force_N = 1, 0.0
    inputs[0].reconfigured = 1
    u_new = np.zeros(n - 1)
    run_correct(ff.data, inputs[0], ema, u_new, np.zeros(n))
    # the network's inputs are the driven EMAs' means (8 kN, 10 mm): the same point, the same correction
    np.testing.assert_allclose(D @ u_new, _projector(np.array([False, True, True])) @ c_old, rtol=1e-10, atol=1e-18)
    np.testing.assert_allclose(ff.data.theta0, ff.theta)  # the leakage's target maps with the weights


def test_the_force_fight_of_driven_emas_is_against_the_others_still_driven():
    f1, f2, f3 = np.array([10.0, 12.0]), np.array([4.0, 6.0]), np.array([1.0, -3.0])
    out = driven_force_fights([f1, f2, f3], [np.zeros(2), np.zeros(2), np.array([0.0, 1.0])], ["a", "b", "c"])
    np.testing.assert_allclose(out["a"], [10.0 - 2.5, 12.0 - 6.0])
    np.testing.assert_allclose(out["b"], [4.0 - 5.5, 6.0 - 12.0])
    np.testing.assert_allclose(out["c"], [1.0 - 7.0, 0.0])
    # one EMA left driven fights nobody
    alone = driven_force_fights([f1, f2, f3], [np.zeros(2), np.array([0.0, 1.0]), np.array([0.0, 1.0])], ["a", "b", "c"])
    np.testing.assert_allclose(alone["a"], [10.0 - 2.5, 0.0])
    assert driven_force_fights([f1, f2, f3], [np.zeros(2)] * 3, ["a", "b", "c"]) is None


def test_a_triplex_goes_on_with_its_pairs_compensation_after_a_passivation_without_a_step():
    sets = ["duration_s=3.0"]
    on = run(load_scenario("triplex_fault", sets))
    off = run(load_scenario("triplex_fault", sets + ["monitors.reduced_set_compensation=false"]))
    kinds = [(e["kind"], e["ema"]) for e in on.events]
    assert ("passivation", 3) in kinds and ("reconfiguration", 3) in kinds
    t_re = next(e["time_s"] for e in on.events if e["kind"] == "reconfiguration")
    t_pass = next(e["time_s"] for e in on.events if e["kind"] == "passivation")
    assert t_re == t_pass and on.metrics["passivated_faulty_ema"] == 1
    # without the reduced set's compensation the pair still gets its set's coordinates (the monitors and
    # the logs read the pair), the compensation stopped
    assert [e["what"] for e in off.events if e["kind"] == "reconfiguration"] == [
        "EMAs 1, 2 go on in their set's coordinates; the force-fight compensation stays stopped"]
    assert [e["what"] for e in on.events if e["kind"] == "reconfiguration"] == [
        "EMAs 1, 2 go on with the force-fight compensation of their set"]
    # the compensation goes on: on the health log and in what the pair fights
    assert np.all(on.signals["monitor/compensation_on"] == 1.0)
    assert off.signals["monitor/compensation_on"][-1] == 0.0
    t = on.time_s
    after = t >= t_re + 0.3
    rms_on = np.sqrt(np.mean(on.signals["force_fight/true_N"][after] ** 2))
    rms_off = np.sqrt(np.mean(off.signals["force_fight/true_N"][after] ** 2))
    assert rms_on < 0.25 * rms_off, (rms_on, rms_off)
    # the pair's commanded positions move no faster across the switch than the trajectory does before it
    for e in ("ema1", "ema2"):
        dx = np.abs(np.diff(on.signals[f"{e}/position_ref_m"]))
        across = (t[1:] >= t_re - 1e-9) & (t[1:] <= t_re + 0.01)
        before = (t[1:] >= t_re - 0.2) & (t[1:] < t_re - 0.01)
        assert dx[across].max() < 1.2 * dx[before].max(), (e, dx[across].max(), dx[before].max())
