"""The compiled rig loop (rigsim/core.py) against its own Python execution, and its failure reporting."""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rigsim import Simulator, load_scenario, run
from rigsim.base.errors import DivergenceError, ScenarioError

from conftest import REPO

# every branch of the loop: feedback, GRNN with three inputs, resolver feedback with quantisation,
# lead error, load-cell and LVDT imperfections, noise, a hinge moment and a force-fight reference
EVERY_BRANCH = ["duration_s=0.06", "log_rate_Hz=10000.0", "rig.sensors.position_feedback=\"resolver\"",
                "imperfections.ema1.lead_error_per_m=5e-4", "imperfections.ema2.lead_error_periodic_m=2e-6",
                "controllers.force_fight_reference={kind=\"step\", time_s=0.02, after=200.0}", "stages=[]"]

_PYTHON_RUN = """
import json, sys
import numpy as np
from rigsim import load_scenario, run
r = run(load_scenario("imperfections_compensated", json.loads(sys.argv[1])))
np.savez(sys.argv[2], **{k.replace("/", "|"): v for k, v in r.signals.items()},
         theta=r.controller("feedforward").net.theta, weights=r.arrays["grnn/weights_m"])
"""


def test_compiled_loop_equals_its_python_execution(tmp_path):
    """The same kernels run as Python (NUMBA_DISABLE_JIT=1) give the same samples to the last bit:
    what the compiler does (loads across the mj_step call, rounding, the kernels' arithmetic) changes
    nothing."""
    out = tmp_path / "python.npz"
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    proc = subprocess.run([sys.executable, "-c", _PYTHON_RUN, json.dumps(EVERY_BRANCH), str(out)], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    ref = np.load(out)
    res = run(load_scenario("imperfections_compensated", EVERY_BRANCH))
    assert len(res.signals["time_s"]) == 600
    assert np.abs(res.controller("feedforward").net.theta).max() > 0  # the network learnt
    for name, v in res.signals.items():
        np.testing.assert_array_equal(v, ref[name.replace("/", "|")], err_msg=name)
    np.testing.assert_array_equal(res.controller("feedforward").net.theta, ref["theta"])
    np.testing.assert_array_equal(res.arrays["grnn/weights_m"], ref["weights"])


def test_a_run_in_spans_equals_the_same_run_with_sinks_and_progress():
    """Spans of rig ticks resume exactly where they stopped: a run with progress reports and a sink
    (which change nothing in the physics) gives the same samples as one without."""
    sets = ["duration_s=0.3", "stages=[]"]
    a = run(load_scenario("learning_trajectory", sets))

    class Sink:
        rows = 0

        def write_block(self, t, rows):
            Sink.rows += len(rows)

        def write_series(self, name, t, v):
            pass

        def close(self, status, metrics=None):
            pass

    calls = []
    b = Simulator(load_scenario("learning_trajectory", sets)).run(progress=lambda t, w: calls.append(t),
                                                                   sinks=[Sink()])
    assert len(calls) >= 6 and Sink.rows == len(b.time_s)  # progress once per 50 ms span at most
    for name in a.signals:
        np.testing.assert_array_equal(a.signals[name], b.signals[name], err_msg=name)


def test_mujoco_resetting_a_bad_state_is_reported_as_a_divergence(tmp_path, monkeypatch):
    """MuJoCo resets the state when an acceleration is not finite and only records a warning; the
    run must not go on from the reset state as if nothing happened."""
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT in the working folder
    sc = load_scenario("uncompensated", ["duration_s=0.2"])
    sim = Simulator(sc)
    sim.data.qfrc_applied[sim.ids.hinge_dof] = math.nan  # nothing else writes it without lead error
    with pytest.raises(DivergenceError) as err:
        sim.run()
    # named at the very first step (MuJoCo's own warning time), not at the end of the span it is seen in;
    # the state that went bad, and the DOF MuJoCo flagged
    assert err.value.time_s == pytest.approx(sim.dt)
    assert "= nan (not finite)" in str(err.value)
    assert "MuJoCo: bad acceleration of surface_hinge (degree of freedom 0)" in str(err.value)


def test_a_divergence_is_timed_to_its_physics_step_not_its_log_row():
    """The bounds are checked every physics step, not at log rows only (every 10 physics steps at 1 kHz):
    a state that leaves its bound is caught at the step it does, whatever the log rate."""
    sets = ["rig.rates.physics_step_s=5e-4", "rig.rates.ecu_rate_Hz=2000.0", "duration_s=0.5"]
    times = []
    for rate in ("1000.0", "100.0"):
        with pytest.raises(DivergenceError) as err:
            Simulator(load_scenario("uncompensated", sets + [f"log_rate_Hz={rate}"])).run()
        times.append(err.value.time_s)
    assert times[0] == times[1] and round(times[0] / 5e-4) * 5e-4 == pytest.approx(times[0])


def test_a_changed_kernel_source_drops_the_caches_of_every_kernel_module(tmp_path):
    """numba would keep a caller's cache when only a callee's file changed: the stamp catches it."""
    from rigsim.engine.kernel_cache import drop_stale_caches

    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("x = 1\n")
    b.write_text("y = 1\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    stamp = cache / "stamp"

    def cached():
        for name in ("a.f-3.py311.nbi", "a.f-3.py311.1.nbc", "b.g-1.py311.nbi"):
            (cache / name).write_text("")

    cached()
    assert drop_stale_caches((a, b), stamp) and not list(cache.glob("*.nb?"))  # no stamp yet
    cached()
    assert not drop_stale_caches((a, b), stamp) and len(list(cache.glob("*.nb?"))) == 3
    b.write_text("y = 2\n")  # only the callee's file changes
    assert drop_stale_caches((a, b), stamp) and not list(cache.glob("*.nb?"))
    (cache / "other.pyc").write_text("")
    cached()
    b.write_text("y = 3\n")
    drop_stale_caches((a, b), stamp)
    assert (cache / "other.pyc").exists()  # only numba's files go


_TORQUE_RUN = """
import sys
from pathlib import Path
from rigsim import load_scenario, run
r = run(load_scenario("uncompensated", ["duration_s=0.05", "sensors.noise=false"]))
print(repr(float(abs(r.signals["ema1/motor/torque_N_m"]).max())))
"""


@pytest.mark.slow
def test_editing_a_callee_kernel_changes_what_the_compiled_loop_runs(tmp_path):
    """End to end in a copy of the tree: double the PMSM's torque in motor.py only, and the loop in
    core.py (which compiles pmsm_step into itself) must run the new code."""
    from rigsim.engine import kernel_cache

    kernel_cache.copy_source_tree(tmp_path, shipped_cache=False)

    def peak_torque():
        env = kernel_cache.child_env(tmp_path, RIGSIM_CACHE_DIR=str(tmp_path / "loops"))
        p = subprocess.run([sys.executable, "-c", _TORQUE_RUN], cwd=tmp_path, env=env, capture_output=True,
                           text=True, timeout=600)
        assert p.returncode == 0, p.stderr
        return float(p.stdout.strip().splitlines()[-1])

    before = peak_torque()
    motor = tmp_path / "rigsim" / "blocks" / "motor.py"
    src = motor.read_text()
    assert "    return p.torque_per_amp_N_m_per_A * mean\n" in src
    motor.write_text(src.replace("    return p.torque_per_amp_N_m_per_A * mean\n",
                                 "    return 2.0 * p.torque_per_amp_N_m_per_A * mean\n"))
    after = peak_torque()
    assert after != pytest.approx(before, rel=0.05)  # the doubled torque changes the run


@pytest.mark.parametrize("log_rate_Hz", [1000.0, 10000.0, 2000.0])
def test_log_samples_are_stamped_at_their_time(log_rate_Hz):
    """Row k holds the state after physics step k * log_div and says t = k / log_rate: a 0.1 s run's
    last sample is at 0.1 s (not 0.0991, as a row stamped one step late would say)."""
    r = run(load_scenario("uncompensated", ["duration_s=0.1", f"log_rate_Hz={log_rate_Hz}"]))
    t = r.time_s
    expect = np.arange(1, len(t) + 1) / log_rate_Hz
    assert len(t) == round(0.1 * log_rate_Hz)
    np.testing.assert_allclose(t, expect, rtol=0, atol=1e-12)
    assert r.metrics["duration_s"] == pytest.approx(0.1, abs=1e-12)


def test_every_plant_signal_of_a_row_is_the_state_after_its_physics_step():
    """At 10 kHz (a row per physics step) MuJoCo's implicit step moves the angle by the end speed times
    the step, so the speed a row logs is the angle's backward difference: stamped at its time like the
    angle (a speed from the step's start is one step older)."""
    r = run(load_scenario("uncompensated", ["duration_s=0.2", "log_rate_Hz=10000",
                                            'position={kind="step", time_s=0.05, after=0.002}']))
    dt = r.time_s[1] - r.time_s[0]
    for e in ("ema1", "ema2"):
        phi, w = r.signals[f"{e}/motor/angle_rad"], r.signals[f"{e}/motor/speed_rad_s"]
        assert np.max(np.abs(w)) > 10.0
        np.testing.assert_allclose(w[1:], np.diff(phi) / dt, rtol=0, atol=1e-9 * np.max(np.abs(w)) + 1e-9)


def test_a_non_finite_state_is_named_with_its_ema():
    """A non-finite motor speed names the EMA and the speed (not 'surface/deflection_rad or
    motor/speed_rad_s'); a non-finite deflection, or one past its bound, the surface."""
    from rigsim.engine import core

    sim = Simulator(load_scenario("uncompensated", ["duration_s=0.01"]))
    sim.reset()
    loop = sim._loop
    ema2 = sim.ids.emas["ema2"]
    sim.data.qvel[ema2.motor_dof] = np.nan
    core.check_divergence(loop.views, loop.rig, loop.emas)
    st = loop.state
    assert core.DIVERGED_STATES[int(st.diverged)] == "motor/speed_rad_s (not finite)" and int(st.diverged_ema) == 1
    with pytest.raises(DivergenceError, match="ema2/motor/speed_rad_s"):
        sim._check(loop)
    st.diverged = 0
    sim.data.qvel[ema2.motor_dof] = 0.0
    for value in (np.inf, 1.6):  # not finite, or past a quarter turn (the surface's bound, π/2)
        loop.state.diverged = 0
        sim.data.qpos[sim.ids.hinge_qpos] = value
        core.check_divergence(loop.views, loop.rig, loop.emas)
        assert core.DIVERGED_STATES[int(loop.state.diverged)] == "surface/deflection_rad"
        assert float(loop.state.divergence_bound) == pytest.approx(np.pi / 2)


def _anonymous_MiB() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    pytest.skip("no /proc/self/status RssAnon")


def test_a_long_run_maps_its_log_from_disk_with_the_same_samples(tmp_path, monkeypatch):
    """A run holds its log in memory once, not three times over (log rows, a matrix, the result's
    columns): the result's columns are the only copy, and a long run's log and result are files mapped
    from disk (unlinked at once): the same samples, bit for bit, with the anonymous memory they hold a
    fraction of their size."""
    import gc

    from rigsim.simulation.log_store import is_mapped

    monkeypatch.setenv("RIGSIM_LOG_DIR", str(tmp_path))
    sets = ["duration_s=20.0", "log_rate_Hz=10000.0"]
    held, results = {}, {}
    for storage in ("memory", "disk"):
        gc.collect()
        a0 = _anonymous_MiB()
        results[storage] = Simulator(load_scenario("uncompensated", sets), log_storage=storage).run()
        gc.collect()
        held[storage] = _anonymous_MiB() - a0
    mem, disk = results["memory"], results["disk"]
    assert set(mem.signals) == set(disk.signals)
    for name in mem.signals:
        np.testing.assert_array_equal(mem.signals[name], disk.signals[name], err_msg=name)
    size_MiB = sum(v.nbytes for v in mem.signals.values()) / 2**20
    assert size_MiB > 50  # 20 s at 10 kHz: big enough to see
    assert is_mapped(disk.signals["ema1/rod/position_m"]) and not is_mapped(mem.signals["ema1/rod/position_m"])
    assert held["memory"] > 0.8 * size_MiB and held["disk"] < 0.3 * size_MiB, (held, size_MiB)
    assert not list(tmp_path.iterdir())  # the mapped files are unlinked: nothing to clean up, even after a kill


def test_auto_log_storage_follows_the_size_and_a_full_log_disk_is_refused(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    from rigsim.simulation import simulator as simmod

    monkeypatch.setenv("RIGSIM_LOG_DIR", str(tmp_path))
    assert Simulator(load_scenario("uncompensated", ["duration_s=1.0"])).log_dir is None
    monkeypatch.setattr(simmod, "LOG_IN_MEMORY_MAX_BYTES", 1e5)  # 1 s: about 0.9 MB
    assert Simulator(load_scenario("uncompensated", ["duration_s=1.0"])).log_dir == tmp_path
    Usage = namedtuple("Usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(1e9, 1e9 - 1e5, 1e5))
    with pytest.raises(ScenarioError, match=r"duration_s.*for its log \(mapped from .*free"):
        Simulator(load_scenario("uncompensated", ["duration_s=1.0"]))
    monkeypatch.undo()
    monkeypatch.setenv("RIGSIM_LOG_DIR", str(tmp_path / "missing"))
    with pytest.raises(ScenarioError, match="log folder .*missing.* cannot be used"):
        Simulator(load_scenario("uncompensated", ["duration_s=1.0"]), log_storage="disk")


def test_log_row_writes_every_field_of_every_log_record():
    """A signal added to rigsim.engine.signals but left unwritten by core.log_row would log its initial
    value silently: every field of the rig's and each EMA's log row is written (a NaN placed there first
    does not survive)."""
    from rigsim.engine import core
    from rigsim.engine.signals import EMA_LOG, RIG_LOG

    sim = Simulator(load_scenario("triplex", ["duration_s=0.01"]))
    sim.reset()
    loop = sim._loop
    st = loop.state
    row = int(st.row)
    for name in RIG_LOG.fields:
        loop.log.rig[name][row] = np.nan
    for name in EMA_LOG.fields:
        loop.log.emas[name][row, :] = np.nan
    getattr(core.log_row, "py_func", core.log_row)(loop.views, loop.rig, loop.emas, loop.loads, loop.log, loop.io)
    assert int(st.row) == row + 1
    unwritten = [f"rig {n}" for n in RIG_LOG.fields if not np.isfinite(loop.log.rig[n][row])]
    unwritten += [f"{e} {n}" for n in EMA_LOG.fields for k, e in enumerate(sim.ema_names)
                  if not np.isfinite(loop.log.emas[n][row, k])]
    assert not unwritten, unwritten
