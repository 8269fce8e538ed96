"""Ball-screw lead error and the choice of position feedback (LVDT or resolver), against the truth model."""

import numpy as np
import pytest

from rigsim import load_rig, load_scenario, run
from rigsim.model.linear import difference_model


def _static(feedback: str, position_m: float):
    sc = load_scenario("uncompensated", [
        "duration_s=1.5", "sensors.noise=false", f'rig.sensors.position_feedback="{feedback}"',
        f'position={{kind="constant", value={position_m}}}',
        "imperfections.ema1={lead_error_per_m=5e-4, lead_error_periodic_m=2e-6}",
        "imperfections.ema2={gearbox_stiffness_scale=1.1}"])
    r = run(sc)
    w = r.time_s > 1.2
    return r, float(np.mean(r.signals["force_fight/true_N"][w])), float(np.mean(r.signals["truth/static_force_fight_N"][w]))


@pytest.mark.parametrize("x", [0.0213, -0.0342])
def test_resolver_feedback_lead_error_and_gearbox_compliance_reach_the_output(x):
    r, sim, truth = _static("resolver", x)
    # the lead error (linear + once per turn) and EMA 2's stiffer gearbox under the 5 kN load
    e = 5e-4 * x + 2e-6 * np.sin(2 * np.pi * x / r.rig.ema.drivetrain.screw_lead_m)
    assert abs(truth) > 300.0 and abs(e) > 5e-6
    assert sim == pytest.approx(truth, rel=0.02)
    # the resolver angle is logged, and r * angle is the nut travel the loop holds at x
    ang = r.signals["ema1/motor/angle_rad"][-1]
    assert r.rig.ema.drivetrain.ratio_m_per_rad * ang == pytest.approx(x, abs=2e-6)


def test_lvdt_feedback_keeps_the_lead_error_inside_the_loop():
    _, sim_lvdt, truth_lvdt = _static("lvdt", 0.0213)
    _, sim_res, _ = _static("resolver", 0.0213)
    assert truth_lvdt == 0.0
    assert abs(sim_lvdt) < 0.02 * abs(sim_res)


def test_resolver_feedback_puts_the_gearbox_in_the_force_fight_stiffness():
    rig = load_rig({"sensors": {"position_feedback": "resolver"}})
    k = 1.0 / (1.0 / rig.series_stiffness_N_per_m + 1.0 / rig.ema.drivetrain.stiffness_N_per_m)
    assert float(np.squeeze(difference_model(rig).dcgain())) == pytest.approx(k, rel=1e-9)
    assert float(np.squeeze(difference_model(load_rig()).dcgain())) == pytest.approx(rig.series_stiffness_N_per_m, rel=1e-9)
