"""Force-fight feedback: the LQ output-regulator solver, the design's margins and their check in the
nonlinear simulation, the chirp bandwidth, the static force-fight reduction."""

import json
import math

import control
import numpy as np
import pytest
from scipy.linalg import expm
from scipy.signal import butter, sosfiltfilt

from rigsim.controllers.design import lq_output
from rigsim.controllers.design.feedback import characteristic_scales, design, extended_plant
from rigsim.controllers.runtime.force_fight_pi import ForceFightPI
from rigsim.controllers.design.report import differential_channel
from rigsim.controllers.design.robustness import Loop, frequency_response, margins
from rigsim import load_rig, load_scenario, run
from rigsim.model.tuning import design_gains
from rigsim.base.errors import ScenarioError
from rigsim.model.linear import difference_model
from rigsim.controllers.settings import FeedbackSettings

RIG = load_rig()
SETTINGS = FeedbackSettings(enabled=True)


@pytest.fixture(scope="module")
def problem():
    """The rig's extended plant (Eq. 11) with the default weights (Eq. 13) and the design's scaling."""
    G = difference_model(RIG)
    Ge = extended_plant(G)
    A, B, C = (np.asarray(M, float) for M in (Ge.A, Ge.B, Ge.C))
    xs, us, ys = characteristic_scales(G, 1.0 / (2 * math.pi * RIG.cascade.position_bandwidth_Hz))
    Q = C.T @ np.diag([SETTINGS.rho_dynamic_per_N2, SETTINGS.rho_static_per_N2_s2]) @ C
    R = np.array([[SETTINGS.rho_effort_per_m2]])
    return dict(A=A, B=B, C=C, Q=Q, R=R, X=np.diag(xs ** 2), xs=xs, us=us, ys=ys)


def test_extended_plant_needs_a_search_for_a_stabilising_gain(problem):
    A, B, C = problem["A"], problem["B"], problem["C"]
    eig = np.linalg.eigvals(A)
    assert np.min(np.abs(eig)) < 1e-9  # the integrator of ∫ΔF: K = 0 does not stabilise
    K0 = lq_output.stabilising_gain(A, B, C)
    assert np.max(np.linalg.eigvals(A - B @ K0 @ C).real) < 0


def test_with_full_state_output_the_regulator_is_the_lqr(problem):
    A, B, Q, R, xs = problem["A"], problem["B"], problem["Q"], problem["R"], problem["xs"]
    n = A.shape[0]
    Q = Q + np.diag(1e-3 / xs ** 2)  # detectable through every state
    K_lqr, _, _ = control.lqr(A, B, Q, R)
    res = lq_output.solve(A, B, np.eye(n), Q, R, X=problem["X"], state_scale=xs, input_scale=[problem["us"]],
                          output_scale=xs)
    # compare in scaled coordinates, where every entry matters alike
    rel = np.linalg.norm((res.K - K_lqr) * xs) / np.linalg.norm(K_lqr * xs)
    assert rel < 1e-6


def test_output_regulator_satisfies_eq14_and_is_a_local_minimum(problem):
    p = problem
    res = lq_output.solve(p["A"], p["B"], p["C"], p["Q"], p["R"], X=p["X"], state_scale=p["xs"],
                          input_scale=[p["us"]], output_scale=p["ys"])
    assert max(res.residuals) < 1e-8
    # the residuals recomputed in physical coordinates, independently of the solver's scaling
    r = lq_output.residuals(p["A"], p["B"], p["C"], p["Q"], p["R"], p["X"], res.K, res.P, res.L)
    assert max(r) < 1e-6
    assert res.cost == pytest.approx(np.trace(res.P @ p["X"]), rel=1e-12)
    for i in range(2):
        for f in (1 - 1e-3, 1 + 1e-3, 1 - 1e-2, 1 + 1e-2):
            K = res.K.copy()
            K[0, i] *= f
            assert lq_output.cost(p["A"], p["B"], p["C"], p["Q"], p["R"], p["X"], K) > res.cost


def test_cost_equals_the_integrated_quadratic_cost_of_the_initial_responses(problem):
    """J = trace(P X) against a direct time integration of ∫ xᵀ(Q + CᵀKᵀRKC)x dt over x0 = X^½ e_i."""
    p = problem
    res = lq_output.solve(p["A"], p["B"], p["C"], p["Q"], p["R"], X=p["X"], state_scale=p["xs"],
                          input_scale=[p["us"]], output_scale=p["ys"])
    Ac = p["A"] - p["B"] @ res.K @ p["C"]
    W = p["Q"] + p["C"].T @ res.K.T @ p["R"] @ res.K @ p["C"]
    dt, T = 1e-5, 2.0
    chunk = 1000
    Phi = expm(Ac * dt)
    powers = np.empty((chunk,) + Ac.shape)  # Φ^0 .. Φ^(chunk-1), to propagate a chunk at once
    powers[0] = np.eye(len(Ac))
    for j in range(1, chunk):
        powers[j] = Phi @ powers[j - 1]
    Phi_chunk = Phi @ powers[-1]
    Xs = np.diag(p["xs"])  # columns: the initial states
    n_steps = int(T / dt)
    vals = []
    for _ in range(n_steps // chunk + 1):
        states = powers @ Xs
        vals.append(np.einsum("tij,ik,tkj->t", states, W, states))
        Xs = Phi_chunk @ Xs
    vals = np.concatenate(vals)[: n_steps + 1]
    # Simpson's rule
    J = dt / 3 * (vals[0] + vals[-1] + 4 * vals[1:-1:2].sum() + 2 * vals[2:-1:2].sum())
    assert J == pytest.approx(res.cost, rel=1e-4)


def test_no_stabilising_gain_is_a_clear_error():
    A = np.diag([1.0, -1.0])  # the unstable mode is not reachable from u
    B = np.array([[0.0], [1.0]])
    C = np.array([[0.0, 1.0]])
    with pytest.raises(lq_output.DesignError, match="no stabilising"):
        lq_output.solve(A, B, C, np.eye(2), [[1.0]])


def test_margins_agree_with_python_control_without_delay():
    d = design(RIG, SETTINGS)
    loop = Loop(d.plant, d.kp_m_per_N, d.ki_m_per_N_s, 0.0)
    m = margins(loop)
    L = control.tf([d.kp_m_per_N, d.ki_m_per_N_s], [1, 0]) * control.tf(d.plant)
    gm, pm, _, wpc, wgc, _ = control.stability_margins(L)
    assert m.gain_margin_dB == pytest.approx(20 * math.log10(gm), abs=0.01)
    assert m.phase_margin_deg == pytest.approx(pm, abs=0.01)
    assert m.gain_crossover_Hz == pytest.approx(wgc / (2 * math.pi), rel=1e-4)
    assert m.delay_margin_s == pytest.approx(math.radians(pm) / wgc, rel=1e-4)


def test_default_design_meets_the_margins_at_the_nominal_latency():
    d = design(RIG, SETTINGS)
    assert d.designed and d.kp_m_per_N > 0 and d.ki_m_per_N_s > 0
    assert np.max(d.closed_loop_poles.real) < 0  # stabilises the 9-state model + integrator
    m = margins(d.loop(RIG))
    assert m.stable
    assert m.gain_margin_dB >= 6.0
    assert m.phase_margin_deg >= 45.0
    # more delay, less margin (Fig. 4)
    m2 = margins(d.loop(RIG, bus_latency_s=3e-3))
    assert m2.phase_margin_deg < m.phase_margin_deg and m2.gain_margin_dB < m.gain_margin_dB


def test_force_fight_dynamics_do_not_depend_on_the_surface():
    """Eq. 9 holds without the surface held: the differential channel of the coupled rig is the same model."""
    w = 2 * np.pi * np.logspace(-1, 3, 200)
    g9 = frequency_response(difference_model(RIG), w)
    gains = design_gains(RIG)  # held: the cascade design itself uses J_s (reflected inertia)
    for rig in (RIG, load_rig({"surface": {"inertia_kg_m2": 16.0, "lever_arm_m": 0.09}})):
        g20 = frequency_response(differential_channel(rig, gains=gains), w)
        assert np.max(np.abs(g20 / g9 - 1)) < 1e-6


def _oscillation_ptp(result, t0, t1):
    t, ff = result.signals["time_s"], result.signals["force_fight/true_N"]
    w = (t >= t0) & (t < t1)
    return float(np.ptp(ff[w]))


def test_predicted_critical_delay_holds_in_the_nonlinear_rig():
    """Bus latencies on the rig's 0.5 ms grid either side of the predicted limit: decays below, grows above."""
    d = design(RIG, SETTINGS)
    crit = RIG.rates.bus_latency_s + margins(d.loop(RIG)).delay_margin_s
    grid = 1.0 / RIG.rates.rig_rate_Hz
    below = math.floor(crit / grid) * grid
    above = below + grid
    assert below < crit < above
    ptp = {}
    for lat in (below, above):
        # the linear model has no dry friction: the rig without it (friction lowers the chirp's bandwidth 6 %)
        sc = load_scenario("chirp", ["duration_s=1.6", f"rig.rates.bus_latency_s={lat}", "sensors.noise=false",
                                     "rig.ema.drivetrain.friction=false",
                                     "controllers.feedback.allow_unstable=true",
                                     'controllers.force_fight_reference={kind="step", time_s=0.1, after=1000.0}'])
        r = run(sc)
        ptp[lat] = (_oscillation_ptp(r, 0.35, 0.6), _oscillation_ptp(r, 1.35, 1.6))
    assert ptp[below][1] < 0.3 * ptp[below][0]  # decaying
    assert ptp[above][1] > 1.5 * ptp[above][0]  # growing


def test_chirp_bandwidth_matches_the_linear_model():
    # the linear model has no dry friction (with it the measured bandwidth is 43.0 Hz against 45.7 Hz: README)
    r = run(load_scenario("chirp", ["rig.ema.drivetrain.friction=false"]))
    m = r.metrics
    assert m["bandwidth_3db_measured_Hz"] == pytest.approx(m["bandwidth_3db_predicted_Hz"], rel=0.05)
    assert m["frequency_response_max_deviation_dB"] < 1.0
    # the PI works hardest near the bandwidth: the largest correction is the model's peak of
    # |C_PI/(1 + L)| x the chirp's amplitude over the swept band (433 µm at 38 Hz; not the 40 µm of
    # the static estimate 2 kN / k)
    d = design(RIG, r.scenario.controllers.feedback)
    ref = r.scenario.controllers.force_fight_reference
    w = 2 * math.pi * np.logspace(math.log10(ref.start_frequency_Hz), math.log10(ref.end_frequency_Hz), 2000)
    loop = d.loop(RIG)
    peak_m = ref.amplitude * np.max(np.abs(loop.controller(w) / (1 + loop.open_loop(w))))
    assert np.max(np.abs(r.signals["feedback/correction_m"])) == pytest.approx(peak_m, rel=0.05)
    assert m["feedback_correction_max_of_limit"] == pytest.approx(peak_m / 5e-4, rel=0.05)
    assert m["feedback_correction_at_limit_fraction"] == 0.0


@pytest.mark.slow  # three CLI processes, two of them designs (tens of seconds); the default tier refuses the same
# design in-process (test_an_unsafe_design_is_refused_from_its_record_with_the_same_message)
def test_a_design_unstable_at_the_rigs_latency_is_refused_by_design_and_run(cli, tmp_path):
    """ρ3 = 2e4 gives a PI with a phase margin of -2.4 deg at the rig's 1 ms latency: refused, not
    run to "completed" in a limit cycle, and `rigsim design` prints no bandwidth for it."""
    unsafe = ["--set", "controllers.feedback.rho_effort_per_m2=2e4"]
    res = cli("design", "uncompensated", *unsafe, "--out", str(tmp_path / "d"))
    assert res.returncode == 2 and "unstable" in res.stderr and "allow_unstable" in res.stderr
    assert "none (the loop is unstable)" in res.stdout and "WARNING: the force-fight loop is UNSTABLE" in res.stdout
    assert not (tmp_path / "d").exists()
    res = cli("run", "imperfections", *unsafe, "--set", "controllers.feedback.enabled=true", "--set", "duration_s=0.1",
              "--no-figures", "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and "controllers.feedback" in res.stderr and "phase margin -2.4 deg" in res.stderr
    assert not (tmp_path / "r").exists()
    # asked for explicitly, to study it: the report is written, with no bandwidth for the unstable loop
    res = cli("design", "uncompensated", *unsafe, "--set", "controllers.feedback.allow_unstable=true",
              "--out", str(tmp_path / "d"))
    assert res.returncode == 0, res.stderr
    metrics = json.loads((tmp_path / "d" / "design.json").read_text())["metrics"]
    assert metrics["feedback_stable"] is False and metrics["bandwidth_3db_predicted_Hz"] is None


def test_margins_below_the_minimum_are_a_warning_in_the_metrics_and_on_the_console(cli, tmp_path):
    """4 ms of bus latency: stable, but 2.78 dB and 22.1 deg, below the 6 dB / 45 deg rule."""
    sets = ["duration_s=0.2", "controllers.feedback.enabled=true", "rig.rates.bus_latency_s=4e-3"]
    m = run(load_scenario("imperfections", sets)).metrics
    assert m["feedback_stable"] is True
    assert [w.split(" is below")[0] for w in m["feedback_margin_warnings"]] == ["gain margin 2.78 dB",
                                                                               "phase margin 22.1 deg"]
    relaxed = run(load_scenario("imperfections", sets + ["controllers.feedback.min_gain_margin_dB=2",
                                                         "controllers.feedback.min_phase_margin_deg=20"])).metrics
    assert relaxed["feedback_margin_warnings"] == []
    res = cli("run", "imperfections", *[a for s in sets for a in ("--set", s)], "--no-figures", "--out", str(tmp_path / "r"))
    assert res.returncode == 0 and "warning: phase margin 22.1 deg is below the minimum" in res.stdout, res.stdout
    assert json.loads((tmp_path / "r" / "metrics.json").read_text())["feedback_margin_warnings"][1].startswith("phase")


def _static(result):
    """The quasi-static force fight: true ΔF low-passed at 1 Hz (zero phase), after the first second."""
    t, ff = result.signals["time_s"], result.signals["force_fight/true_N"]
    sos = butter(2, 1.0, fs=result.scenario.log_rate_Hz, output="sos")
    lp = sosfiltfilt(sos, ff)
    return float(np.sqrt(np.mean(lp[t > 1.0] ** 2)))


def test_feedback_removes_the_static_force_fight_of_the_imperfections_scenario():
    off = run(load_scenario("imperfections", ["duration_s=6"]))
    on = run(load_scenario("imperfections", ["duration_s=6", "controllers.feedback.enabled=true"]))
    assert _static(on) < 0.1 * _static(off)
    assert on.metrics["force_fight_rms_N"] < 0.1 * off.metrics["force_fight_rms_N"]
    # the correction stays inside its limit and the design metrics are reported
    assert np.max(np.abs(on.signals["feedback/correction_m"])) < on.scenario.controllers.feedback.correction_limit_m
    assert on.metrics["phase_margin_deg"] >= 45.0


def test_runtime_pi_clamps_without_windup():
    pi = ForceFightPI(1e-7, 1e-6, 5e-4, limit_m=1e-5)
    for _ in range(2000):  # 1 s of a 10 kN error: saturates
        u = pi.tick(10_000.0, 0.0)
    assert u == pytest.approx(1e-5)
    held = pi.integral_N_s
    assert held * 1e-6 <= 1e-5 + 1e-12  # the integrator stopped at the limit
    u = pi.tick(0.0, 0.0)  # error gone: output leaves the limit at once (no wound-up integral to unwind)
    assert u < 1e-5 + 1e-12 and u == pytest.approx(1e-6 * held)


def test_explicit_gains_replace_the_design_and_must_come_in_pairs():
    d = design(RIG, FeedbackSettings(enabled=True, proportional_gain_m_per_N=1e-7, integral_gain_m_per_N_s=1e-6))
    assert not d.designed and d.kp_m_per_N == 1e-7
    with pytest.raises(ScenarioError, match="controllers.feedback"):
        load_scenario("chirp", ["controllers.feedback.proportional_gain_m_per_N=1e-7"])


def test_design_command_writes_its_report(cli, tmp_path):
    res = cli("design", "--out", str(tmp_path / "d"))
    assert res.returncode == 0, res.stderr
    assert "phase margin" in res.stdout and "K_P" in res.stdout
    data = json.loads((tmp_path / "d" / "design.json").read_text())
    assert data["metrics"]["phase_margin_deg"] >= 45.0
    assert len(data["variation_table"]) == 16
    for f in ("nyquist.png", "closed_loop_bode.png", "design.txt"):
        assert (tmp_path / "d" / f).exists()


@pytest.mark.parametrize("n_steps", [20000, 1001, 7])
def test_step_state_peaks_equal_python_controls_step_response(n_steps):
    """The blockwise exact step response behind the design's state scales against control.step_response."""
    from rigsim.controllers.design.feedback import step_state_peaks

    G = difference_model(load_rig())
    t_end = 0.2
    resp = control.step_response(G * 1e-5, np.linspace(0.0, t_end, n_steps + 1), return_x=True)
    ref = np.abs(np.asarray(resp.states).reshape(G.nstates, -1)).max(axis=1)
    got = step_state_peaks(np.asarray(G.A), np.asarray(G.B)[:, 0] * 1e-5, t_end, n_steps)
    np.testing.assert_allclose(got, ref, rtol=1e-10)


def test_runs_report_how_hard_the_correction_limit_was_used():
    """A 1 µm correction limit against a 15 µm LVDT offset: the PI sits at its limit most of the run."""
    tight = run(load_scenario("imperfections", ["duration_s=0.5", "controllers.feedback.enabled=true",
                                                "controllers.feedback.correction_limit_m=1e-6"]))
    assert tight.metrics["feedback_correction_max_of_limit"] == pytest.approx(1.0)
    assert tight.metrics["feedback_correction_at_limit_fraction"] > 0.5
    free = run(load_scenario("imperfections", ["duration_s=0.5", "controllers.feedback.enabled=true"]))
    assert free.metrics["feedback_correction_at_limit_fraction"] == 0.0
    assert 0.0 < free.metrics["feedback_correction_max_of_limit"] < 1.0


def test_a_runs_design_is_read_back_from_its_record_without_python_control(tmp_path):
    """The design a run needs (gains, metrics, the refusal of an unsafe loop) is recorded by its inputs:
    a later process reads it back without importing python-control (seconds of imports), with
    the metrics the computation gives; another setting is another record."""
    import subprocess
    import sys

    from rigsim.controllers.design import design_cache

    sc = load_scenario("imperfections", ["controllers.feedback.enabled=true", "controllers.feedback.rho_effort_per_m2=1.3e7"])
    path = design_cache.feedback_path(sc.rig_parameters(), sc.controllers.feedback)
    path.unlink(missing_ok=True)
    computed = design_cache.run_design(sc.rig_parameters(), sc.controllers.feedback)
    assert path.exists()
    assert design_cache.run_design(sc.rig_parameters(), sc.controllers.feedback) == json.loads(path.read_text()) == computed
    d = design(sc.rig_parameters(), sc.controllers.feedback)
    assert computed["kp_m_per_N"] == d.kp_m_per_N and computed["ki_m_per_N_s"] == d.ki_m_per_N_s
    other = load_scenario("imperfections", ["controllers.feedback.enabled=true", "controllers.feedback.rho_effort_per_m2=1.4e7"])
    assert design_cache.feedback_path(other.rig_parameters(), other.controllers.feedback) != path
    code = ("import sys, json, rigsim\n"
            "from rigsim.simulation.simulator import Simulator\n"
            "sc = rigsim.load_scenario('imperfections', ['controllers.feedback.enabled=true', "
            "'controllers.feedback.rho_effort_per_m2=1.3e7', 'duration_s=0.02'])\n"
            "m = Simulator(sc).run().metrics\n"
            "print(json.dumps({'control': 'control' in sys.modules, 'kp': m['feedback_kp_m_per_N'], "
            "'gm': m['gain_margin_dB'], 'bw': m['bandwidth_3db_predicted_Hz']}))\n")
    out = json.loads(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                    timeout=300).stdout.strip().splitlines()[-1])
    assert out == {"control": False, "kp": d.kp_m_per_N, "gm": computed["metrics"]["gain_margin_dB"],
                   "bw": computed["metrics"]["bandwidth_3db_predicted_Hz"]}


def test_an_unsafe_design_is_refused_from_its_record_with_the_same_message():
    from rigsim.controllers.design import design_cache

    sc = load_scenario("uncompensated", ["controllers.feedback.enabled=true", "controllers.feedback.rho_effort_per_m2=2e4"])
    path = design_cache.feedback_path(sc.rig_parameters(), sc.controllers.feedback)
    path.unlink(missing_ok=True)
    messages = []
    for _ in range(2):  # computed, then read back
        with pytest.raises(lq_output.DesignError) as exc:
            design_cache.run_design(sc.rig_parameters(), sc.controllers.feedback)
        messages.append(str(exc.value))
    assert path.exists() and messages[0] == messages[1] and "phase margin -2.4 deg" in messages[0]
