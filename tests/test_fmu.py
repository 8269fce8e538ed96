"""The rig as an FMI 2.0 co-simulation FMU (`rigsim fmu`, pythonfmu), simulated by fmpy — an FMI runtime
that is not rigsim's — against `rigsim.run` and the stepping API: the same samples, bit for bit."""

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
pytest.importorskip("pythonfmu")

from rigsim import Simulator, load_scenario, run  # noqa: E402

SETS = ["duration_s=1.0"]
STOP_S, STEP_S = 0.3, 1e-3  # a step is 2 rig ticks (2 kHz)


@pytest.fixture(scope="module")
def fmu(tmp_path_factory):
    from conftest import run_cli

    path = tmp_path_factory.mktemp("fmu") / "rig.fmu"
    res = run_cli("fmu", "imperfections", "--out", str(path), *[a for s in SETS for a in ("--set", s)])
    assert res.returncode == 0, res.stderr
    return path


def test_the_fmu_describes_the_rig(fmu):
    md = fmpy.read_model_description(str(fmu), validate=False)
    v = {x.name: x for x in md.modelVariables}
    assert md.fmiVersion == "2.0" and md.coSimulation is not None
    assert v["ema1_correction_m"].causality == "input" and v["ema2_correction_m"].causality == "input"
    for name in ("ema1_load_cell_N", "ema2_lvdt_position_m", "ema1_rod_position_m", "force_fight_N",
                 "force_fight_measured_N", "surface_deflection_rad"):
        assert v[name].causality == "output", name
    assert v["seed"].causality == "parameter" and v["seed"].start == "7"  # the scenario's seed


def test_fmpy_simulates_the_fmu_to_the_samples_of_rigsim_run(fmu):
    """No input: the FMU's true outputs at every 1 ms communication point are the logged samples of
    `rigsim.run` of the same scenario, bit for bit (the log row of that instant)."""
    res = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=STOP_S, step_size=STEP_S, output_interval=STEP_S,
                            validate=False, output=["time_s", "force_fight_N", "ema1_force_N", "ema2_rod_position_m",
                                                    "surface_deflection_rad"])
    ref = run(load_scenario("imperfections", ["duration_s=0.3"]))
    s = ref.signals
    assert len(res) == 301 and np.allclose(res["time"], res["time_s"], atol=1e-12)
    rows = np.rint(res["time_s"][1:] * 1000.0).astype(int) - 1  # the log's rows: 1 ms, 2 ms, ...
    np.testing.assert_allclose(s["time_s"][rows], res["time_s"][1:], rtol=0, atol=1e-15)
    for out, sig in (("force_fight_N", "force_fight/true_N"), ("ema1_force_N", "ema1/force_N"),
                     ("ema2_rod_position_m", "ema2/rod/position_m"), ("surface_deflection_rad", "surface/deflection_rad")):
        np.testing.assert_array_equal(res[out][1:], s[sig][rows], err_msg=out)
    assert np.abs(res["force_fight_N"]).max() > 500  # a real force fight, not zeros


def test_fmpy_with_corrections_in_matches_the_stepping_api(fmu):
    """Corrections per EMA as the FMU's inputs (an outside controller): the FMU's measured and true
    outputs equal the stepping API's `advance(2, correction_m)` with the same corrections."""
    t = np.arange(0.0, STOP_S + STEP_S / 2, STEP_S)
    c1 = 20e-6 * np.sin(2 * np.pi * 5 * t)
    signals = np.array(list(zip(t, c1, -c1)), dtype=[("time", float), ("ema1_correction_m", float),
                                                      ("ema2_correction_m", float)])
    outs = ["time_s", "ema1_load_cell_N", "ema2_load_cell_N", "ema1_lvdt_position_m", "force_fight_N",
            "force_fight_measured_N"]
    res = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=STOP_S, step_size=STEP_S, output_interval=STEP_S,
                            validate=False, input=signals, output=outs)
    sim = Simulator(load_scenario("imperfections", [f"duration_s={STOP_S + 0.0005}"]))
    inp = sim.reset()
    got = {k: [] for k in outs}

    def record(inp):
        plant = sim.plant_outputs()
        got["time_s"].append(inp["time_s"])
        got["ema1_load_cell_N"].append(inp["load_cell_force_N"][0])
        got["ema2_load_cell_N"].append(inp["load_cell_force_N"][1])
        got["ema1_lvdt_position_m"].append(inp["lvdt_position_m"][0])
        got["force_fight_N"].append(plant["force_fight_N"][0])
        got["force_fight_measured_N"].append(inp["load_cell_force_N"][0] - inp["load_cell_force_N"][1])

    record(inp)
    for k in range(len(t) - 1):
        record(sim.advance(2, correction_m=[c1[k], -c1[k]]))
    for name in outs:
        np.testing.assert_array_equal(res[name], np.array(got[name]), err_msg=name)
    # and the corrections acted: the force fight differs from the uncorrected run's
    plain = fmpy.simulate_fmu(str(fmu), start_time=0.0, stop_time=STOP_S, step_size=STEP_S, output_interval=STEP_S,
                              validate=False, output=["force_fight_N"])
    assert np.abs(plain["force_fight_N"] - res["force_fight_N"]).max() > 100


def test_a_step_that_is_not_whole_rig_ticks_fails_with_the_reason(fmu):
    said = []
    res = fmpy.simulate_fmu(str(fmu), stop_time=0.01, step_size=0.7e-3, output_interval=0.7e-3, validate=False,
                            debug_logging=True, logger=lambda *a: said.append(a[-1].decode()))
    assert len(res) <= 2  # the master stops at the refused step
    assert any("is not a whole number of rig ticks (0.0005 s)" in m for m in said), said
