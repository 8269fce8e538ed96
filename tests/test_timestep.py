"""The physics step resolves the model: halving it changes the force-fight figures by < 1 %."""

import pytest

from rigsim import load_scenario, run


def test_halving_the_physics_step_changes_force_fight_by_less_than_1_percent():
    sc = load_scenario("uncompensated")
    coarse = run(sc)
    fine = run(sc, physics_step_s=sc.rig_parameters().rates.physics_step_s / 2)
    for key in ("force_fight_rms_N", "force_fight_max_abs_N"):
        assert fine.metrics[key] == pytest.approx(coarse.metrics[key], rel=0.01), key
