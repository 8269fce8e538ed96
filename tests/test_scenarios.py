"""Scenario files and the CLI: every shipped scenario runs, bad input is refused clearly, determinism."""

import json
import re
import math

import jsonschema
import numpy as np
import pytest
from conftest import run_cli

from rigsim import load_scenario, run
from rigsim.base.errors import ScenarioError
from rigsim.simulation.metrics import metric_catalogue
from rigsim.simulation.scenario import shipped_scenarios


# the staged scenarios whose figures are those of another (the same figure functions): run without in the
# default tier, to keep it short (each GRNN stage's figures take long even for 50 ms of data); the slow
# tier runs them with their figures (test_staged_scenarios_draw_their_figures_through_the_cli)
FIGURES_ELSEWHERE = {"artificial_backlash", "friction_reversal", "grnn_speed_input", "imperfections_compensated",
                     "triplex"}


# the default tier runs the uncompensated scenario through the CLI (its staged and controlled cousins run
# in-process in test_regression and test_grnn); the slow tier runs every shipped one (seconds to tens of seconds each)
@pytest.mark.parametrize("name", [n if n == "uncompensated" else pytest.param(n, marks=pytest.mark.slow)
                                  for n in shipped_scenarios()])
def test_every_shipped_scenario_runs_through_the_cli(name, tmp_path):
    out = tmp_path / name
    figures = name not in FIGURES_ELSEWHERE
    # 50 ms, or past the last fault's onset by as much (a fault must apply within the run)
    duration = max([0.0] + [f.onset_s for f in load_scenario(name).faults]) + 0.05
    res = run_cli("run", name, "--out", str(out), "--set", f"duration_s={duration:g}",
                  *([] if figures else ["--no-figures"]))
    assert res.returncode == 0, res.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "completed"
    # metrics.json against the JSON Schema the folder holds (single and staged runs alike)
    jsonschema.validate(metrics, json.loads((out / "metrics.schema.json").read_text()))
    stages = load_scenario(name).stages
    folders = [out / st.name for st in stages] if stages else [out]
    for folder in folders:
        m = json.loads((folder / "metrics.json").read_text())
        assert m["duration_s"] == pytest.approx(duration, abs=2e-3)
        # metrics.json holds exactly the documented metrics (rigsim metrics), the chirp's H1 ones only for a chirp
        documented = {d.name for d in metric_catalogue(load_scenario(folder / "scenario.toml"))}
        assert set(m) - {"not_computed"} <= documented, set(m) - documented
        assert documented - set(m) <= {"bandwidth_3db_measured_Hz", "frequency_response_max_deviation_dB",
                                       "frequency_response_max_deviation_with_friction_dB"}
        for f in ("scenario.toml", "rig.toml", "model.xml", "signals.npz") + (
                ("force_fight.png", "positions.png", "hinge_moment.png") if figures else ()):
            assert (folder / f).exists(), f
        # the resolved scenario written to the folder runs again and is itself valid
        assert load_scenario(folder / "scenario.toml").duration_s == pytest.approx(duration)
    if name == "learning_trajectory":  # Fig. 14's comparison of the stages, Fig. 11/6's inputs of the network
        assert (out / "stages_force_fight.png").exists() and (out / "learn" / "grnn_inputs.png").exists()
    assert not list(tmp_path.glob(".*partial*"))


BAD = {
    "unknown_key.toml": ('name = "x"\nduration_s = 1.0\nbogus_field = 3\n', "bogus_field"),
    "negative_duration.toml": ('name = "x"\nduration_s = -1.0\n', "duration_s"),
    "bad_trajectory.toml": ('name = "x"\nduration_s = 1.0\n[position]\nkind = "sine"\namplitude = 0.01\n',
                            "position.frequency_Hz"),
    "bad_rig.toml": ('name = "x"\nduration_s = 1.0\n[rig.surface]\ninertia_kg_m2 = 0.0\n',
                     "rig.surface.inertia_kg_m2"),
    "bad_imperfection.toml": ('name = "x"\nduration_s = 1.0\n[imperfections.ema2]\nsurface_clearance_m = -1e-4\n',
                              "imperfections.ema2.surface_clearance_m"),
    "not_toml.toml": ('name = "x\nduration_s = \n', "not valid TOML"),
}


@pytest.mark.parametrize("fname", sorted(BAD))
def test_bad_scenario_files_exit_2_naming_the_field(fname, cli, tmp_path):
    text, expected = BAD[fname]
    path = tmp_path / fname
    path.write_text(text)
    out = tmp_path / "out"
    res = cli("run", str(path), "--out", str(out))
    assert res.returncode == 2
    assert expected in " ".join(res.stderr.split())  # rich may wrap the message
    assert fname in " ".join(res.stderr.split())
    assert not out.exists() and not list(tmp_path.glob(".*partial*"))


def test_rates_not_multiple_of_the_physics_step_are_refused():
    sc = load_scenario("uncompensated", ["duration_s=0.01", "rig.rates.rig_rate_Hz=3000.0"])
    with pytest.raises(ScenarioError, match="rig_rate_Hz"):
        run(sc)


def test_diverging_simulation_exits_3_naming_time_and_state(cli, tmp_path):
    # a physics step 5x too long for the 1.4 kHz gearbox mode: the explicit spring integration explodes
    out = tmp_path / "div"
    res = cli("run", "uncompensated", "--out", str(out), "--set", "rig.rates.physics_step_s=5e-4",
              "--set", "rig.rates.ecu_rate_Hz=2000.0", "--set", "duration_s=0.5")
    assert res.returncode == 3, res.stderr
    msg = " ".join(res.stderr.split())
    state = re.search(r"diverged at t = [0-9.]+ s: (ema\d/[a-z_/]+) = ", msg)
    assert state, msg  # the time, then the state that left its bound
    # the folder is kept up to the divergence, clearly marked (not deleted with the log)
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "diverged" and state.group(1) in m["error"] and 0 < m["duration_s"] < 0.5
    from rigsim.outputs.mcaplog import read_log

    log = read_log(out / "log.mcap")
    assert log["metadata"]["run_status"]["status"] == "diverged"
    assert len(log["topics"]["/ema1"]["log_time_ns"]) == len(np.load(out / "signals.npz")["time_s"]) > 0
    assert not list(tmp_path.glob(".*partial*")) and not list(tmp_path.glob(".*lock"))


# refusing to overwrite a run folder without --force: test_bad_input.test_force_replaces_only_a_folder_rigsim_made


def test_determinism_same_seed_same_signals_and_metrics():
    """The same scenario and seed give the same run to the last bit: every signal sample, every metric."""
    sc = load_scenario("uncompensated", ["duration_s=0.3"])
    a, b = run(sc), run(sc)
    assert a.signals.keys() == b.signals.keys() and len(a.signals) > 20
    for name, samples in a.signals.items():
        np.testing.assert_array_equal(samples, b.signals[name], err_msg=name)
    for key, value in a.metrics.items():
        if key not in ("wall_time_s", "real_time_factor"):
            both_nan = isinstance(value, float) and math.isnan(value) and math.isnan(b.metrics[key])
            assert value == b.metrics[key] or both_nan, key  # NaN: not computed (no force-sign change)
    c = run(load_scenario("uncompensated", ["duration_s=0.3", "seed=2"]))
    assert c.metrics["force_fight_rms_N"] != a.metrics["force_fight_rms_N"]  # the seed drives the noise


def test_list_and_params_commands(cli):
    res = cli("list", env_extra={"COLUMNS": "80"})
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert max(len(ln) for ln in lines) <= 80  # fits a terminal of 80 columns
    assert "simulated [s]" in res.stdout  # the unit (rich markup would eat "[s]")
    rows = {ln.split()[0]: ln.split()[1:3] for ln in lines if len(ln.split()) > 2 and ln.split()[1] in
            ("scenario", "staged", "sweep")}
    assert rows["uncompensated"] == ["scenario", "2"] and rows["learning_trajectory"] == ["staged", "150"]
    assert rows["backlash_delay"][0] == "sweep" and rows["tolerances"][0] == "sweep"  # sweeps too
    res = cli("params")
    assert res.returncode == 0
    assert "surface.inertia_kg_m2" in res.stdout and "K_PP" in res.stdout


def test_uncompensated_static_force_fight_is_eq10_times_offset():
    """The shipped problem: a 20 µm LVDT offset gives k_s*k_h/(k_s+k_h)*20 µm = 1 kN of static fight."""
    sc = load_scenario("uncompensated", ["duration_s=1.5", "sensors.noise=false"])
    res = run(sc)
    t = res.time_s
    late = t > 1.0
    ff = res.signals["force_fight/true_N"][late].mean()
    offset = sc.imperfections.ema1.lvdt_offset_m
    assert ff == pytest.approx(-res.rig.series_stiffness_N_per_m * offset, rel=0.02)
    assert math.isfinite(res.metrics["force_fight_rms_N"])


def test_ground_truth_mismatch_predicts_the_static_force_fight():
    """LVDT offset and gain error, stiffness mismatch and clearance at a held position under load:
    the measured static force fight equals the one the recorded ground truth predicts, within 2 %."""
    sets = ["duration_s=1.5", "sensors.noise=false", "sensors.quantization=false",
            "imperfections.ema1.lvdt_offset_m=1e-5", "imperfections.ema1.lvdt_gain_error=1e-3",
            "imperfections.ema2.surface_stiffness_scale=0.8", "imperfections.ema1.surface_clearance_m=4e-5"]
    sc = load_scenario("uncompensated", sets)
    from rigsim.model.trajectory import Constant

    sc = sc.model_copy(update={"position": Constant(value=0.02)})
    res = run(sc)
    late = res.time_s > 1.0
    measured = res.signals["force_fight/true_N"][late].mean()
    predicted = res.signals["truth/static_force_fight_N"][late].mean()
    # at F = -5 kN: LVDT -30 µm, clearance +20 µm, compliance difference -12.5 µm -> Δx = -22.5 µm, ≈ -1.06 kN
    assert predicted == pytest.approx(-1064.0, rel=0.01)
    assert measured == pytest.approx(predicted, rel=0.02)


def test_extends_merges_tables_and_refuses_cycles(tmp_path):
    child = tmp_path / "child.toml"
    child.write_text('extends = "imperfections"\nname = "child"\n[imperfections.ema1]\nlvdt_offset_m = 0.0\n')
    sc, base = load_scenario(child), load_scenario("imperfections")
    assert sc.name == "child" and sc.position == base.position
    assert sc.imperfections.ema1.lvdt_offset_m == 0.0  # overridden
    assert sc.imperfections.ema1.surface_clearance_m == base.imperfections.ema1.surface_clearance_m  # kept
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text('extends = "b.toml"\nname = "a"\n')
    b.write_text('extends = "a.toml"\nname = "b"\nduration_s = 1.0\n')
    with pytest.raises(ScenarioError, match="circular"):
        load_scenario(a)


def test_help_shows_choices_flags_and_brackets_as_written(cli):
    """'[[controllers.custom]]' survives rich markup, and flags show no '<bool>' metavar (``--force true``
    fails)."""
    run_help = cli("run", "--help").stdout
    assert "[[controllers.custom]]" in run_help and "<bool>" not in run_help
    assert "--engine <local|ray>" in cli("sweep", "--help").stdout
    bad = cli("sweep", "x", "--out", "y", "--engine", "foo")
    assert bad.returncode == 2 and "'foo' is not one of 'local', 'ray'" in bad.stderr
    # -h as well as --help, on every command (not "No such option: -h")
    for cmd in ([], ["run"], ["export"], ["sweep"]):
        short = cli(*cmd, "-h")
        assert short.returncode == 0 and short.stdout == cli(*cmd, "--help").stdout, cmd
    assert "--format <mat|h5|csv|parquet>" in cli("export", "-h").stdout


def test_a_stage_that_diverges_keeps_the_stages_before_and_itself_marked(cli, tmp_path):
    """A staged run whose second stage diverges keeps what ran, not nothing: the first stage is
    kept whole, the diverged stage up to the divergence, and the top-level status says it."""
    sc = tmp_path / "staged.toml"
    sc.write_text('extends = "uncompensated"\nname = "staged_divergence"\nduration_s = 0.05\n'
                  '[[stages]]\nname = "fine"\n'
                  '[[stages]]\nname = "explodes"\nset = { "rig.rates.physics_step_s" = 5e-4, '
                  '"rig.rates.ecu_rate_Hz" = 2000.0, "duration_s" = 0.5 }\n'
                  '[[stages]]\nname = "never"\n')
    out = tmp_path / "run"
    res = cli("run", str(sc), "--out", str(out), "--no-figures")
    assert res.returncode == 3, res.stderr
    msg = " ".join(res.stderr.split())
    assert "diverged in stage explodes" in msg and "diverged at t =" in msg
    top = json.loads((out / "metrics.json").read_text())
    assert top["status"] == "diverged" and set(top["stages"]) == {"fine", "explodes"}
    assert top["stages"]["fine"]["status"] == "completed"
    assert top["stages"]["explodes"]["status"] == "diverged" and 0 < top["stages"]["explodes"]["duration_s"] < 0.5
    from rigsim.outputs.mcaplog import read_log

    assert read_log(out / "explodes" / "log.mcap")["metadata"]["run_status"]["status"] == "diverged"
    assert read_log(out / "fine" / "log.mcap")["complete"]
    assert not (out / "never").exists()
    assert not list(tmp_path.glob(".*partial*")) and not list(tmp_path.glob(".*lock"))


def test_shell_completion_offers_commands_scenarios_sweeps_and_options():
    """`rigsim --install-completion` (bash, zsh, fish) installs what these answers come from."""
    def complete(words: str, cword: int) -> list[str]:
        res = run_cli(env_extra={"COMP_WORDS": words, "COMP_CWORD": str(cword), "_RIGSIM_COMPLETE": "complete_bash"})
        assert res.returncode == 0, res.stderr
        return res.stdout.split()

    assert complete("rigsim ru", 1) == ["run"]
    assert complete("rigsim run imp", 2) == ["imperfections", "imperfections_compensated"]
    assert complete("rigsim sweep ", 2) == ["backlash_delay", "monitor_thresholds", "tolerances"]
    assert "--rerun-bind" in complete("rigsim run chirp --rer", 3)
    assert "--install-completion" in run_cli("--help").stdout


def test_the_metrics_schema_has_teeth(cli):
    """A value of the wrong type, a status that is none, a missing core metric, a stage that is not the
    scenario's: each fails the schema `rigsim metrics --json-schema` prints."""
    from rigsim.simulation.metrics import metrics_schema

    res = cli("metrics", "learning_trajectory", "--json-schema")
    assert res.returncode == 0, res.stderr
    staged = json.loads(res.stdout)
    assert staged == json.loads(json.dumps(metrics_schema(load_scenario("learning_trajectory"))))
    jsonschema.Draft202012Validator.check_schema(staged)
    single = metrics_schema(load_scenario("imperfections"))
    good = {"status": "completed", "duration_s": 1.0, "wall_time_s": 0.1, "force_fight_rms_N": 12.0,
            "force_fight_max_abs_N": None, "not_computed": ["force_fight_max_abs_N"]}
    jsonschema.validate(good, single)
    assert single["properties"]["force_fight_rms_N"]["x-unit"] == "N"
    for bad in ({**good, "force_fight_rms_N": "12"}, {**good, "status": "done"},
                {k: v for k, v in good.items() if k != "duration_s"}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, single)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"status": "completed", "stages": {"bogus": good}}, staged)
    jsonschema.validate({"status": "completed", "stages": {"learn": good}}, staged)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(FIGURES_ELSEWHERE))
def test_staged_scenarios_draw_their_figures_through_the_cli(name, tmp_path):
    out = tmp_path / name
    res = run_cli("run", name, "--out", str(out), "--set", "duration_s=0.05")
    assert res.returncode == 0, res.stderr
    sc = load_scenario(name)
    for i, st in enumerate(sc.stages):
        grnn = sc.stage_scenario(i).controllers.grnn
        for f in ("force_fight.png", "positions.png", "hinge_moment.png", "motors.png", "metrics.json") + (
                ("grnn_transitions.png", "grnn_weights.json") if grnn.enabled else ()):
            assert (out / st.name / f).exists(), (st.name, f)
        # a frozen network (a playback) draws no weights figure and no learning progress (a 0.05 s run
        # has too few weight samples for the progress either way)
        assert (out / st.name / "grnn_weights.png").exists() == (grnn.enabled and grnn.learning), st.name
        if grnn.enabled and not grnn.learning:
            assert not (out / st.name / "grnn_progress.png").exists(), st.name
    if any(sc.stage_scenario(i).controllers.grnn.enabled for i in range(len(sc.stages))):
        assert (out / "stages_identified.png").exists()
    jsonschema.validate(json.loads((out / "metrics.json").read_text()),
                        json.loads((out / "metrics.schema.json").read_text()))
