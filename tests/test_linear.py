"""Linear models against the paper (Eq. 10), against each other, and against the nonlinear simulation."""

import control
import numpy as np
import pytest

from rigsim.model import linear
from rigsim import load_scenario, run
from rigsim.model.params import load_rig


@pytest.fixture(scope="module")
def rig():
    return load_rig()


def test_difference_model_static_gain_is_eq10_and_it_is_controllable_observable(rig):
    G = linear.difference_model(rig)
    assert G.nstates == 9
    assert control.dcgain(G) == pytest.approx(rig.series_stiffness_N_per_m, rel=1e-9)
    assert np.all(np.linalg.eigvals(G.A).real < 0)
    assert linear.is_controllable(G) and linear.is_observable(G)


def test_uncontrollable_system_is_detected():
    sys = control.ss(np.diag([-1.0, -2.0]), [[1.0], [0.0]], [[1.0, 1.0]], [[0.0]])
    assert not linear.is_controllable(sys) and linear.is_observable(sys)


def test_rig_model_antisymmetric_input_is_the_difference_model(rig):
    """Δδ = 0 holds exactly for antisymmetric references: ΔF/Δx* of the coupled rig = Eq. 9 model."""
    R = linear.rig_model(rig)
    G = linear.difference_model(rig)
    w = np.logspace(-1, 3.5, 60)
    # u1 = +Δ/2, u2 = -Δ/2 -> ΔF = F1 - F2
    h_r = control.frequency_response(R, w)
    fr = np.asarray(h_r.frdata)
    dF = 0.5 * (fr[0, 0] - fr[0, 1] - fr[1, 0] + fr[1, 1])
    np.testing.assert_allclose(dF, np.asarray(control.frequency_response(G, w).frdata)[0, 0], rtol=1e-6)
    dcg = control.dcgain(R)
    assert dcg[0, 2] == pytest.approx(-1.0 / (2 * rig.surface.lever_arm_m), rel=1e-9)  # F per T_h
    assert dcg[2, 0] == pytest.approx(1.0, rel=1e-9)  # position loop has no static error


def test_small_step_in_position_difference_matches_the_9_state_model(rig, tmp_path):
    """ΔF response to a 10 µm step in Δx*_rod: simulation vs Eq. 9 model, RMS error < 3 % of final value."""
    t0, dx = 0.05, 10e-6
    sc = load_scenario("uncompensated", ["sensors.noise=false", "sensors.quantization=false", "duration_s=0.6",
                                         "imperfections.ema1.lvdt_offset_m=0.0",
                                         "rig.ema.drivetrain.friction=false"])  # Eq. 9 has no dry friction
    sc = sc.model_copy(update={"position": _const(0.0), "hinge_moment": _const(0.0),
                               "position_difference": _step(t0, dx)})
    res = run(sc)
    t = res.time_s
    sim = res.signals["force_fight/true_N"]
    G = linear.difference_model(rig)
    resp = control.forced_response(G, T=t, U=np.where(t >= t0, dx, 0.0))
    model = np.asarray(resp.outputs).ravel()
    final = control.dcgain(G) * dx
    err = np.sqrt(np.mean((sim - model) ** 2)) / abs(final)
    print(f'ΔF step: RMS error {100 * err:.2f} % of final value')
    assert err < 0.03, err
    assert sim[-1] == pytest.approx(final, rel=0.02)


def test_common_position_step_matches_the_rig_model(rig):
    """Single-EMA position step response (both EMAs commanded together): RMS error < 3 % of the step."""
    t0, step = 0.05, 1e-3
    sc = load_scenario("uncompensated", ["sensors.noise=false", "sensors.quantization=false", "duration_s=0.8",
                                         "imperfections.ema1.lvdt_offset_m=0.0"])
    sc = sc.model_copy(update={"position": _step(t0, step), "hinge_moment": _const(0.0)})
    res = run(sc)
    t = res.time_s
    R = linear.rig_model(rig)
    u = np.where(t >= t0, step, 0.0)
    resp = control.forced_response(R, T=t, U=np.vstack([u, u, 0 * u]))
    for k, sig in ((2, "ema1/rod/position_m"), (3, "ema2/rod/position_m")):
        err = np.sqrt(np.mean((res.signals[sig] - np.asarray(resp.outputs)[k]) ** 2)) / step
        print(f'{sig} step: RMS error {100 * err:.2f} % of the step')
        assert err < 0.03, (sig, err)


def _const(v):
    from rigsim.model.trajectory import Constant

    return Constant(value=v)


def _step(t, v):
    from rigsim.model.trajectory import Step

    return Step(kind="step", time_s=t, after=v)
