"""Bad input refused where it came from: a corpus generated from the schemas (every numeric field ×
NaN, ±inf, a string, a boolean; every switch × a string and a number), each a ScenarioError that names
the field; a sample of it through the CLI: exit 2, no traceback, nothing written."""

import json
import math
from pathlib import Path

import pytest

from conftest import run_cli, run_cli_in_process
from rigsim.base.errors import ScenarioError
from rigsim.model.params import default_rig_dict
from rigsim.controllers.settings import FeedbackSettings, GrnnSettings
from rigsim.simulation.scenario import ControllerSettings, EmaImperfections, SensorOptions, load_scenario


def _leaves(d: dict, prefix: str):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _numeric_fields() -> list[str]:
    fields = ["duration_s", "seed", "log_rate_Hz"]
    fields += [k for k, v in _leaves(default_rig_dict(), "rig.") if isinstance(v, (int, float)) and not isinstance(v, bool)]
    for model, prefix in ((EmaImperfections, "imperfections.ema1."), (FeedbackSettings, "controllers.feedback."),
                          (GrnnSettings, "controllers.grnn."), (ControllerSettings, "controllers.")):
        for name, info in model.model_fields.items():
            if info.annotation in (float, int) or "float" in str(info.annotation) or "int" in str(info.annotation):
                if "bool" not in str(info.annotation) and "list" not in str(info.annotation):
                    fields.append(prefix + name)
    return fields


def _switches() -> list[str]:
    out = [f"sensors.{n}" for n in SensorOptions.model_fields]
    out += ["controllers.feedback.enabled", "controllers.grnn.enabled", "controllers.grnn.learning"]
    return out


NUMERIC = _numeric_fields()
BAD_NUMBERS = ["nan", "inf", "-inf", '"0.05"', "true"]
CASES = [(f, v) for f in NUMERIC for v in BAD_NUMBERS] + [(s, v) for s in _switches() for v in ('"yes"', "1", "nan")]


def test_the_corpus_is_large():
    assert len(NUMERIC) > 60 and len(CASES) >= 300


@pytest.mark.parametrize("field, value", CASES, ids=[f"{f}={v}" for f, v in CASES])
def test_a_bad_value_is_refused_naming_its_field(field, value):
    """... and where the value came from: the --set, not the scenario file it overrides."""
    with pytest.raises(ScenarioError) as err:
        load_scenario("uncompensated", [f"{field}={value}"])
    assert f"'{field}'" in str(err.value), str(err.value)
    assert str(err.value).startswith(f"--set {field}={value}: "), str(err.value)


@pytest.mark.parametrize("field, value", [("imperfections.ema1.lvdt_offset_m", "nan"), ("duration_s", '"0.05"'),
                                          ("sensors.noise", '"yes"'), ("seed", "true"),
                                          ("rig.ema.motor.resistance_ohm", "inf")])
def test_through_the_cli_exit_2_no_traceback_nothing_written(tmp_path, field, value):
    res = run_cli("run", "uncompensated", "--set", f"{field}={value}", "--out", str(tmp_path / "run"))
    assert res.returncode == 2, res.stderr
    assert field in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "run").exists() and not list(tmp_path.glob(".run.partial-*"))


def test_a_scenario_refused_by_the_cli_imports_no_simulator(tmp_path):
    """Bad input is refused before MuJoCo, numba and the compiled loop load (their imports are the slow part)."""
    import subprocess
    import sys

    code = ("import sys\nfrom rigsim.apps.cli import main\nsys.argv = ['rigsim', 'run', 'uncompensated', '--set', 'seed=true',"
            f" '--out', {str(tmp_path / 'run')!r}]\ntry:\n    main()\nexcept SystemExit as e:\n    code = e.code\n"
            "print(code, sorted(m for m in ('rigsim.simulation.simulator', 'mujoco', 'numba') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.stdout.split()[0] == "2" and "seed" in res.stderr, (res.stdout, res.stderr)
    assert res.stdout.strip().endswith("[]"), res.stdout  # none of them imported
    assert not (tmp_path / "run").exists()


def test_a_duration_shorter_than_one_rig_tick_is_refused():
    from rigsim import Simulator

    with pytest.raises(ScenarioError, match="duration_s"):
        Simulator(load_scenario("uncompensated", ["duration_s=1e-5"]))


def test_metrics_json_is_strict_json(tmp_path):
    """A metric that cannot be computed (no force-sign change: no transition RMS) is null, not NaN."""
    res = run_cli_in_process("run", "uncompensated", "--set", "duration_s=0.01", "--set", "rig.ema_count=1",
                             "--no-figures", "--out", str(tmp_path / "run"))
    assert res.returncode == 0, res.stderr
    text = (tmp_path / "run" / "metrics.json").read_text()
    metrics = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    assert all(v is None or not isinstance(v, float) or math.isfinite(v) for v in metrics.values())


# ---------------------------------------------------------------- the file system

def test_a_stage_name_that_is_not_a_folder_name_is_refused():
    for bad in ("..", ".hidden", "a/b", ""):
        with pytest.raises(ScenarioError, match="stages"):
            load_scenario("learning_trajectory", [f'stages=[{{name="{bad}"}}]'])


def test_force_replaces_only_a_folder_rigsim_made(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    res = run_cli_in_process("run", "uncompensated", "--set", "duration_s=0.01", "--no-figures", "--force", "--out", str(mine))
    assert res.returncode == 2 and "rigsim did not make" in res.stderr, res.stderr
    assert (mine / "thesis.tex").read_text() == "years of work"
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    res = run_cli_in_process("run", "uncompensated", "--set", "duration_s=0.01", "--no-figures", "--force", "--out", str(a_file))
    assert res.returncode == 2 and "a file rigsim did not make" in res.stderr and a_file.read_text() == "x"
    run = tmp_path / "run"  # a rigsim folder is kept without --force and replaced with it
    for force in (["--force"], [], ["--force"]):
        res = run_cli_in_process("run", "uncompensated", "--set", "duration_s=0.01", "--no-figures", *force, "--out", str(run))
        if force:
            assert res.returncode == 0, res.stderr
        else:
            assert res.returncode == 2 and "--force" in res.stderr and (run / "metrics.json").exists(), res.stderr
    assert not list(tmp_path.glob(".run.*"))  # no partial folder, no lock left


def test_two_runs_into_one_out_at_once_one_is_refused(tmp_path):
    import subprocess
    import sys

    from conftest import REPO

    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "rigsim.apps.cli", "run", "uncompensated", "--set", "duration_s=1.0", "--no-figures",
           "--out", str(out)]
    procs = [subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    assert any("exists already" in err or "is writing it now" in err for rc, err in results if rc == 2)
    assert json.loads((out / "metrics.json").read_text())["status"] == "completed"
    assert not list(tmp_path.glob(".run.*"))


def test_a_dead_runs_partial_folder_is_cleaned_and_its_log_kept(tmp_path):
    stale = tmp_path / ".run.partial-999999"  # a PID no process has here
    stale.mkdir()
    (stale / "log.mcap").write_bytes(b"\x89MCAP0\r\n")
    res = run_cli_in_process("run", "uncompensated", "--set", "duration_s=0.01", "--no-figures", "--out", str(tmp_path / "run"))
    assert res.returncode == 0, res.stderr
    assert "did not finish" in res.stderr and not stale.exists()
    assert (tmp_path / "run.recovered-999999.mcap").read_bytes() == b"\x89MCAP0\r\n"


def test_transitions_are_force_sign_changes_not_the_start():
    """force_fight_rms_transitions_N takes the samples of real force-sign changes only: not the start of a
    run (force rising from zero) nor a dip toward zero that returns; none is NaN (null in metrics.json)."""
    import numpy as np

    from rigsim.simulation.metrics import transition_mask

    f = np.concatenate([np.linspace(0, 3000, 10), np.linspace(3000, -3000, 13), np.full(5, -3000.0),
                        np.linspace(-3000, -1000, 5), np.linspace(-1000, -3000, 5)])
    np.testing.assert_array_equal(np.nonzero(transition_mask(f))[0], [14, 15, 16, 17, 18])
    from rigsim import run

    assert math.isnan(run(load_scenario("chirp", ["duration_s=2"])).metrics["force_fight_rms_transitions_N"])


def test_a_bad_value_names_the_file_that_set_it_through_extends(tmp_path):
    """A value from a base scenario is blamed on the base file, one from the extending file on that file,
    one from --set on the --set; a missing base names the file and field that point to it."""
    (tmp_path / "base.toml").write_text('name = "b"\nduration_s = 1.0\n[rig.surface]\ninertia_kg_m2 = -1.0\n')
    (tmp_path / "top.toml").write_text('extends = "base.toml"\nname = "t"\nlog_rate_Hz = 1000.0\n')
    with pytest.raises(ScenarioError, match=r"^.*base\.toml: field 'rig\.surface\.inertia_kg_m2'"):
        load_scenario(tmp_path / "top.toml")
    (tmp_path / "top.toml").write_text('extends = "base.toml"\nname = "t"\nlog_rate_Hz = -1.0\n'
                                       '[rig.surface]\ninertia_kg_m2 = 5.0\n')
    with pytest.raises(ScenarioError, match=r"^.*top\.toml: field 'log_rate_Hz'"):
        load_scenario(tmp_path / "top.toml")
    with pytest.raises(ScenarioError, match=r"^--set rig.surface.inertia_kg_m2=0: field 'rig.surface.inertia_kg_m2'"):
        load_scenario(tmp_path / "top.toml", ["log_rate_Hz=1000.0", "rig.surface.inertia_kg_m2=0"])
    (tmp_path / "orphan.toml").write_text('extends = "no_such_base"\nname = "o"\n')
    with pytest.raises(ScenarioError, match=r"no_such_base.*orphan\.toml field 'extends'"):
        load_scenario(tmp_path / "orphan.toml")


@pytest.mark.parametrize("typo, meant", [("duraton_s", "duration_s"), ("rig.surface.inertai_kg_m2", "inertia_kg_m2"),
                                         ("controllers.grnn.learnin_rate_per_s", "learning_rate_per_s"),
                                         ("imperfections.ema1.lvdt_ofset_m", "lvdt_offset_m")])
def test_an_unknown_field_says_did_you_mean(typo, meant):
    with pytest.raises(ScenarioError, match=f"unknown field \\(did you mean '{meant}'"):
        load_scenario("uncompensated", [f"{typo}=1.0"])


def test_rate_and_duration_errors_found_at_build_time_name_their_source():
    from rigsim import Simulator

    for sets, field in ((["rig.rates.ecu_rate_Hz=3000.0"], "rig.rates.ecu_rate_Hz"),
                        (["rig.rates.bus_latency_s=3e-4"], "rig.rates.bus_latency_s"),
                        (["duration_s=1e-5"], "duration_s")):
        with pytest.raises(ScenarioError, match=f"^--set {sets[0]}: {field}: "):
            Simulator(load_scenario("uncompensated", sets))


def test_params_applies_rig_overrides_without_a_scenario_and_refuses_others(cli):
    res = cli("params", "--set", "rig.surface.inertia_kg_m2=2.5")
    assert res.returncode == 0 and "│ 2.5 " in res.stdout.split("surface.inertia_kg_m2")[1][:30], res.stdout
    res = cli("params", "--set", "duration_s=3")
    assert res.returncode == 2 and "only rig.* fields" in res.stderr


@pytest.mark.slow  # a GRNN run and three CLI processes (slow); the weights file's own round trip is in test_grnn
def test_a_weights_file_is_found_from_the_scenario_and_copied_into_the_run_folder(tmp_path, cli):
    """initial_weights is resolved against the scenario file, not the working directory: a scenario naming
    "w.json" beside it runs from anywhere, and a run folder's scenario.toml reproduces the run elsewhere."""
    from rigsim import run

    net = run(load_scenario("learning_trajectory", ["stages=[]", "duration_s=0.3"])).controller("feedforward").net
    (tmp_path / "a").mkdir()
    net.save(tmp_path / "a" / "w.json")
    (tmp_path / "a" / "s.toml").write_text('extends = "learning_trajectory"\nname = "from_w"\nduration_s = 0.2\n'
                                           'stages = []\n[controllers.grnn]\ninitial_weights = "w.json"\n')
    elsewhere = tmp_path / "b"
    elsewhere.mkdir()
    res = cli("run", str(tmp_path / "a" / "s.toml"), "--no-figures", "--out", str(tmp_path / "r1"), cwd=elsewhere)
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "r1" / "initial_weights.json").read_text() == (tmp_path / "a" / "w.json").read_text()
    assert 'initial_weights = "initial_weights.json"' in (tmp_path / "r1" / "scenario.toml").read_text()
    (tmp_path / "a" / "w.json").unlink()  # the run folder alone reproduces the run, from another folder
    res = cli("run", str(tmp_path / "r1" / "scenario.toml"), "--no-figures", "--out", str(tmp_path / "r2"),
              cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    m1, m2 = (json.loads((tmp_path / r / "metrics.json").read_text()) for r in ("r1", "r2"))
    assert m1["force_fight_rms_N"] == m2["force_fight_rms_N"]
    bad = cli("run", str(tmp_path / "a" / "s.toml"), "--no-figures", "--out", str(tmp_path / "r3"), cwd=elsewhere)
    assert bad.returncode == 2 and "initial_weights" in bad.stderr and str(tmp_path / "a" / "w.json") in bad.stderr


def test_a_run_that_cannot_fit_in_memory_is_refused_saying_what_it_needs():
    """duration_s = 1e7 (far more memory for the references than a machine has) is a ScenarioError, not a
    MemoryError traceback: it names the source, what it needs and what the machine has, before anything
    is allocated."""
    from rigsim import Simulator

    with pytest.raises(ScenarioError, match=r"^--set duration_s=1e7: duration_s: .* needs about [0-9.e+]+ GiB .*"
                                            r"this machine has [0-9.e+]+ GiB available"):
        Simulator(load_scenario("uncompensated", ["duration_s=1e7"]))
    # an hour at the default rates fits this CI machine class (24 GiB): about 5 GiB estimated
    need = Simulator(load_scenario("uncompensated", ["duration_s=3600"])).memory_estimate_bytes()
    assert 2 * 2**30 < sum(need.values()) < 8 * 2**30


def test_a_long_run_says_how_long_it_will_take(monkeypatch):
    from rigsim import Simulator
    from rigsim.apps import cli

    said = []
    monkeypatch.setattr(cli, "_notice", said.append)
    cli._duration_notice(Simulator(load_scenario("uncompensated", ["duration_s=0.5"])))
    assert said == []
    sim = Simulator(load_scenario("uncompensated", ["duration_s=300", "rig.rates.physics_step_s=1e-6"]))
    cli._duration_notice(sim)
    assert len(said) == 1 and "3e+08 physics steps" in said[0] and "20-35 min" in said[0], said
    # a staged run says it per stage (the CLI's sinks_for): the same notice, named
    cli._duration_notice(sim, "stage learn: ")
    assert said[-1].startswith("stage learn: 3e+08 physics steps")


def _with_full_disk(*names: str) -> dict:
    """The environment of a rigsim process in which writing any of ``names`` fails with ENOSPC
    (tests/faults/sitecustomize.py, loaded at interpreter start through PYTHONPATH)."""
    import os

    faults = str(Path(__file__).resolve().parent / "faults")
    return dict(os.environ, PYTHONPATH=os.pathsep.join([faults, os.environ.get("PYTHONPATH", "")]),
                RIGSIM_FAULT_ENOSPC=",".join(names))


def test_a_full_disk_is_said_and_leaves_nothing_half_written(tmp_path):
    """A full disk is said, not an OSError traceback: no partial folder is left filling the disk, and no
    0-byte points/NNNN/scenario.toml files in a sweep."""
    import subprocess
    import sys

    from conftest import REPO

    res = subprocess.run([sys.executable, "-m", "rigsim.apps.cli", "run", "uncompensated", "--set", "duration_s=0.1",
                          "--no-figures", "--out", str(tmp_path / "run")], capture_output=True, text=True, cwd=REPO,
                         env=_with_full_disk("signals.npz"), timeout=120)
    assert res.returncode == 4 and "no space left on the device" in res.stderr and "Traceback" not in res.stderr
    assert not list(tmp_path.iterdir())  # no run folder, no partial folder, no lock
    (tmp_path / "s.toml").write_text('name = "s"\nbase = "uncompensated"\nset = { duration_s = 0.05 }\n'
                                     '[grid]\n"imperfections.ema1.lvdt_offset_m" = [0.0, 1e-5]\n')
    res = subprocess.run([sys.executable, "-m", "rigsim.apps.cli", "sweep", str(tmp_path / "s.toml"), "--out",
                          str(tmp_path / "sw")], capture_output=True, text=True, cwd=REPO,
                         env=_with_full_disk("scenario.toml"), timeout=120)
    assert res.returncode == 4 and "no space left on the device" in res.stderr and "resume" in res.stderr
    files = [p for p in (tmp_path / "sw").rglob("*") if p.is_file()]
    assert not any(".partial" in p.name or p.stat().st_size == 0 for p in files), files


def test_an_lvdt_offset_beyond_the_stroke_is_refused():
    """1 m on a 52 mm stroke is refused, not run to the end stop and 'completed'."""
    with pytest.raises(ScenarioError, match=r"^--set imperfections.ema1.lvdt_offset_m=1.0: field "
                                            r"'imperfections.ema1.lvdt_offset_m': 1 m is beyond the stroke"):
        load_scenario("uncompensated", ["imperfections.ema1.lvdt_offset_m=1.0"])
    # 1 mm: a gross error, but a run, and the value given is the value run
    assert load_scenario("uncompensated", ["imperfections.ema1.lvdt_offset_m=1e-3"]).imperfections.ema1.lvdt_offset_m == 1e-3


def test_a_load_cell_offset_beyond_the_stall_force_is_refused():
    """An offset no actuator can make is refused (1 MN would feed the PI an impossible reading)."""
    with pytest.raises(ScenarioError, match=r"^--set imperfections.ema2.load_cell_offset_N=1e6: field "
                                            r"'imperfections.ema2.load_cell_offset_N': 1e\+06 N is beyond the EMA's stall"):
        load_scenario("uncompensated", ["imperfections.ema2.load_cell_offset_N=1e6"])
    # gross, but a run, with the value given
    assert load_scenario("uncompensated", ["imperfections.ema2.load_cell_offset_N=5000.0"]).imperfections.ema2.load_cell_offset_N == 5000.0


def test_a_diverged_run_whose_folder_cannot_be_written_says_why(tmp_path):
    """The diverged folder's write failure is said, not swallowed: exit 3 for the divergence, nothing
    left behind."""
    import subprocess
    import sys

    from conftest import REPO

    res = subprocess.run([sys.executable, "-m", "rigsim.apps.cli", "run", "uncompensated", "--no-figures",
                          "--set", "rig.rates.physics_step_s=5e-4", "--set", "rig.rates.ecu_rate_Hz=2000.0",
                          "--set", "duration_s=0.5", "--out", str(tmp_path / "run")], capture_output=True, text=True,
                         cwd=REPO, env=_with_full_disk("signals.npz"), timeout=120)
    msg = " ".join(res.stderr.split())
    assert res.returncode == 3, res.stderr
    assert "could not be written" in msg and "nothing kept" in msg and "diverged at t =" in msg
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("sets,said", [
    (["seed=" + "9" * 5000], "digits"),  # TOML holds it, Python's int conversion refuses it
    (["duration_s=0.05\nseed=2"], "one key=value per --set (the value sets 'seed' too)"),
    (["name=a\nb"], "one key=value per --set (a line break in the value)"),
])
def test_a_set_that_python_cannot_hold_or_that_sets_two_keys_is_refused(sets, said, tmp_path):
    res = run_cli_in_process("run", "uncompensated", *[a for s in sets for a in ("--set", s)], "--no-figures",
                             "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and said in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert len(max(res.stderr.splitlines(), key=len)) < 300  # a 5000-digit value is not echoed whole
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("encoding", ["utf-16", "latin-1"])
def test_a_scenario_file_not_in_utf8_is_refused_naming_the_byte(encoding, tmp_path):
    text = 'name = "a rig für"\n'
    path = tmp_path / "s.toml"
    path.write_bytes(text.encode(encoding))
    byte = 0 if encoding == "utf-16" else text.index("ü")  # the byte-order mark; the first non-ASCII byte
    res = run_cli_in_process("run", str(path), "--no-figures", "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and "not UTF-8 text" in res.stderr and f"byte {byte} " in res.stderr, res.stderr
    assert "s.toml" in res.stderr and "Traceback" not in res.stderr


def test_a_scenario_file_with_a_huge_integer_is_refused_naming_the_file(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text('extends = "uncompensated"\nseed = ' + "9" * 5000 + "\n")
    res = run_cli_in_process("run", str(path), "--no-figures", "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and "s.toml: not valid TOML" in res.stderr and "digits" in res.stderr, res.stderr


def test_a_sweep_with_no_workers_is_a_usage_error(tmp_path):
    res = run_cli_in_process("sweep", "tolerances", "--workers", "-1", "--out", str(tmp_path / "s"))
    assert res.returncode == 2 and "--workers" in res.stderr and "Traceback" not in res.stderr, res.stderr


def test_an_unforeseen_error_is_two_lines_and_its_traceback_a_file(tmp_path):
    """The CLI's one barrier: an exception rigsim has no message for (here one planted in ``rigsim list``)
    is exit 70 (EX_SOFTWARE), its type and text on stderr and the traceback in the file it names."""
    import subprocess
    import sys

    code = ("import sys, rigsim.apps.cli as c\n"
            "def boom(): raise RuntimeError('planted for the test')\n"
            "c.shipped_sweeps = boom\n"
            "c.app(['list'], prog_name='rigsim')\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**__import__("os").environ, "TMPDIR": str(tmp_path)})
    assert res.returncode == 70, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 2 and "internal error, RuntimeError: planted for the test" in lines[0], res.stderr
    assert "Traceback" not in res.stderr
    crash, = tmp_path.glob("rigsim-crash-*.txt")
    assert str(crash) in lines[1]
    text = crash.read_text()
    assert "Traceback (most recent call last)" in text and "planted for the test" in text and "boom" in text


@pytest.mark.parametrize("field,value", [("name", "x\x1b[2Jy"), ("description", "a\x07b"), ("name", "a\u202eb")])
def test_a_name_with_control_characters_is_refused(field, value, tmp_path):
    """An escape sequence in a name reaches the terminal (one cleared the screen); a bidirectional override
    reorders what is shown. A description may span lines, nothing else."""
    with pytest.raises(ScenarioError, match=f"field '{field}': control character"):
        load_scenario("uncompensated", [f"{field}={json.dumps(value)}"])
    assert load_scenario("uncompensated", ['description="two\\nlines"']).description == "two\nlines"


def test_export_replaces_a_file_only_with_force(tmp_path):
    run_dir = tmp_path / "r"
    assert run_cli_in_process("run", "uncompensated", "--set", "duration_s=0.02", "--no-figures",
                              "--out", str(run_dir)).returncode == 0
    mine = tmp_path / "thesis.csv"
    mine.write_text("a user's own file\n")
    res = run_cli_in_process("export", str(run_dir), "--format", "csv", "--out", str(mine))
    assert res.returncode == 2 and "exists (--force replaces it)" in res.stderr, res.stderr
    assert mine.read_text() == "a user's own file\n" and not (tmp_path / "thesis.units.csv").exists()
    # the sidecar alone in the way: nothing written either
    (tmp_path / "other.units.csv").write_text("kept\n")
    res = run_cli_in_process("export", str(run_dir), "--format", "csv", "--out", str(tmp_path / "other.csv"))
    assert res.returncode == 2 and not (tmp_path / "other.csv").exists()
    res = run_cli_in_process("export", str(run_dir), "--format", "csv", "--out", str(mine), "--force")
    assert res.returncode == 0 and mine.read_text().startswith("time_s,")
