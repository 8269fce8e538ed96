"""Each block's parameters of one EMA, derived alone from the rig and its imperfections
(rigsim.simulation.derivation): every field the right parameter, scaled by the right factor, and every
record field filled (a block record packs them by name and refuses a missing one)."""

import math

import numpy as np
import pytest

from rigsim.blocks.cascade import CASCADE_PARAMETERS
from rigsim.blocks.drivetrain import DRIVETRAIN_PARAMETERS
from rigsim.blocks.motor import PMSM_PARAMETERS
from rigsim.blocks.sensors import ECU_NOISE, RIG_NOISE, SENSOR_PARAMETERS
from rigsim.model.imperfections import EmaImperfections
from rigsim.model.params import load_rig
from rigsim.model.tuning import design_gains
from rigsim.simulation import derivation

pytestmark = pytest.mark.blocks  # the block tier: kernels and models against closed forms, no simulation

RIG = load_rig()
IMP = EmaImperfections(lvdt_offset_m=2e-5, lvdt_gain_error=0.01, load_cell_offset_N=30.0, load_cell_gain_error=-0.02,
                       resistance_scale=1.1, inductance_scale=0.9, torque_constant_scale=1.05, friction_scale=1.5,
                       control_gain_scale=0.8, surface_stiffness_scale=0.7, structure_clearance_m=1e-4)
DT = 1e-4


def test_the_sensor_row_carries_this_emas_sensor_errors_and_the_filter_of_one_step():
    row = derivation.sensor_row(RIG, IMP, DT, quantization=True)
    assert SENSOR_PARAMETERS.pack(**row)  # every field, by name
    assert row["lvdt_gain"] == 1.01 and row["lvdt_offset_m"] == 2e-5
    assert row["load_cell_gain"] == 0.98 and row["load_cell_offset_N"] == 30.0
    assert row["lvdt_resolution_m"] == RIG.sensors.lvdt_resolution_m > 0
    assert derivation.sensor_row(RIG, IMP, DT, quantization=False)["lvdt_resolution_m"] == 0.0
    # first-order filter: alpha = 1 - exp(-2 pi f_c dt)
    assert row["load_cell_alpha"] == pytest.approx(1 - math.exp(-2 * math.pi * RIG.sensors.load_cell_bandwidth_Hz * DT),
                                                   rel=1e-15)


def test_the_drivetrain_row_scales_dry_friction_and_keeps_the_model_stiffnesses():
    row = derivation.drivetrain_row(RIG, IMP, gearbox_stiffness_N_per_m=3e8, link_stiffness_N_per_m=4e7,
                                    link_damping_N_s_per_m=10.0, link_low_m=-5e-5, link_high_m=5e-5)
    assert DRIVETRAIN_PARAMETERS.pack(**row)
    dr = RIG.ema.drivetrain
    assert row["coulomb_torque_N_m"] == pytest.approx(1.5 * dr.coulomb_torque_N_m, rel=1e-15)
    assert row["drive_loss"] == pytest.approx(1.5 * (1 / dr.driving_efficiency - 1), rel=1e-15)
    assert row["back_loss"] == pytest.approx(1.5 * (1 - dr.backdriving_efficiency), rel=1e-15)
    assert row["friction_on"] == int(dr.friction)
    assert (row["gearbox_stiffness_N_per_m"], row["link_low_m"], row["link_high_m"]) == (3e8, -5e-5, 5e-5)
    assert row["lead_wavenumber_rad_per_m"] == pytest.approx(2 * math.pi / dr.screw_lead_m)
    off = derivation.drivetrain_row(RIG, IMP.model_copy(update={"friction_scale": 0.0}), gearbox_stiffness_N_per_m=1.0,
                                    link_stiffness_N_per_m=1.0, link_damping_N_s_per_m=0.0, link_low_m=0.0,
                                    link_high_m=0.0)
    assert off["friction_on"] == 0 and off["coulomb_torque_N_m"] == 0.0


def test_the_motor_row_scales_r_l_and_kt_and_gives_the_exact_decay_of_one_step():
    row = derivation.motor_row(RIG, IMP, DT)
    assert PMSM_PARAMETERS.pack(**row)
    mot = RIG.ema.motor
    R, L, kt = 1.1 * mot.resistance_ohm, 0.9 * mot.inductance_q_H, 1.05 * mot.torque_constant_V_s_per_rad
    assert (row["resistance_ohm"], row["inductance_H"]) == pytest.approx((R, L), rel=1e-15)
    assert row["torque_per_amp_N_m_per_A"] == pytest.approx(1.5 * kt, rel=1e-15)  # Eq. 3, amplitude-invariant
    assert row["decay"] == pytest.approx(math.exp(-DT * R / L), rel=1e-14)  # the exact L/R step
    assert row["flux_Wb"] == pytest.approx(kt / mot.pole_pairs, rel=1e-15)


def test_the_cascade_row_scales_the_nominal_gains_by_the_tuning_mismatch():
    gains = design_gains(RIG)
    row = derivation.cascade_row(RIG, IMP, gains, ecu_period_s=5 * DT)
    assert CASCADE_PARAMETERS.pack(**row)
    assert row["speed_p_A_s_per_rad"] == pytest.approx(0.8 * gains.speed_p_A_s_per_rad, rel=1e-15)
    assert row["current_i_V_per_A_s"] == pytest.approx(0.8 * gains.current_i_V_per_A_s, rel=1e-15)
    assert row["ecu_period_s"] == 5 * DT and row["current_max_A"] == RIG.ema.motor.current_max_A


def test_the_build_scales_this_emas_stiffnesses_and_carries_its_clearances():
    nominal = derivation.ema_build(RIG, EmaImperfections())
    b = derivation.ema_build(RIG, IMP)
    assert b.surface_stiffness_N_per_m == pytest.approx(0.7 * nominal.surface_stiffness_N_per_m, rel=1e-15)
    assert b.structure_stiffness_N_per_m == nominal.structure_stiffness_N_per_m
    assert (b.structure_clearance_m, b.surface_clearance_m) == (1e-4, 0.0)


def test_every_noise_channel_has_its_own_sigma_in_the_channels_order():
    rig = RIG.model_copy(update={"sensors": RIG.sensors.model_copy(update={
        "lvdt_noise_m": 1.0, "load_cell_noise_N": 2.0, "resolver_speed_noise_rad_s": 3.0, "current_noise_A": 4.0})})
    np.testing.assert_array_equal(derivation.noise_sigmas(RIG_NOISE, rig), [1.0, 2.0])
    np.testing.assert_array_equal(derivation.noise_sigmas(ECU_NOISE, rig), [3.0, 4.0, 4.0])
    np.testing.assert_array_equal(derivation.noise_sigmas(tuple(reversed(ECU_NOISE)), rig), [4.0, 4.0, 3.0])
