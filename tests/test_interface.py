"""The open rig: named records, the controller interface (compiled and plain Python), the stepping API."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, run_cli, run_cli_in_process
from rigsim.controllers.runtime.force_fight_pi import ForceFightPI
from rigsim import Simulator, load_scenario, run
from rigsim.base.records import Record
from rigsim.engine import kernel_cache

sys.path.insert(0, str(REPO))  # examples/ (a user's controllers) import from the repository root

# a short run where the feedback works: imperfections (2.8 kN of force fight) and a ΔF* step
BASE = ["duration_s=0.4", "controllers.force_fight_reference={kind=\"step\", time_s=0.1, after=500.0}"]


def _custom(obj: str, **settings) -> str:
    items = ", ".join(f"{k}={v!r}".replace("'", '"') for k, v in settings.items())
    return f"controllers.custom=[{{object=\"{obj}\", settings={{{items}}}}}]"


def _same_rig_signals(a, b, renamed=()):
    """Every signal of ``a`` equals ``b``'s bit for bit (controller signals under their other name)."""
    for name, v in a.signals.items():
        other = name
        for old, new in renamed:
            if name.startswith(old + "/"):
                other = new + name[len(old):]
        np.testing.assert_array_equal(v, b.signals[other], err_msg=name)


def _tracking_error_N(r) -> float:
    s, late = r.signals, r.signals["time_s"] > 0.2
    return float(np.sqrt(np.mean((s["force_fight/true_N"][late] - s["force_fight/reference_N"][late]) ** 2)))


def test_a_record_is_built_by_keyword_only():
    r = Record("demo", {"stiffness_N_per_m": "k", "ids": "an index"}, integers=("ids",))
    row = r.pack(stiffness_N_per_m=2.0, ids=3)
    assert row[0].stiffness_N_per_m == 2.0 and row[0].ids == 3 and row.dtype["ids"] == np.int64
    with pytest.raises(TypeError, match="missing \\['ids'\\]"):
        r.pack(stiffness_N_per_m=2.0)
    with pytest.raises(TypeError, match="unknown \\['damping'\\]"):
        r.pack(stiffness_N_per_m=2.0, ids=1, damping=3.0)


def test_the_shipped_pi_written_as_a_python_controller_equals_the_built_in_one():
    """The hand-over to Python every rig tick changes no sample: the plain-Python PI of examples/
    gives the compiled built-in PI's run bit for bit."""
    built_in = run(load_scenario("imperfections", BASE + ["controllers.feedback.enabled=true"]))
    python = run(load_scenario("imperfections", BASE + [_custom("examples.python_pi:factory")]))
    # the feedback acts (so that the comparison means something): it tracks ΔF* after 0.2 s far better
    # than the open loop's 0.9 kN error
    off = run(load_scenario("imperfections", BASE))
    assert _tracking_error_N(built_in) < 0.2 * _tracking_error_N(off)
    _same_rig_signals(built_in, python, renamed=[("feedback", "python_pi")])


def test_a_user_controller_written_both_ways_gives_the_same_samples():
    """The notch-filtered PI of examples/: compiled into the loop, and as a Python class, bit for bit."""
    compiled = run(load_scenario("imperfections", BASE + [_custom("examples.notch_pi:factory", way="compiled")]))
    python = run(load_scenario("imperfections", BASE + [_custom("examples.notch_pi:factory", way="python")]))
    assert [c.compiled for c in compiled.controllers] == [True] and [c.compiled for c in python.controllers] == [False]
    _same_rig_signals(compiled, python)
    # the notch acts: the force fight it feeds back differs from the raw measured one
    f, m = compiled.signals["notch_pi/filtered_force_fight_N"], compiled.signals["force_fight/measured_N"]
    assert 0 < np.sqrt(np.mean((f - m) ** 2)) < 0.5 * np.sqrt(np.mean(m ** 2))


def test_the_stepping_api_gives_the_loop_samples():
    """reset / advance(n) in uneven chunks (1, 7, 100 and 333 ticks, across noise blocks) gives the
    samples of one run() bit for bit."""
    sets = ["duration_s=0.7", "controllers.feedback.enabled=true"]
    whole = run(load_scenario("imperfections", sets))
    sim = Simulator(load_scenario("imperfections", sets))
    first = sim.reset()
    assert first["time_s"] == 0.0 and first["load_cell_force_N"].shape == (2,)
    chunks = iter([1, 7, 100, 333] * 100)
    while not sim.done:
        got = sim.advance(next(chunks))
    assert got["tick"] == sim.n_rig - 1  # the run's last tick: there is no tick after it
    stepped = sim.finish()
    _same_rig_signals(whole, stepped)


def test_an_external_controller_through_the_stepping_api_equals_the_built_in_one():
    """An external driver (an FMU master, a gymnasium agent) that reads the load cells every tick and
    applies a PI's correction per EMA reproduces the built-in feedback run."""
    # from rest: an external driver's PI is not in the equilibrium the built-in one starts holding
    sets = ["duration_s=0.3", "controllers.force_fight_reference={kind=\"step\", time_s=0.05, after=500.0}",
            "start=\"rest\""]
    built_in = run(load_scenario("imperfections", sets + ["controllers.feedback.enabled=true"]))
    d = built_in.controllers[0].data.params[0]
    pi = ForceFightPI(d.kp_m_per_N, d.ki_m_per_N_s, d.period_s, d.limit_m)
    sim = Simulator(load_scenario("imperfections", sets))
    inputs = sim.reset()
    while not sim.done:
        lc = inputs["load_cell_force_N"]
        u = pi.tick(inputs["force_fight_ref_N"], lc[0] - lc[1])
        inputs = sim.advance(1, correction_m=[0.5 * u, -0.5 * u])
    external = sim.finish()
    for name, v in external.signals.items():
        np.testing.assert_array_equal(v, built_in.signals[name], err_msg=name)


@pytest.mark.parametrize("obj, message", [
    ("no_such_module_xyz:factory", "cannot import 'no_such_module_xyz'"),
    ("examples.notch_pi:no_such_factory", "has no 'no_such_factory'"),
    ("examples.notch_pi:SIGNALS", "is not callable"),
    ("examples.records_only:factory", "cannot import"),
    ("examples/notch_pi.py", "String should match pattern"),
])
def test_a_controller_that_does_not_import_or_fit_is_refused_naming_the_field(obj, message):
    res = run_cli("run", "uncompensated", "--set", "duration_s=0.01", "--set", f"controllers.custom=[{{object=\"{obj}\"}}]",
                  "--controller-path", str(REPO), "--no-figures", "--out", "/nonexistent-never-written/x")
    assert res.returncode == 2, res.stderr
    assert "controllers.custom" in res.stderr and message in res.stderr, res.stderr
    assert "Traceback" not in res.stderr


def test_a_factory_that_returns_no_controller_is_refused(tmp_path):
    (tmp_path / "bad_ctl.py").write_text("def factory(ctx, settings):\n    return object()\n")
    res = run_cli("run", "uncompensated", "--set", "duration_s=0.01",
                  "--set", "controllers.custom=[{object=\"bad_ctl:factory\"}]", "--controller-path", str(tmp_path),
                  "--no-figures", "--out", str(tmp_path / "run"))
    assert res.returncode == 2 and "controllers.custom[0].object" in res.stderr and "not a" in res.stderr, res.stderr
    assert not (tmp_path / "run").exists()


def test_a_user_controller_runs_from_the_cli_on_a_controller_path(tmp_path):
    res = run_cli("run", "imperfections", "--set", "duration_s=0.2", "--set", _custom("notch_pi:factory"),
                  "--controller-path", str(REPO / "examples"), "--no-figures", "--out", str(tmp_path / "run"))
    assert res.returncode == 0, res.stderr
    data = np.load(tmp_path / "run" / "signals.npz")
    assert "notch_pi/correction_m" in data.files and np.abs(data["notch_pi/correction_m"]).max() > 0
    assert len({len(data[k]) for k in data.files}) == 1  # one time base: a table


def test_a_users_own_controllers_package_does_not_clash(tmp_path):
    """rigsim's controllers install as rigsim.controllers: a project with its own ``controllers``
    package (here one that fails to import) runs rigsim from its folder unharmed."""
    (tmp_path / "controllers").mkdir()
    (tmp_path / "controllers" / "__init__.py").write_text("raise ImportError('the user project s own package')\n")
    res = run_cli("run", "imperfections", "--set", "duration_s=0.05", "--set", "controllers.feedback.enabled=true",
                  "--no-figures", "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert res.returncode == 0, res.stderr


def test_the_signal_catalogue_lists_every_signal_a_run_logs(tmp_path):
    """`rigsim signals` is generated from the signal table: every signal a run of the scenario logs,
    and nothing else, with its unit."""
    sc = load_scenario("triplex", ["stages=[]", "duration_s=0.02", "controllers.feedback.enabled=true"])
    r = run(sc)
    names = {row["name"] for row in Simulator(sc).signal_catalogue()}
    assert names - {"grnn/weights_m"} == set(r.signals)
    res = run_cli_in_process("signals", "triplex", "--set", "controllers.feedback.enabled=true")
    assert res.returncode == 0, res.stderr
    for name in ("ema3/load_cell/sampled_N", "feedback/correction_m", "truth/mismatch_m"):
        assert name in res.stdout


def test_python_m_rigsim_and_version():
    import subprocess

    from rigsim import __version__

    p = subprocess.run([sys.executable, "-m", "rigsim", "--version"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and p.stdout.strip() == f"rigsim {__version__}"


@pytest.mark.slow  # two fresh compiles of the rig loop (seconds each)
def test_a_controller_module_imported_under_two_names_runs_under_both(tmp_path):
    """numba keys a kernel's cache by its file, and pickles the controller's named tuples by import
    name: the notch PI run as ``notch_pi`` (a controller path) and then as ``pkg.notch_pi`` finds the
    other name's cache, which fails to load (ModuleNotFoundError). Both runs must work, each in a fresh process
    compiling its own rig loop (a fresh loop cache folder)."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "notch_pi.py").write_text((REPO / "examples" / "notch_pi.py").read_text())
    env = dict(os.environ, RIGSIM_CACHE_DIR=str(tmp_path / "loops"))
    for name, path in (("notch_pi", pkg), ("pkg.notch_pi", tmp_path)):
        res = subprocess.run([sys.executable, "-m", "rigsim.apps.cli", "run", "imperfections", "--set", "duration_s=0.01",
                              "--set", _custom(f"{name}:factory"), "--controller-path", str(path), "--no-figures",
                              "--out", str(tmp_path / "run"), "--force"], capture_output=True, text=True, cwd=REPO,
                             env=env, timeout=300)
        assert res.returncode == 0, (name, res.stderr[-2000:])
        assert list((pkg / "__pycache__").glob("notch_pi.*.nbi")), name  # the notch kernels are compiled, cached
        # and the user is told why the wait (a scenario alone does not know a user controller's kernels)
        why = kernel_cache.why_not_used() or "it holds the shipped controller sets only"
        assert f"the compiled loop shipped with rigsim is not used: {why}" in " ".join(res.stderr.split()), res.stderr


def test_a_user_controllers_series_reaches_the_log_and_the_catalogue(tmp_path):
    """A controller records its own lower-rate series (here: the measured force fight every 10th rig
    tick, 200 Hz); the run streams it to the MCAP log on its own channel, the signal catalogue lists it."""
    from rigsim.simulation.controller import PythonController
    from rigsim.outputs.mcaplog import open_run_log, read_log
    from rigsim.engine.signals import Signal, channel_of

    class Probe(PythonController):
        name = "probe"
        series = (Signal("probe/force_fight_trace_N", "N", "measured ΔF every 10th tick", "probe", rate_Hz=200.0),)

        def __init__(self):
            self.t, self.v = [], []

        def correct(self, inputs, ema_inputs, u, c):
            if inputs.tick % 10 == 0:
                self.t.append(float(inputs.time_s))
                self.v.append([ema_inputs[0].load_cell_force_N - ema_inputs[1].load_cell_force_N])

        def series_samples(self, name):
            return np.array(self.t), np.array(self.v).reshape(len(self.t), 1)

    probe = Probe()
    sim = Simulator(load_scenario("imperfections", ["duration_s=0.6"]), controllers=[probe])
    assert {"name": "probe/force_fight_trace_N", "rate_Hz": 200.0}.items() <= next(
        r for r in sim.signal_catalogue() if r["name"] == "probe/force_fight_trace_N").items()
    sim.run(sinks=[open_run_log(tmp_path / "log.mcap", sim)])
    topic, field = channel_of("probe/force_fight_trace_N")
    got = read_log(tmp_path / "log.mcap")["topics"][topic]
    assert len(probe.t) == 120 and np.abs(probe.v).max() > 100  # 0.6 s at 200 Hz, a real force fight
    np.testing.assert_array_equal(got["log_time_ns"], np.round(np.array(probe.t) * 1e9))
    np.testing.assert_array_equal(np.asarray(got[field])[:, 0], np.array(probe.v)[:, 0])


@pytest.mark.slow
def test_a_loop_cached_under_a_package_name_runs_where_the_package_is_not_importable(tmp_path):
    """The README's custom-controller command after the same controller ran as ``examples.notch_pi``: the
    span's numba index then names types of ``examples.notch_pi``, which a process that cannot import
    ``examples`` cannot unpickle. The span's cache is dropped and it compiles afresh, and the command works."""
    proj = tmp_path / "proj"
    (proj / "examples").mkdir(parents=True)
    (proj / "examples" / "__init__.py").write_text("")
    (proj / "examples" / "notch_pi.py").write_text((REPO / "examples" / "notch_pi.py").read_text())
    env = dict(os.environ, RIGSIM_CACHE_DIR=str(tmp_path / "loops"))
    base = ["run", "imperfections", "--set", "duration_s=0.01", "--no-figures", "--force"]
    runs = [  # (command, cwd): python -m puts the cwd on sys.path, so examples is importable there
        ([sys.executable, "-m", "rigsim.apps.cli", *base, "--out", str(tmp_path / "a"),
          "--set", _custom("examples.notch_pi:factory")], proj),
        ([sys.executable, "-m", "rigsim.apps.cli", *base, "--out", str(tmp_path / "b"), "--controller-path",
          "examples", "--set", _custom("notch_pi:factory")], proj),
        ([str(Path(sys.executable).with_name("rigsim")), *base, "--out", str(tmp_path / "c"), "--controller-path",
          str(proj / "examples"), "--set", _custom("notch_pi:factory")], tmp_path),
    ]
    for cmd, cwd in runs:
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env, timeout=600)
        assert res.returncode == 0, (cmd[-1], res.stderr[-3000:])
        assert "Traceback" not in res.stderr


_PLUGIN_SETTINGS = '''
from typing import ClassVar
from pydantic import PositiveFloat
from rigsim.simulation.controller import SettingsTable

class PiSettings(SettingsTable):
    controller: ClassVar[str] = "mypi.controller:RegisteredPI"
    correction_limit_m: PositiveFloat = 5e-4
'''
_PLUGIN_CONTROLLER = '''
from python_pi import PythonPI
from rigsim.controllers.design.feedback import design

class RegisteredPI(PythonPI):
    name = "my_pi"

    @classmethod
    def from_settings(cls, ctx, table):
        d = design(ctx.rig, ctx.scenario.controllers.feedback)
        return cls(d.kp_m_per_N, d.ki_m_per_N_s, ctx.rig_period_s, table.correction_limit_m, ctx.S)
'''
_PLUGIN_CHECK = '''
import sys
from rigsim import load_scenario, run
from rigsim.base.errors import ScenarioError
try:
    load_scenario("imperfections", ["controllers.my_pi.corection_limit_m=1e-4"])
except ScenarioError as exc:
    print("refused:", exc)
sc = load_scenario("imperfections", ["duration_s=0.3", "controllers.my_pi.enabled=true"])
print("validated without importing the controller:", "mypi.controller" not in sys.modules)
r, off = run(sc), run(load_scenario("imperfections", ["duration_s=0.3"]))
print("rms:", r.metrics["force_fight_rms_N"], off.metrics["force_fight_rms_N"])
print("signal:", "my_pi/correction_m" in r.signals)
'''


@pytest.mark.slow  # pip-installs a package into the venv: an integration check
def test_an_installed_packages_controller_runs_from_its_own_scenario_table(tmp_path):
    """A package registers a controller as rigsim registers its own: an entry point of the group
    ``rigsim.controllers`` naming its table's model, which names the class. Its table is validated like
    rigsim's (a misspelt field: exit 2 with the near name) before its module loads, and it runs."""
    pkg = tmp_path / "mypi"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "settings.py").write_text(_PLUGIN_SETTINGS)
    (pkg / "controller.py").write_text(_PLUGIN_CONTROLLER)
    dist = tmp_path / "mypi-0.1.dist-info"  # what pip writes for an installed distribution
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: mypi\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[rigsim.controllers]\nmy_pi = mypi.settings:PiSettings\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(REPO / "examples")]))
    res = subprocess.run([sys.executable, "-c", _PLUGIN_CHECK], capture_output=True, text=True, cwd=tmp_path,
                         env=env, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    out = dict(line.split(": ", 1) for line in res.stdout.splitlines())
    assert "field 'controllers.my_pi.corection_limit_m': unknown field (did you mean 'correction_limit_m'?)" in out["refused"]
    assert out["validated without importing the controller"] == "True"
    assert out["signal"] == "True"
    on, off = map(float, out["rms"].split())
    assert on < 0.2 * off, (on, off)  # the registered PI compensates the injected mismatch


def test_the_run_summary_is_built_from_the_controllers_metrics():
    """The CLI's summary line names no controller: the registered ones add their clauses (the GRNN its
    identification error), and every ``*_warnings`` metric, a user controller's too, is printed."""
    from rigsim.apps.cli import _summary
    from rigsim.simulation.metrics import unstable

    m = {"force_fight_rms_N": 12.0, "force_fight_max_abs_N": 30.0, "duration_s": 1.0, "wall_time_s": 0.5,
         "real_time_factor": 2.0, "identification_error_rms_m": 2.5e-6, "identification_error_relative": 0.125,
         "my_pi_warnings": ["gain margin 3 dB is below the minimum"], "my_pi_stable": False}
    text = _summary("run", m)
    assert "GRNN identification error 2.50 µm (12.5 %)" in text
    assert "\n  warning: gain margin 3 dB is below the minimum" in text
    assert unstable(m) and not unstable({"feedback_stable": True, "my_pi_stable": None})
