"""The dry friction in the design model: its describing function against an independent harmonic
analysis of the plant's own friction law, the quasi-linear loop against the nonlinear rig's chirp, and
the design that uses it."""

import math

import numpy as np
import pytest

from rigsim import load_scenario, run
from rigsim.blocks.drivetrain import DRIVETRAIN_PARAMETERS, friction_torque_N_m
from rigsim.controllers.design.feedback import design, run_outcome
from rigsim.model.linear import friction_viscous_equivalent_N_m_s_per_rad
from rigsim.simulation.derivation import friction_losses


@pytest.mark.parametrize("load_N", [0.0, 8333.0, -4000.0])
def test_the_describing_function_is_the_first_harmonic_of_the_plants_friction_law(load_N):
    """A rotor at ω(t) = A·sin(Ωt) above the stiction speed under a steady rod load F_0, the motor
    holding the load and moving: the friction law of the plant (rigsim.blocks.drivetrain, driving while
    the motor's torque and the speed agree) gives a torque whose Fourier coefficient in phase with the
    speed, over A, is b_eq."""
    rig = load_scenario("chirp").rig_parameters()
    dr = rig.ema.drivetrain
    coulomb, drive, back = friction_losses(dr)
    p = DRIVETRAIN_PARAMETERS.pack(
        ratio_m_per_rad=dr.ratio_m_per_rad, gearbox_stiffness_N_per_m=dr.stiffness_N_per_m, lead_error_per_m=0.0,
        lead_error_periodic_m=0.0, lead_wavenumber_rad_per_m=1.0, link_stiffness_N_per_m=0.0, link_damping_N_s_per_m=0.0,
        link_low_m=0.0, link_high_m=0.0, friction_on=1, coulomb_torque_N_m=coulomb, drive_loss=drive, back_loss=back,
        stiction_ratio=dr.stiction_ratio, stiction_speed_rad_s=0.0)[0]
    A = 25.0
    phase = np.linspace(0.0, 2.0 * np.pi, 200_001)[:-1]
    w = A * np.sin(phase)
    # the motor's torque holds the load (r·F_0 against the screw: compression pushes the rod in)
    torque = dr.ratio_m_per_rad * load_N
    tf = np.array([-np.sign(x) * friction_torque_N_m(p, torque, x, load_N) for x in w])
    first = 2.0 * np.mean(tf * np.sin(phase))  # the in-phase Fourier coefficient
    assert -first / A == pytest.approx(float(friction_viscous_equivalent_N_m_s_per_rad(rig, A, load_N)), rel=1e-4)


@pytest.mark.parametrize("sets", [pytest.param(("duration_s=11.0", "controllers.force_fight_reference.duration_s=10.0"),
                                               id="faster-sweep"),
                                  pytest.param((), id="shipped", marks=pytest.mark.slow)])
def test_the_quasi_linear_loop_predicts_the_chirp_of_the_rig_with_friction(sets):
    """The nonlinear rig's chirp (dry friction on): the loop with the friction's describing function at
    the chirp's amplitude and load predicts its -3 dB bandwidth within 2 % and its frequency response
    within 0.5 dB up to it, where the frictionless model of Eq. 9 is off by more than 5 % and 1 dB."""
    m = run(load_scenario("chirp", list(sets))).metrics
    measured = m["bandwidth_3db_measured_Hz"]
    assert abs(m["bandwidth_3db_predicted_with_friction_Hz"] - measured) < 0.02 * measured
    assert m["frequency_response_max_deviation_with_friction_dB"] < 0.5
    assert abs(m["bandwidth_3db_predicted_Hz"] - measured) > 0.05 * measured
    assert m["frequency_response_max_deviation_dB"] > 1.0


def test_a_design_with_the_friction_term_holds_its_bandwidth_on_the_rig_it_models():
    """friction_in_design: the LQ design on the plant with b_eq at its own bandwidth (iterated to a fixed
    point): its linear bandwidth is the quasi-linear loop's at the operating point, its gains differ
    from the frictionless design's, and the margins with and without the friction term are reported
    for both designs (friction adds damping: more margin)."""
    sc = load_scenario("chirp")
    rig, st = sc.rig_parameters(), sc.controllers.feedback
    plain = run_outcome(rig, st)[2]
    aware_settings = st.model_copy(update={"friction_in_design": True})
    d = design(rig, aware_settings)
    aware = run_outcome(rig, aware_settings)[2]
    assert d.kp_m_per_N != pytest.approx(plain["feedback_kp_m_per_N"], rel=1e-3)
    assert aware["bandwidth_3db_predicted_Hz"] == pytest.approx(aware["bandwidth_3db_predicted_with_friction_Hz"],
                                                                rel=1e-3)
    for m in (plain, aware):
        assert m["gain_margin_with_friction_dB"] > m["gain_margin_without_friction_dB"]
        assert m["phase_margin_with_friction_deg"] > m["phase_margin_without_friction_deg"]
    assert plain["gain_margin_without_friction_dB"] == pytest.approx(plain["gain_margin_dB"], rel=1e-12)
    # a rig without dry friction has no friction term
    frictionless = rig.model_copy(update={"ema": rig.ema.model_copy(update={
        "drivetrain": rig.ema.drivetrain.model_copy(update={"friction": False})})})
    assert math.isnan(run_outcome(frictionless, st)[2]["bandwidth_3db_predicted_with_friction_Hz"])
