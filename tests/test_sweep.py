"""Sweeps: grid, random and explicit points; local and Ray executors give the same table; failures are
results; dead workers are retried once; resumable; a point re-runs bit for bit."""

import csv
import importlib.util
import json
import os
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli, run_cli_in_process

from rigsim.apps.sweep import LocalExecutor, SweepRunner, load_sweep

SWEEP = '''
name = "small"
base = "uncompensated"
set = { duration_s = 0.1 }
metrics = ["force_fight_rms_N", "force_fight_max_abs_N"]
[grid]
"imperfections.ema1.lvdt_offset_m" = [0.0, 4e-5]
"imperfections.ema1.surface_clearance_m" = [0.0, 5e-5]
[[points]]
"rig.rates.physics_step_s" = 5e-4
"rig.rates.ecu_rate_Hz" = 2000.0
'''


def _write(tmp_path, text=SWEEP, name="small.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _table(folder: Path) -> list[dict]:
    with open(folder / "results.csv") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r.pop("wall_time_s")
    return rows


def test_local_sweep_records_failures_and_reproduces_points(tmp_path):
    res = run_cli("sweep", str(_write(tmp_path)), "--out", str(tmp_path / "s"), "--workers", "2")
    assert res.returncode == 0, res.stderr
    rows = _table(tmp_path / "s")
    assert len(rows) == 5
    assert rows[0]["status"] == "diverged" and "diverged at t =" in rows[0]["error"]
    assert all(r["status"] == "completed" for r in rows[1:])
    # a larger LVDT offset, a larger force fight (the grid varied what it says)
    by = {(float(r["imperfections.ema1.lvdt_offset_m"]), float(r["imperfections.ema1.surface_clearance_m"])): r
          for r in rows[1:]}
    assert float(by[(4e-5, 0.0)]["force_fight_rms_N"]) > 2 * float(by[(0.0, 0.0)]["force_fight_rms_N"])
    for f in ("results.parquet", "summary_force_fight_rms_N.png", "heatmap_force_fight_rms_N.png", "sweep.toml"):
        assert (tmp_path / "s" / f).exists(), f
    # any point re-runs bit for bit from its resolved scenario
    out = tmp_path / "p3"
    assert run_cli_in_process("run", str(tmp_path / "s" / "points" / "0003" / "scenario.toml"), "--out", str(out),
                              "--no-figures").returncode == 0
    m = json.loads((out / "metrics.json").read_text())
    assert repr(m["force_fight_rms_N"]) == rows[3]["force_fight_rms_N"]


def test_interrupted_sweep_resumes_without_rerunning_finished_points(tmp_path):
    sw = load_sweep(_write(tmp_path))
    runner = SweepRunner(sw, tmp_path / "s")
    runner.run(LocalExecutor(2))
    results = {i: tmp_path / "s" / "points" / f"{i:04d}" / "result.json" for i in range(len(sw))}
    stamps = {i: p.stat().st_mtime_ns for i, p in results.items()}
    results[2].unlink()  # as if the sweep had stopped before point 2 finished
    results[4].unlink()
    assert SweepRunner(sw, tmp_path / "s").prepare() == [2, 4]
    SweepRunner(sw, tmp_path / "s").run(LocalExecutor(2))
    assert all(results[i].stat().st_mtime_ns == stamps[i] for i in (0, 1, 3))
    assert results[2].exists() and results[4].exists()
    # another sweep into the same folder is refused
    other = load_sweep(_write(tmp_path, SWEEP.replace('name = "small"', 'name = "other"'), "o.toml"))
    with pytest.raises(Exception, match="holds another sweep"):
        SweepRunner(other, tmp_path / "s").prepare()


def test_a_dead_worker_is_retried_once_and_reported(tmp_path):
    """The fault is injected from here (tests/sweep_faults.py), not read by rigsim from the environment."""
    from sweep_faults import dying_point

    sw = load_sweep(_write(tmp_path))
    marker = tmp_path / "killed-once"
    rows = SweepRunner(sw, tmp_path / "a").run(LocalExecutor(2, point=partial(dying_point, "small-0002", str(marker))))
    assert marker.exists() and rows[2]["status"] == "completed"  # died once, retried, completed ...
    assert "a worker process died" in rows[2]["retried"]  # ... and said so
    # the others it may have been running are retried too, and fine (point 0 diverges by design)
    assert all(r["status"] == "completed" for r in rows[1:])
    rows = SweepRunner(sw, tmp_path / "b").run(LocalExecutor(2, point=partial(dying_point, "small-0003", "")))
    assert rows[3]["status"] == "failed" and "worker process died (after a retry)" in rows[3]["error"]
    assert [r["status"] for r in rows[1:3]] == ["completed", "completed"] and rows[4]["status"] == "completed"


def test_random_samples_are_seeded_and_latin_hypercube_stratified(tmp_path):
    text = '''
name = "mc"
base = "uncompensated"
seeds = "derived"
seed = 5
[random]
samples = 10
method = "latin_hypercube"
[random.parameters]
"imperfections.ema1.lvdt_offset_m" = { uniform = [-2e-5, 2e-5] }
"imperfections.ema2.lvdt_gain_error" = { normal = [0.0, 3e-4] }
'''
    a, b = load_sweep(_write(tmp_path, text, "mc.toml")), load_sweep(_write(tmp_path, text, "mc2.toml"))
    assert a.points == b.points and len(a) == 10
    u = (np.array([p["imperfections.ema1.lvdt_offset_m"] for p in a.points]) + 2e-5) / 4e-5
    assert sorted(np.floor(u * 10).astype(int)) == list(range(10))  # one sample per stratum
    seeds = [sc["seed"] for sc in a.scenarios]
    assert len(set(seeds)) == 10  # derived: a seed of its own per point


@pytest.mark.parametrize("n,d,seed", [(1, 1, 0), (10, 2, 5), (50, 4, 2026), (7, 9, 123)])
def test_the_latin_hypercube_is_scipys_bit_for_bit(n, d, seed):
    """rigsim.apps.sweep.latin_hypercube against scipy.stats.qmc.LatinHypercube, whose points it gives
    without scipy.stats' slow import (`rigsim list` would pay it), and the normal quantile against norm.ppf."""
    from scipy.stats import norm, qmc

    from rigsim.apps.sweep import Distribution, latin_hypercube

    ours = latin_hypercube(np.random.default_rng(seed).spawn(1)[0], n, d)
    np.testing.assert_array_equal(ours, qmc.LatinHypercube(d=d, seed=np.random.default_rng(seed)).random(n))
    u = np.clip(ours[:, 0], 1e-12, 1 - 1e-12)
    np.testing.assert_array_equal(Distribution(normal=[2.0, 3e-4]).ppf(ours[:, 0]), norm.ppf(u, loc=2.0, scale=3e-4))


def test_loading_the_shipped_sweeps_imports_no_scipy_stats():
    code = ("import sys; from rigsim.apps.sweep import load_sweep, shipped_sweeps; [load_sweep(n) for n in shipped_sweeps()];"
            "print('scipy.stats' in sys.modules)")
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stdout.strip() == "False", p.stderr


def test_bad_sweep_files_name_the_field_or_the_point(cli, tmp_path):
    res = cli("sweep", str(_write(tmp_path, SWEEP + "bogus = 1\n", "b1.toml")), "--out", str(tmp_path / "x"))
    assert res.returncode == 2 and "bogus" in res.stderr
    bad_point = SWEEP.replace('[[points]]', '[[points]]\n"imperfections.ema2.surface_clearance_m" = -1.0')
    res = cli("sweep", str(_write(tmp_path, bad_point, "b2.toml")), "--out", str(tmp_path / "y"))
    assert res.returncode == 2 and "point 0" in res.stderr and "surface_clearance_m" in res.stderr
    assert not (tmp_path / "y").exists()


@pytest.mark.slow  # five CLI processes (tens of seconds); the default tier's sweep tests refuse bad sweep files
def test_a_sweep_is_refused_in_a_folder_of_another_sweep_or_a_run(tmp_path):
    """More than the name and the size are compared: a sweep with other settings is refused, not let
    overwrite all results."""
    res = run_cli("sweep", str(_write(tmp_path)), "--out", str(tmp_path / "s"), "--workers", "1", "--no-figures")
    assert res.returncode == 0, res.stderr
    before = (tmp_path / "s" / "results.csv").read_text()
    other = SWEEP.replace("set = { duration_s = 0.1 }", "set = { duration_s = 0.15 }")  # same name, same points
    res = run_cli("sweep", str(_write(tmp_path, other, "other.toml")), "--out", str(tmp_path / "s"))
    assert res.returncode == 2 and "holds another sweep (the same name and size, other settings)" in res.stderr
    assert (tmp_path / "s" / "results.csv").read_text() == before
    run = run_cli("run", "uncompensated", "--set", "duration_s=0.01", "--no-figures", "--out", str(tmp_path / "r"))
    assert run.returncode == 0, run.stderr
    res = run_cli("sweep", str(_write(tmp_path)), "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and "is a run folder" in res.stderr and not (tmp_path / "r" / "points").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    res = run_cli("sweep", str(_write(tmp_path)), "--out", str(tmp_path / "mine"))
    assert res.returncode == 2 and "not empty" in res.stderr and sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["notes.txt"]


@pytest.mark.parametrize("metric, says", [("no_such_metric", "is not a metric a run reports"),
                                          ("force_fight_rms_n", "did you mean 'force_fight_rms_N'"),
                                          ("phase_margin_deg", "only with controllers.feedback.enabled")])
def test_a_metric_the_runs_do_not_report_is_refused_before_anything_runs(cli, tmp_path, metric, says):
    """Refused, not a silent column of NaN (and a summary figure of it)."""
    text = SWEEP.replace('metrics = ["force_fight_rms_N", "force_fight_max_abs_N"]', f'metrics = ["{metric}"]')
    res = cli("sweep", str(_write(tmp_path, text, "m.toml")), "--out", str(tmp_path / "m"))
    assert res.returncode == 2 and "field 'metrics'" in res.stderr and says in res.stderr, res.stderr
    assert not (tmp_path / "m").exists()
    ok = text.replace("set = { duration_s = 0.1 }", 'set = { duration_s = 0.1, "controllers.feedback.enabled" = true }')
    if metric == "phase_margin_deg":  # with the feedback on it is one
        assert load_sweep(_write(tmp_path, ok, "m2.toml")).spec.metrics == [metric]


@pytest.mark.slow  # seconds of Ray start-up
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="the cluster extra (ray) is not installed")
def test_ray_engine_gives_the_same_table_as_the_local_one(tmp_path):
    path = _write(tmp_path)
    assert run_cli("sweep", str(path), "--out", str(tmp_path / "local"), "--no-figures").returncode == 0
    res = run_cli("sweep", str(path), "--out", str(tmp_path / "ray"), "--engine", "ray", "--workers", "2",
              "--no-figures", timeout=600)
    assert res.returncode == 0, res.stderr
    assert _table(tmp_path / "local") == _table(tmp_path / "ray")


def test_a_ray_address_where_no_head_answers_is_refused_in_seconds(tmp_path):
    """`--address 127.0.0.1:1` would hang in Ray's own retries (for minutes, no end in sight); a port that answers but
    is no Ray head (here a web server) would too. Both are refused before Ray is asked, with or without
    the cluster extra installed, and nothing is written."""
    import http.server
    import socket
    import threading
    import time

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        closed = sock.getsockname()[1]
    web = http.server.HTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
    threading.Thread(target=web.serve_forever, daemon=True).start()
    path = _write(tmp_path)
    try:
        for address, says in ((f"127.0.0.1:{closed}", "nothing answers at"),
                              (f"ray://127.0.0.1:{closed}", "nothing answers at"),
                              (f"127.0.0.1:{web.server_port}", "not as a Ray head node"),
                              ("a-host-without-port", "expected HOST:PORT")):
            t0 = time.time()
            res = run_cli("sweep", str(path), "--out", str(tmp_path / "r"), "--engine", "ray", "--address", address)
            assert res.returncode == 2 and says in " ".join(res.stderr.split()), res.stderr
            assert time.time() - t0 < 60 and not (tmp_path / "r").exists()
    finally:
        web.shutdown()
        web.server_close()


@pytest.mark.parametrize("name", ["backlash_delay", "tolerances", "monitor_thresholds"])
def test_shipped_sweeps_load(name):
    sw = load_sweep(name)
    assert len(sw) >= 10 and os.path.basename(sw.source) == f"{name}.toml"


def _session_processes(sid: int) -> list[str]:
    """The live processes of session ``sid`` (zombies aside), as 'pid cmdline'."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            fields = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()
            if int(fields[3]) == sid and fields[0] != "Z":
                out.append(f"{d} " + Path(f"/proc/{d}/cmdline").read_text().replace("\0", " ")[:100])
        except (OSError, IndexError, ValueError):
            continue
    return out


@pytest.mark.slow  # two long points must be running when the sweep is killed
@pytest.mark.skipif(not Path("/proc").exists(), reason="reads /proc")
def test_a_sweep_killed_with_sigkill_leaves_no_process_behind(tmp_path):
    """Its forkserver, workers and resource tracker die with it: none runs on, busy."""
    import signal
    import subprocess
    import sys
    import time

    from rigsim.simulation.shipped import load_kernels

    # the forkserver loads (after a change: compiles, a long wait on a busy machine) these loops before
    # it forks any worker: compiled here first, so the wait below is for the workers, not for a compile
    load_kernels()
    long = SWEEP.replace("set = { duration_s = 0.1 }", "set = { duration_s = 300.0 }").split("[[points]]")[0]
    proc = subprocess.Popen([sys.executable, "-m", "rigsim.apps.cli", "sweep", str(_write(tmp_path, long)), "--out",
                             str(tmp_path / "s"), "--workers", "2"], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.time()
        # sweep, resource tracker, forkserver, 2 workers: seconds on an idle machine, far longer with the other
        # test worker busy: a bound to give up at, not a speed
        while len(_session_processes(proc.pid)) < 4 and time.time() - t0 < 300:
            time.sleep(0.2)
        time.sleep(2.0)
        # when workers are gone, what their points said (a point refused or failed ends its worker)
        said = [p.read_text()[:300] for p in sorted((tmp_path / "s").glob("points/*/result.json"))]
        assert len(_session_processes(proc.pid)) >= 4, (f"after {time.time() - t0:.0f} s",
                                                        _session_processes(proc.pid), said)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        t1 = time.time()
        while _session_processes(proc.pid) and time.time() - t1 < 5.0:
            time.sleep(0.1)
        assert not _session_processes(proc.pid), _session_processes(proc.pid)
    finally:
        for line in _session_processes(proc.pid):  # whatever is left, so that the test run does not leak it
            os.kill(int(line.split()[0]), signal.SIGKILL)


def test_a_sweeps_bad_set_is_said_with_the_set_and_a_scenario_field_points_to_set():
    from rigsim.base.errors import ScenarioError

    with pytest.raises(ScenarioError, match=r"^--set duration_s=0.3: field 'duration_s': unknown field .*--set "
                                            r"set\.duration_s="):
        load_sweep("backlash_delay", ["duration_s=0.3"])
    with pytest.raises(ScenarioError, match=r"^--set metrics=3: field 'metrics'"):
        load_sweep("backlash_delay", ["metrics=3"])
    assert load_sweep("backlash_delay", ["set.duration_s=0.3"]).spec.set["duration_s"] == 0.3


ROC_SWEEP = f"""
name = "roc_small"
base = "{(Path(__file__).resolve().parent.parent / "scenarios" / "monitored.toml").as_posix()}"
set = {{ duration_s = 3.0, "monitors.force_fight.enabled" = false, "monitors.tracking.enabled" = false, "monitors.load_cell.enabled" = false }}
metrics = ["fault_missed", "false_alarms", "duration_s", "fault_detection_latency_s"]

[grid]
"monitors.lvdt_resolver.threshold_m" = [3e-5, 1e-4]
faults = [[], [{{ kind = "lvdt", ema = 1, onset_s = 0.5, mode = "drift", rate_m_per_s = 5e-5 }}]]

[roc]
threshold = "monitors.lvdt_resolver.threshold_m"
"""


def test_the_roc_table_counts_detections_and_false_alarms_per_hour():
    from rigsim.outputs.figures import roc_table

    drift = [{"kind": "lvdt", "ema": 1, "mode": "drift", "rate_m_per_s": 5e-5}]
    rows = [dict(status="completed", thr=t, faults=f, duration_s=1800.0, false_alarms=fa, fault_missed=miss,
                 fault_detection_latency_s=lat)
            for t, f, fa, miss, lat in ((1.0, [], 2, None, None), (1.0, [], 1, None, None),
                                        (1.0, drift, 0, 0, 2.0), (1.0, drift, 0, 1, None),
                                        (2.0, [], 0, None, None), (2.0, drift, 0, 1, None))]
    rows.append(dict(rows[0], status="failed"))  # not counted
    rows.append(dict(rows[2], fault_missed=None))  # a fault that never applied: not counted
    table = roc_table(rows, "thr", "faults")
    assert [(r["threshold"], r["detection_rate"], r["false_alarms_per_hour"]) for r in table] == [(1.0, 0.5, 3.0),
                                                                                                  (2.0, 0.0, 0.0)]
    assert table[0]["fault"] == "lvdt drift 50 µm/s (EMA 1)" and table[0]["detection_latency_mean_s"] == 2.0
    # faults that differ in any field are two curves
    gains = [dict(rows[2], faults=[{"kind": "load_cell", "ema": 1, "mode": "gain", "gain": g}]) for g in (0.0, 1.01)]
    assert len({r["fault"] for r in roc_table(rows[:2] + gains, "thr", "faults")}) == 2


def test_a_roc_section_names_varied_fields_and_the_metrics_it_needs(tmp_path):
    from rigsim.base.errors import ScenarioError

    for old, new, says in (('threshold = "monitors.lvdt_resolver.threshold_m"', 'threshold = "seed"', "roc.threshold"),
                           ('"fault_missed", ', "", "roc: metrics must include fault_missed"),
                           ('threshold = "monitors.lvdt_resolver.threshold_m"',
                            'threshold = "monitors.lvdt_resolver.threshold_m"\nfault = "monitors.lvdt_resolver.threshold_m"',
                            "roc.fault: the values"),
                           ('"monitors.lvdt_resolver.threshold_m" = [3e-5, 1e-4]',
                            '"monitors.lvdt_resolver.threshold_m" = [3e-5, 1e-4]\n"monitors.passivation" = ["damping", "free"]',
                            None)):
        if says is None:  # a non-numeric threshold field
            text = ROC_SWEEP.replace(old, new).replace('threshold = "monitors.lvdt_resolver.threshold_m"',
                                                       'threshold = "monitors.passivation"')
            with pytest.raises(ScenarioError, match="roc.threshold: the values"):
                load_sweep(_write(tmp_path, text, "bad_roc.toml"))
            continue
        with pytest.raises(ScenarioError, match=says):
            load_sweep(_write(tmp_path, ROC_SWEEP.replace(old, new), "bad_roc.toml"))


@pytest.mark.slow  # 4 points locally and on Ray (Ray's start-up: seconds)
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="the cluster extra (ray) is not installed")
def test_a_threshold_sweep_gives_its_roc_locally_and_on_ray(tmp_path):
    path = _write(tmp_path, ROC_SWEEP, "roc_small.toml")
    res = run_cli("sweep", str(path), "--out", str(tmp_path / "local"))
    assert res.returncode == 0, res.stderr
    res = run_cli("sweep", str(path), "--out", str(tmp_path / "ray"), "--engine", "ray", "--workers", "2",
                  "--no-figures", timeout=600)
    assert res.returncode == 0, res.stderr
    assert _table(tmp_path / "local") == _table(tmp_path / "ray")
    with open(tmp_path / "local" / "roc.csv") as f:
        roc = {float(r["threshold"]): r for r in csv.DictReader(f)}
    assert float(roc[3e-5]["false_alarms_per_hour"]) > 0 and float(roc[3e-5]["detection_rate"]) == 1.0
    assert float(roc[1e-4]["false_alarms_per_hour"]) == 0.0
    assert (tmp_path / "local" / "roc.png").stat().st_size > 10_000
