"""The equilibrium start (rigsim/equilibrium.py): a run begins at the static state of its t = 0 references.

Checked against what a static rig must show: no force fight without imperfections, the closed-form
static force distribution (rigsim.model.truth.static_forces_N, Eq. 10) with them, and nothing moving while
the references hold still; and against the start at rest (``start = "rest"``), which does not have
these properties.
"""

import numpy as np
import pytest

from rigsim import load_scenario, run
from rigsim.model import truth
from rigsim.base.errors import ScenarioError

HOLD = ["duration_s=0.2", "sensors.noise=false", "position={kind=\"constant\", value=0.01}",
        "hinge_moment={kind=\"constant\", value=1200.0}"]


def _run(*sets, start="equilibrium", name="uncompensated"):
    return run(load_scenario(name, list(HOLD) + list(sets) + [f"start=\"{start}\""]))


def test_a_rig_without_imperfections_starts_and_stays_without_force_fight():
    r = _run("imperfections.ema1.lvdt_offset_m=0", "position={kind=\"constant\", value=0.0}")  # links straight
    f1, f2 = r.signals["ema1/force_N"], r.signals["ema2/force_N"]
    load = 1200.0 / r.rig.surface.lever_arm_m / 2.0
    # the hinge moment is shared from the first sample on (compression + : T_h > 0 pulls the rods)
    np.testing.assert_allclose([f1[0], f2[0]], [-load, -load], rtol=2e-3)
    assert np.max(np.abs(r.signals["force_fight/true_N"])) < 0.5  # N: only the LVDT's quantisation
    for e in ("ema1", "ema2"):
        x = r.signals[f"{e}/rod/position_m"]
        assert np.ptp(x) < 2e-6  # the LVDT's resolution: nothing moves
    rest = _run("imperfections.ema1.lvdt_offset_m=0", start="rest")
    assert abs(rest.signals["ema1/force_N"][0]) < 0.1 * load  # the start at rest: unloaded, then a transient


@pytest.mark.parametrize("sets", [
    ["imperfections.ema1.lvdt_offset_m=20e-6"],
    ["imperfections.ema1.lvdt_offset_m=15e-6", "imperfections.ema2.lvdt_gain_error=-3e-4",
     "imperfections.ema1.surface_stiffness_scale=1.05", "imperfections.ema2.structure_stiffness_scale=0.95"],
    ["imperfections.ema1.lvdt_offset_m=0", "imperfections.ema2.surface_clearance_m=50e-6",
     "imperfections.ema1.lvdt_gain_error=5e-4"],
], ids=["offset", "offset_gain_stiffness", "clearance_under_load"])
def test_the_first_sample_holds_the_closed_form_static_forces(sets):
    r = _run(*sets)
    sc = r.scenario
    imps = {e: sc.imperfections.of(e) for e in r.builds}
    expect = truth.static_forces_N(0.01, 1200.0, imps, r.builds, r.rig)
    got = np.array([r.signals[f"{e}/force_N"][0] for e in r.builds])
    np.testing.assert_allclose(got, expect, rtol=5e-3, atol=2.0)
    ff = r.signals["force_fight/true_N"]
    assert np.ptp(ff) < 0.01 * max(abs(ff[0]), 100.0)  # held: no start transient


def test_resolver_feedback_with_lead_error_and_three_emas_start_at_rest():
    r = run(load_scenario("triplex", ["duration_s=0.1", "stages=[]", "sensors.noise=false",
                                      "rig.sensors.position_feedback=\"resolver\"",
                                      "imperfections.ema2.lead_error_per_m=5e-4",
                                      "imperfections.ema3.lead_error_periodic_m=2e-6",
                                      "position={kind=\"constant\", value=-0.02}",
                                      "hinge_moment={kind=\"constant\", value=1000.0}"]))
    speeds = np.array([r.signals[f"{e}/motor/speed_rad_s"] for e in r.builds])
    assert np.max(np.abs(speeds)) < 0.01  # rad/s (2 µm/s of rod): the rotors hold
    for e in r.builds:
        assert abs(r.signals[f"{e}/motor/current_q_A"][0]) > 0.1  # each carries its share of the load


def test_a_reference_moving_at_t0_is_the_transient_that_remains():
    """A stroke sine from 0 starts at 50 mm/s: the rig starts at rest and has to catch up, a physical
    transient the equilibrium does not remove; the shipped scenarios start it at its crest (zero speed)."""
    base = ["duration_s=0.3", "stages=[]", "sensors.noise=false", "controllers.grnn.enabled=false",
            "controllers.feedback.enabled=false", "imperfections.ema1.surface_clearance_m=0",
            "hinge_moment={kind=\"constant\", value=0.0}"]
    moving = run(load_scenario("learning_trajectory", base + ["position.phase_deg=0.0"]))
    still = run(load_scenario("learning_trajectory", base + ["position.phase_deg=90.0"]))  # as shipped
    dev = lambda r: np.ptp(r.signals["force_fight/true_N"][:100])  # first 0.1 s
    assert dev(still) < 0.05 * dev(moving)


def test_an_impossible_equilibrium_is_a_clear_error():
    # a hinge moment beyond what the load cylinders can apply still has an equilibrium (they saturate);
    # a rod reference outside the end stops does not have one inside them: refused before that
    with pytest.raises(ScenarioError, match="stroke"):
        _run("position={kind=\"constant\", value=0.06}")


@pytest.mark.parametrize("name, sets", [
    ("imperfections", ["controllers.feedback.enabled=true"]),
    ("triplex", ["stages=[]", "controllers.feedback.enabled=true"]),
])
def test_the_feedback_starts_holding_the_static_mismatch(name, sets):
    """With the integrating PI on, the equilibrium is the compensated one: the measured force fight on its
    reference from the first sample (the true one then differs by the load cells' offsets and gain errors
    only), the PI's integral holding the correction — against the uncompensated start, which begins at
    the full static force fight (Eq. 10) and leaves the PI to take it down."""
    base = ["duration_s=0.05", "sensors.noise=false", "hinge_moment={kind=\"constant\", value=800.0}"]
    r = run(load_scenario(name, base + sets))
    zm = r.signals["force_fight/measured_N"]
    assert abs(zm[0]) < 2.0  # N (quantisation; against hundreds uncompensated)
    assert abs(r.signals["feedback/correction_m"][0]) > 1e-6  # it holds a correction of micrometres
    off = run(load_scenario(name, base + [s.replace("enabled=true", "enabled=false") for s in sets]))
    assert abs(off.signals["force_fight/measured_N"][0]) > 50.0 * max(abs(zm[0]), 1.0)


def test_a_trained_network_without_feedback_starts_with_its_correction_in_the_equilibrium():
    """No integrating controller: the network's static correction at the start state, iterated with the
    rig to a fixed point, is in the equilibrium — the first tick's correction moves nothing."""
    from rigsim import Simulator

    sc = load_scenario("learning_trajectory", ["duration_s=0.05", "stages=[]", "sensors.noise=false",
                                               "controllers.feedback.enabled=false",
                                               "controllers.grnn.learning=false"])
    n = Simulator(sc).controllers[-1].net.n_neurons
    w = np.full(n, 20e-6)  # a trained network: 20 µm everywhere
    r = Simulator(sc, handover={"feedforward": w}).run()
    ref = Simulator(sc).run()
    x = lambda res: res.signals["ema1/rod/position_m"] - res.signals["ema2/rod/position_m"]
    dx = x(r) - x(ref)
    assert abs(dx[0]) > 15e-6  # the correction is in the start state (−20 µm between the rods)
    assert np.ptp(dx) < 0.5e-6  # and nothing moves when the first ticks apply it


def test_a_saturated_motor_starts_with_the_current_its_torque_needs():
    """Saturation on (10 % k_t lost at 30 A): the start current makes the equilibrium torque with the
    saturated k_t, so that nothing moves at a hold without friction either."""
    r = run(load_scenario("uncompensated", list(HOLD) + [
        "hinge_moment={kind=\"constant\", value=8400.0}", "rig.ema.motor.torque_constant_drop_at_max=0.1",
        "rig.ema.drivetrain.friction=false", "imperfections.ema1.lvdt_offset_m=0"]))
    i = r.signals["ema1/motor/current_q_A"]
    assert abs(i[0]) > 21.0  # beyond the knee
    assert np.ptp(i) < 0.01 * abs(i[0])  # held: the equilibrium's current is the right one
