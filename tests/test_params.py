"""Parameter set: validation, the beam spring element (Eq. 16), derived quantities."""

import math

import pytest
from pydantic import ValidationError

from rigsim.blocks import beam
from rigsim.model.params import load_rig

pytestmark = pytest.mark.blocks  # the block tier: kernels and models against closed forms, no simulation


def test_beam_formula_matches_192EI_over_l3():
    E, l, w, d = 210e9, 0.3, 0.1, 0.02
    I = w * d**3 / 12
    assert beam.beam_stiffness_N_per_m(E, l, w, d) == pytest.approx(192 * E * I / l**3, rel=1e-12)
    assert beam.beam_stiffness_N_per_m(E, l, w, d) == pytest.approx(16 * E * w * d**3 / l**3, rel=1e-12)


def test_beam_inverse_round_trip():
    d = beam.beam_depth_for_stiffness_m(1e8, 210e9, 0.3, 0.1)
    assert beam.beam_stiffness_N_per_m(210e9, 0.3, 0.1, d) == pytest.approx(1e8, rel=1e-12)
    assert 0.019 < d < 0.021  # 20.1 mm, as the default parameter file states


def test_attachment_from_beam_overrides_stiffness():
    rig = load_rig({"surface_attachment": {"beam": {"length_m": 0.3, "width_m": 0.1, "depth_m": 0.02}}})
    assert rig.surface_attachment.stiffness == pytest.approx(16 * 210e9 * 0.1 * 0.02**3 / 0.3**3)


def test_default_rig_is_self_consistent():
    rig = load_rig()
    # stall force = torque limit through gear and screw (about 45 kN ideal, 40 kN at 90 %)
    assert rig.ema.stall_force_N == pytest.approx(1.5 * 0.2 * 30 / (0.005 / (2 * math.pi * 4)), rel=1e-12)
    assert 40e3 < 0.9 * rig.ema.stall_force_N < 41e3
    # max speed within the voltage limit
    assert rig.ema.motor.torque_constant_V_s_per_rad * rig.ema.motor_speed_max_rad_s < rig.ema.motor.voltage_max_V
    assert rig.series_stiffness_N_per_m == pytest.approx(5e7)


@pytest.mark.parametrize("override, field", [
    ({"surface": {"inertia_kg_m2": -1.0}}, "inertia_kg_m2"),
    ({"ema": {"motor": {"resistance_ohm": 0.0}}}, "resistance_ohm"),
    ({"ema": {"motor": {"bogus": 1.0}}}, "bogus"),
    ({"surface_attachment": {"beam": {"length_m": 0.1, "width_m": 0.1, "depth_m": 0.05}}}, "depth_m"),
])
def test_non_physical_values_are_refused_naming_the_field(override, field):
    with pytest.raises(ValidationError) as exc:
        load_rig(override)
    assert field in str(exc.value)


def test_speed_beyond_voltage_limit_refused():
    with pytest.raises(ValidationError, match="back-EMF"):
        load_rig({"ema": {"drivetrain": {"rod_speed_max_m_s": 0.2}}})
