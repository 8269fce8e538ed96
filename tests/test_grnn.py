"""GRNN feedforward: the network against its formula, persistence, the observer and error transfer
function, online learning with the feedback on, bounded weights, staged re-adaptation; the paper's
learning results as slow tests."""

import json
import math

import control
import numpy as np
import pytest

from rigsim.controllers.runtime.feedforward import build_network, error_model
from rigsim.controllers.runtime.grnn import Grnn, GrnnInput
from rigsim.controllers.runtime.learning_benchmark import run_benchmark
from rigsim import load_rig, load_scenario, run
from rigsim.base.errors import ScenarioError
from rigsim.simulation.stages import run_stages

RIG = load_rig()
INPUTS = [GrnnInput("force", 12000.0, 2.0), GrnnInput("stroke", 0.05)]


def _formula(net: Grnn, q):
    """Σ Θ_i A_i / Σ A_i with A_i = exp(-ξ_i / 2σ²), ξ_i the squared Euclidean distance (Fig. 6), written out."""
    u = []
    for inp, v in zip(net.inputs, q):
        x = max(-1.0, min(1.0, v / inp.range))
        u.append(math.copysign(abs(x) ** (1 / inp.exponent), x))
    num = den = 0.0
    for c, th in zip(net.centres, net.theta):
        xi = sum((a - b) ** 2 for a, b in zip(u, c))
        A = math.exp(-xi / (2 * net.sigma ** 2))
        num += th * A
        den += A
    return num / den


@pytest.mark.parametrize("inputs", [INPUTS, INPUTS + [GrnnInput("speed", 0.1)]])
def test_network_output_is_the_normalised_gaussian_sum(inputs):
    rng = np.random.default_rng(0)
    net = Grnn(inputs, 7, 0.6, theta=rng.normal(0, 1e-5, 7 ** len(inputs)))
    assert net.n_neurons == 7 ** len(inputs)
    for _ in range(20):
        q = [rng.uniform(-1.2, 1.2) * i.range for i in inputs]
        a = net.activations_one(q)
        assert a.sum() == pytest.approx(1.0, abs=1e-12)
        assert float(net.theta @ a) == pytest.approx(_formula(net, q), rel=1e-10, abs=1e-18)
        assert float(net.output(np.array(q))) == pytest.approx(_formula(net, q), rel=1e-10, abs=1e-18)


def test_force_centres_are_concentrated_around_zero_force():
    net = Grnn(INPUTS)
    f = net.centres_physical()[0]
    assert f == pytest.approx(12000.0 * np.sign(np.linspace(-1, 1, 7)) * np.linspace(-1, 1, 7) ** 2)
    gaps = np.diff(f)
    assert gaps[3] < gaps[4] < gaps[5]  # narrow around F = 0, wide at the ends


def test_weights_round_trip_in_plain_json(tmp_path):
    net = Grnn(INPUTS, theta=np.arange(49) * 1e-6)
    net.save(tmp_path / "w.json")
    data = json.loads((tmp_path / "w.json").read_text())
    assert data["format"] == "rigsim-grnn-1" and len(data["weights_m"]) == 49
    back = Grnn.load(tmp_path / "w.json")
    assert back.compatible(net) and np.array_equal(back.theta, net.theta)


def test_incompatible_or_missing_weights_are_refused_naming_the_field(tmp_path):
    Grnn([GrnnInput("force", 5000.0, 2.0), GrnnInput("stroke", 0.05)]).save(tmp_path / "other.json")
    sc = load_scenario("learning_trajectory", [f"controllers.grnn.initial_weights='{tmp_path / 'other.json'}'"])
    with pytest.raises(ScenarioError, match="controllers.grnn.initial_weights"):
        build_network(sc.controllers.grnn)
    sc = load_scenario("learning_trajectory", [f"controllers.grnn.initial_weights='{tmp_path / 'none.json'}'"])
    with pytest.raises(ScenarioError, match="controllers.grnn.initial_weights"):
        build_network(sc.controllers.grnn)


def test_error_transfer_function_matches_python_control_and_is_not_spr():
    em = error_model(RIG, 1e-6)
    assert np.max(np.abs(em.observer_poles)) < 1.0  # asymptotically stable estimation error
    T = em.period_s
    H = control.ss(em.Phi, em.Gamma[:, None], em.C[None, :], 0, T)
    assert float(np.real(H.dcgain())) == pytest.approx(em.static_gain_N_per_m, rel=1e-9)
    w = np.linspace(0.01, math.pi / T * 0.99, 500)
    resp = np.array([complex(np.squeeze(H(np.exp(1j * x * T)))) for x in w])
    # relative degree > 1 (position loop, motor, gearbox between Δx* and ΔF): Re H < 0 somewhere
    assert resp.real.min() < 0 and not em.spr
    assert resp.real.min() / em.static_gain_N_per_m == pytest.approx(em.min_real_part, abs=0.02)


def test_the_error_model_is_read_back_from_its_record_bit_for_bit_without_python_control():
    """A GRNN run's error model (observer, H(1)) is recorded by its inputs like the feedback design: read
    back it equals the computation exactly, and a later process runs the GRNN without importing
    python-control (whose imports are a large share of a short GRNN run's whole wall time)."""
    import dataclasses
    import subprocess
    import sys

    from rigsim.controllers.design import design_cache
    from rigsim.controllers.runtime import feedforward

    rig = load_rig({"sensors": {"load_cell_noise_N": 2.5}})  # a rig of this test's own: a fresh record
    path = design_cache.record_path("grnn-error-model", feedforward.error_model_inputs(rig.model_dump_json(), 1e-6))
    path.unlink(missing_ok=True)
    feedforward._error_model_cached.cache_clear()
    computed = error_model(rig, 1e-6)
    recorded = feedforward.cached_error_model(rig, 1e-6)  # computed and written
    assert path.exists()
    feedforward._error_model_cached.cache_clear()
    read_back = feedforward.cached_error_model(rig, 1e-6)  # from the file
    for em in (recorded, read_back):
        for f in dataclasses.fields(computed):
            a, b = getattr(computed, f.name), getattr(em, f.name)
            assert np.array_equal(a, b) and np.asarray(a).dtype == np.asarray(b).dtype, f.name
    code = ("import sys, rigsim\nfrom rigsim.simulation.simulator import Simulator\n"
            "r = Simulator(rigsim.load_scenario('learning_trajectory', ['stages=[]', 'duration_s=0.02'])).run()\n"
            "print('control' in sys.modules, 'scipy.signal' in sys.modules, r.status)\n")
    for _ in range(2):  # the first may compute the record of the shipped rig; the second reads it
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             timeout=300).stdout.split()
    assert out[-3:] == ["False", "False", "completed"], out


def test_observer_follows_the_simulated_plant():
    """Learning off, zero weights, no mismatch: the observer's output error is noise-sized while ΔF* steps."""
    sc = load_scenario("learning_trajectory", [
        "duration_s=1.5", "sensors.noise=false", "controllers.grnn.learning=false",
        "imperfections.ema1={}", "imperfections.ema2={}", "position.amplitude=0.01",
        'controllers.force_fight_reference={kind="sine", amplitude=1500.0, frequency_Hz=3.0}'])
    r = run(sc.stage_scenario(0))
    s, t = r.signals, r.time_s
    w = t > 0.3
    e = s["feedforward/observer_error_N"][w]
    y = s["force_fight/measured_N"][w]
    assert np.sqrt(np.mean(e ** 2)) < 0.03 * np.sqrt(np.mean(y ** 2))


def test_learning_finds_a_constant_offset_and_takes_over_from_the_feedback():
    """An LVDT offset is representable exactly (all weights equal): learned within seconds, with the PI on."""
    # the stroke sine from 0 (as recorded; the shipped one starts at its crest): 8 s are 1.6 stroke cycles,
    # the operating points the weights are judged at depend on the phase (from the crest the offset found falls short)
    sc = load_scenario("learning_trajectory", [
        "duration_s=8", "imperfections.ema1={lvdt_offset_m=2e-5}", "imperfections.ema2={}", "position.phase_deg=0.0"])
    r = run(sc.stage_scenario(0))
    m = r.metrics
    truth = r.signals["truth/mismatch_m"]
    assert np.allclose(truth, -2e-5)  # p_1 = x* - o_1: EMA 1's output sits 20 µm short
    ident = r.signals["feedforward/identified_mismatch_m"]
    assert np.mean(ident[:300]) > -1.5e-5  # the first 0.3 s: still learning (η = 50 /s: most of it in a second)
    assert abs(np.mean(ident[-1000:]) - (-2e-5)) < 2e-6  # the last second: found within 10 %
    assert m["handover_ratio_last10pct"] < 0.2
    # the progress against time ends where the metrics are, and says when it is learnt
    from rigsim.controllers.analysis.learning import learning_progress

    p = learning_progress(r)
    assert p["identification_error_rms_m"][-1] == pytest.approx(m["identification_error_rms_m"], rel=0.05)
    assert p["identification_error_rms_m"][0] == pytest.approx(2e-5, rel=0.05)  # zero weights: the whole offset
    assert 0.5 < m["identification_time_to_90pct_s"] < 6.0
    # (8 s visit one force sign only: the step between +F_s, learnt, and -F_s, not visited, is not zero)
    assert p["identified_backlash_step_m"][-1] == pytest.approx(m["identified_backlash_step_m"], rel=0.05)
    # the PI carries more of the correction at first, the network at the end (from the equilibrium start
    # the PI holds the whole offset at t = 0; from rest the start transient would inflate its early share)
    assert p["handover_ratio"][-1] < 0.5 < 1.0 < p["handover_ratio"][2]


def test_the_stroke_input_is_the_position_the_loops_measure():
    """With the resolver as position feedback the network sees r * angle, not the LVDT (whose offsets differ)."""
    from rigsim.controllers.analysis.learning import network_inputs

    sc = load_scenario("learning_trajectory", ["duration_s=1.0", 'rig.sensors.position_feedback="resolver"',
                                               "sensors.noise=false", 'position={kind="constant", value=0.02}'])
    r = run(sc.stage_scenario(0))
    s, ratio = r.signals, r.rig.ema.drivetrain.ratio_m_per_rad
    still = r.time_s > 0.8  # held at 20 mm: the sample-and-hold of the rig tick does not show
    stroke = network_inputs(r)[still, 1]
    resolver = 0.5 * ratio * (s["ema1/motor/angle_rad"] + s["ema2/motor/angle_rad"])[still]
    lvdt = 0.5 * (s["ema1/lvdt/position_m"] + s["ema2/lvdt/position_m"])[still]
    assert np.max(np.abs(stroke - resolver)) < ratio * r.rig.sensors.resolver_resolution_rad
    assert np.mean(np.abs(lvdt - stroke)) > 2e-6  # the LVDTs' 15/-10 µm offsets: another reading


def test_weights_stay_bounded_with_ten_times_the_learning_rate():
    sc = load_scenario("learning_trajectory", ["duration_s=15", "controllers.grnn.learning_rate_per_s=20"])
    r = run(sc.stage_scenario(0))
    W = r.arrays["grnn/weights_m"]
    assert np.all(np.isfinite(W))
    assert np.max(np.abs(W)) < 0.5 * sc.controllers.grnn.weight_limit_m  # bounded well inside the projection
    assert r.metrics["force_fight_rms_N"] < 200.0


def test_stages_chain_the_weights_and_playback_freezes_them():
    sc = load_scenario("learning_trajectory", ["duration_s=1.5"])
    results = dict(run_stages(sc))
    learned = results["learn"].controller("feedforward").net.theta
    W = results["playback"].arrays["grnn/weights_m"]
    assert np.max(np.abs(learned)) > 0
    assert np.array_equal(W[0], learned) and np.array_equal(W[-1], learned)
    assert results["feedback_only"].controller("feedforward") is None


def test_staged_run_through_the_cli(cli, tmp_path):
    # without figures (far slower with them): the GRNN's and the stages' figures are drawn by the slow tier's
    # test_staged_scenarios_draw_their_figures_through_the_cli
    res = cli("run", "artificial_backlash", "--set", "duration_s=0.3", "--out", str(tmp_path / "ab"), "--no-figures")
    assert res.returncode == 0, res.stderr
    m = json.loads((tmp_path / "ab" / "metrics.json").read_text())
    assert set(m["stages"]) == {"c000um", "c050um", "c100um", "c200um"}
    assert all(abs(s["duration_s"] - 0.3) < 2e-3 for s in m["stages"].values())  # --set wins over the stages
    assert (tmp_path / "ab" / "c050um" / "grnn_weights.json").exists()
    bad = cli("run", "artificial_backlash", "--set", "stages=3", "--out", str(tmp_path / "bad"))
    assert bad.returncode == 2 and "stages" in bad.stderr


# ------------------------------------------------------------------ the paper's results (full length)

@pytest.mark.slow
def test_learning_trajectory_identifies_hands_over_and_helps():
    results = dict(run_stages(load_scenario("learning_trajectory")))
    m = results["learn"].metrics
    assert m["identification_error_relative"] < 0.15
    assert m["handover_ratio_last10pct"] < 0.2
    assert m["identified_surface_change_last10pct_relative"] < 0.05
    assert m["identified_backlash_step_m"] == pytest.approx(m["true_backlash_step_m"], rel=0.2)
    # the least-squares gain: the final network within 1.2x the best any weights of it reach on the same points
    assert m["identification_error_relative"] <= 1.2 * m["identification_floor_relative"]
    play, fb = results["playback"].metrics, results["feedback_only"].metrics
    assert play["force_fight_rms_N"] < fb["force_fight_rms_N"]
    assert play["force_fight_rms_transitions_N"] < fb["force_fight_rms_transitions_N"]


@pytest.mark.slow
def test_artificial_backlash_steps_grow_with_the_clearance_and_match_the_truth():
    results = run_stages(load_scenario("artificial_backlash"))
    steps = []
    for name, r in results:
        m = r.metrics
        steps.append(abs(m["identified_backlash_step_m"]))
        if abs(m["true_backlash_step_m"]) > 20e-6:
            assert m["identified_backlash_step_m"] == pytest.approx(m["true_backlash_step_m"], rel=0.2), name
    assert all(b > a for a, b in zip(steps, steps[1:]))


@pytest.mark.slow
def test_a_speed_input_learns_the_dynamic_force_fight():
    """Beyond the paper: with a speed-proportional force fight (ECU gain spread), a (force, stroke, speed)
    network removes most of what the (force, stroke) network and the feedback alone leave."""
    m = {name: r.metrics for name, r in run_stages(load_scenario("grnn_speed_input"))}
    with_speed = m["force_stroke_speed"]["force_fight_rms_last10pct_N"]
    assert with_speed < 0.5 * m["force_stroke"]["force_fight_rms_last10pct_N"]
    assert with_speed < 0.5 * m["feedback_only"]["force_fight_rms_last10pct_N"]


# ------------------------------------------------------------------ the learning law (synthetic benchmark)

def test_a_zoh_discretised_first_order_lag_is_not_strictly_positive_real():
    """Why the law of Fig. 7 as drawn (Θ += η·T·e·Â) is not offered: even the simplest error transfer
    function, a first-order lag k/(1 + sτ) through a ZOH, has Re H(e^{jω}) < 0 near ω = π/T:
    H(-1)/H(1) = -(1 - a)/(1 + a), a = e^{-T/τ} (-0.0125 for 20 ms at 2 kHz)."""
    T, tau = 5e-4, 0.02
    a = math.exp(-T / tau)
    H = control.ss(a, 1.0 - a, 1.0, 0.0, T)  # unit static gain
    w = np.linspace(0.0, math.pi / T, 2001)
    re = np.array([complex(np.squeeze(H(np.exp(1j * x * T)))).real for x in w])
    assert re.min() == pytest.approx(-(1 - a) / (1 + a), rel=1e-6) and re.min() < 0


def test_the_augmented_error_law_stays_bounded_from_1_to_200_per_s():
    """The synthetic benchmark (:mod:`rigsim.controllers.runtime.learning_benchmark`: the project's network and
    ``ff_learn``, a known mismatch surface behind a 20 ms lag), 60 s, projection off: bounded at every
    rate, weights the size of the least-squares solution's, the error within 10x the least-squares floor
    and degrading gracefully at high rates (at 200 /s within 4x of the best rate's)."""
    ratios = {}
    for eta in (1.0, 3.0, 10.0, 30.0, 100.0, 200.0):
        r = run_benchmark(eta, "augmented", duration_s=60.0, weight_limit_m=None, gain="normalised")
        assert r.bounded, eta
        assert r.theta_max_abs_m.max() < 2e-4, eta  # the mismatch is 40 µm peak to peak: no drift
        ratios[eta] = r.final_ratio
    assert max(ratios.values()) < 10.0, ratios
    assert ratios[200.0] < 4.0 * min(ratios.values()), ratios


def test_the_filtered_error_law_diverges_at_high_rates_where_the_augmented_one_does_not():
    """ε = e (the ``filtered`` law) is only right while Θ moves slowly against H: at 200 /s its error
    grows (still after 30 s, over 50x the floor at 60 s), the augmented law's stays within 10x. At 1 /s
    the two are the same law to 2 %."""
    f = run_benchmark(200.0, "filtered", duration_s=60.0, weight_limit_m=None, gain="normalised")
    a = run_benchmark(200.0, "augmented", duration_s=60.0, weight_limit_m=None, gain="normalised")
    assert f.final_ratio > 50.0 and f.error_rms_m[-1] > 2.0 * f.error_rms_m[59]  # still growing after 30 s
    assert a.final_ratio < 10.0
    slow_f = run_benchmark(1.0, "filtered", duration_s=20.0, gain="normalised").error_rms_m[-1]
    slow_a = run_benchmark(1.0, "augmented", duration_s=20.0, gain="normalised").error_rms_m[-1]
    assert slow_a == pytest.approx(slow_f, rel=0.02)


def test_the_least_squares_gain_reaches_the_floor_where_the_normalised_step_tracks_the_residual():
    """The synthetic benchmark at the same η: the constant normalised step fits each neuron to the residual
    the network cannot represent where the operating point last was (its error grows with η), the
    least-squares gain P falls as each direction of the weights is excited and ends at the least-squares
    fit of all the points seen. From 10 /s on it is the closer of the two, at 100 /s within 1.5x the floor
    where the constant step is over 3x further. (At 1 /s both are still converging, limited by the rate:
    there the constant step, which does not slow down, is ahead.)"""
    for eta in (10.0, 100.0):
        ls = run_benchmark(eta, "augmented", duration_s=30.0)
        nlms = run_benchmark(eta, "augmented", duration_s=30.0, gain="normalised")
        assert ls.bounded and nlms.bounded, eta
        assert ls.final_ratio < nlms.final_ratio, (eta, ls.final_ratio, nlms.final_ratio)
    assert ls.final_ratio < 1.5, ls.final_ratio
    assert nlms.final_ratio > 3.0 * ls.final_ratio, (nlms.final_ratio, ls.final_ratio)


def test_the_identification_floor_is_the_least_squares_fit_of_the_network_at_the_visited_points():
    """``identification_floor_relative``: the least-squares residual of the network at the points the metric
    uses, below the learnt weights' (6 s visit a small patch of the (F, x) plane, which the network fits
    almost exactly: the ratio to the floor is the slow tier's, on the full run)."""
    from rigsim.controllers.analysis.learning import identification_floor_m, network, network_inputs

    r = run(load_scenario("learning_trajectory", ["duration_s=6.0", "stages=[]"]))
    m = r.metrics
    q = network_inputs(r)[::10]
    A, truth = network(r).activations(q), r.signals["truth/mismatch_m"][::10]
    floor = np.sqrt(np.mean(identification_floor_m(A, truth) ** 2))
    assert floor / m["true_mismatch_rms_visited_m"] == pytest.approx(m["identification_floor_relative"], rel=1e-9)
    learnt = np.sqrt(np.mean((A @ network(r).theta - truth) ** 2))
    assert floor < learnt and learnt == pytest.approx(m["identification_error_rms_m"], rel=1e-9)
    assert m["identification_floor_relative"] < m["identification_error_relative"]
