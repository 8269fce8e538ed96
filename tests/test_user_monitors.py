"""A monitor written by a user (``[[monitors.custom]]``): built and run as a controller that corrects nothing,
its requests acted on by the rig computer at its next tick (examples/rate_monitor.py)."""

import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import run_cli_in_process
from rigsim import load_scenario, run

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # examples/ (a user's monitors) import from the repository root

STUCK = ['faults=[{kind="lvdt", ema=1, onset_s=1.0, mode="stuck"}]']
BASE = ["duration_s=1.5", "monitors.lvdt_resolver.enabled=false"]


def _monitor(**settings) -> str:
    inner = ", ".join(f'{k}={v!r}'.replace("'", '"') for k, v in settings.items())
    return f'monitors.custom=[{{object="examples.rate_monitor:factory", settings={{{inner}}}}}]'


def test_a_user_monitor_passivates_after_its_confirmation_and_one_rig_tick():
    """A stuck LVDT on a moving rod: the rate residual is above the threshold from the fault's first tick,
    so the alarm confirms ``confirmation_s`` later and the rig computer acts on it at the next tick."""
    sc = load_scenario("lvdt_drift", BASE + STUCK + [_monitor(confirmation_s=0.01, way="python")])
    r = run(sc)
    t_rig = 1.0 / sc.rig_parameters().rates.rig_rate_Hz
    alarms = [e for e in r.events if e["kind"] == "alarm"]
    assert alarms[0]["monitor"] == "rate_monitor" and alarms[0]["ema"] == 1
    assert r.metrics["fault_detection_latency_s"] == pytest.approx(0.01 + t_rig, abs=1e-9)
    assert r.metrics["passivation_latency_s"] == pytest.approx(0.01 + t_rig, abs=1e-9)
    assert r.metrics["passivated_faulty_ema"] == 1
    # once EMA 1 is passivated the force-fight monitor rests: one EMA left is load sharing, not a fight
    assert not any(e["monitor"] == "force_fight" for e in alarms)


def test_a_user_monitor_runs_the_same_compiled_and_as_python():
    compiled = run(load_scenario("lvdt_drift", BASE + STUCK + [_monitor(way="compiled")]))
    python = run(load_scenario("lvdt_drift", BASE + STUCK + [_monitor(way="python")]))
    assert compiled.events == python.events
    for name, values in compiled.signals.items():
        np.testing.assert_array_equal(python.signals[name], values, err_msg=name)


def test_a_user_monitor_that_does_not_fire_changes_nothing_else_in_the_run():
    sets = ["duration_s=1.5"]
    plain = run(load_scenario("monitored", sets))
    watched = run(load_scenario("monitored", sets + [_monitor()]))
    assert watched.events == [] and watched.metrics["false_alarms"] == 0
    assert set(watched.signals) - set(plain.signals) == {"rate_monitor/ema1_residual_m_per_s",
                                                         "rate_monitor/ema2_residual_m_per_s"}
    for name, values in plain.signals.items():
        np.testing.assert_array_equal(watched.signals[name], values, err_msg=name)
    # the healthy margin of the example's default threshold (2 mm/s)
    assert np.abs(watched.signals["rate_monitor/ema1_residual_m_per_s"]).max() < 1e-3


def test_a_bad_user_monitor_is_refused_naming_its_field(tmp_path):
    for sets, field in (([_monitor(widht=1.0)], "monitors.custom settings: unknown 'widht'"),
                        (['monitors.custom=[{object="examples.nothing_here:factory"}]'], "monitors.custom[0].object"),
                        (["monitors.enabled=false", _monitor()], "monitors.enabled = true")):
        res = run_cli_in_process("run", "monitored", "--set", "duration_s=0.5", *[a for s in sets for a in ("--set", s)],
                                 "--out", str(tmp_path / "run"))
        assert res.returncode == 2 and field in res.stderr, (sets, res.stderr)
        assert not (tmp_path / "run").exists()


def test_user_code_that_raises_is_said_as_the_scenarios_error_naming_it(tmp_path):
    """A factory that raises, or a monitor that raises mid-run: exit 2 naming ``monitors.custom[k]`` (and
    the simulated time), no traceback, no run folder."""
    sys.path.insert(0, str(REPO / "tests" / "user_code"))
    for settings, words in (("{fail=true}", ["monitors.custom[0]", "KeyError", "factory"]),
                            ("{at=0.3}", ["monitors.custom[0]", "ZeroDivisionError", "t = 0.3000 s"])):
        res = run_cli_in_process("run", "monitored", "--set", "duration_s=1.0", "--set",
                                 f'monitors.custom=[{{object="faulty_monitors:raising_factory", settings={settings}}}]',
                                 "--no-figures", "--out", str(tmp_path / "run"))
        assert res.returncode == 2 and all(w in res.stderr for w in words), res.stderr
        assert "Traceback" not in res.stderr and not (tmp_path / "run").exists()


def test_a_monitor_corrects_nothing_whatever_it_writes():
    sys.path.insert(0, str(REPO / "tests" / "user_code"))
    sets = ["duration_s=0.5"]
    plain = run(load_scenario("monitored", sets))
    writer = run(load_scenario("monitored", sets + ['monitors.custom=[{object="faulty_monitors:corrects_factory"}]']))
    for name, values in plain.signals.items():
        np.testing.assert_array_equal(writer.signals[name], values, err_msg=name)


def test_two_emas_passivated_in_one_tick_leave_the_others_on_their_set():
    """Four EMAs, two LVDT biases at the same instant: both passivated at the same tick, the events say which
    EMAs each switch leaves, and the pair left goes on compensated (its state mapped once, from the four)."""
    faults = ('faults=[{kind="lvdt", ema=1, onset_s=1.0, mode="bias", size_m=5e-4}, '
              '{kind="lvdt", ema=3, onset_s=1.0, mode="bias", size_m=-5e-4}]')
    r = run(load_scenario("triplex_fault", ["duration_s=1.6", "rig.ema_count=4", faults]))
    re_ = [(e["time_s"], e["what"]) for e in r.events if e["kind"] == "reconfiguration"]
    assert [w for _, w in re_] == ["EMAs 2, 3, 4 go on with the force-fight compensation of their set",
                                   "EMAs 2, 4 go on with the force-fight compensation of their set"]
    assert re_[0][0] == re_[1][0]
    # the same as with the second switch a tick later (two maps, one a tick): a map made wrong by the
    # second switch of the tick would double what carries over
    later = run(load_scenario("triplex_fault", ["duration_s=1.6", "rig.ema_count=4",
                                                faults.replace("onset_s=1.0, mode=\"bias\", size_m=-5e-4",
                                                               "onset_s=1.0005, mode=\"bias\", size_m=-5e-4")]))
    t_later = [e["time_s"] for e in later.events if e["kind"] == "reconfiguration"]
    assert len(t_later) == 2 and t_later[1] > t_later[0]

    def pair_rms(res, t0):
        t, ff = res.time_s, res.signals["force_fight/true_N"]
        w = (t > t0 + 0.15) & (t < t0 + 0.4)
        return float(np.sqrt(np.mean(ff[w] ** 2)))

    assert pair_rms(r, re_[1][0]) == pytest.approx(pair_rms(later, t_later[1]), rel=0.15)
