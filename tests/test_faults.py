"""Faults, monitors and redundancy management, each against a closed form or an independent computation."""

import math

import numpy as np
import pytest

from conftest import run_cli_in_process
from rigsim import Simulator, load_scenario, run
from rigsim.blocks.faults import MOTOR_OPEN, MOTOR_SHORT
from rigsim.blocks.monitors import ALARM_LVDT_RESOLVER
from rigsim.engine.signals import HEALTH_EMA_SIGNALS, HEALTH_RIG_SIGNALS
from rigsim.simulation.scenario import default_scenario, shipped_scenarios

QUIET = ("sensors.noise=false", "sensors.quantization=false")
FAULT_SCENARIOS = ("jam", "ecu_loss", "lvdt_drift", "load_cell_failure", "triplex_fault")


def _still(duration_s: float, *sets: str):
    """The default rig, two nominal EMAs at rest (no references, no imperfections), no noise: a static
    rig for the closed forms."""
    return default_scenario([f"duration_s={duration_s}", *QUIET, *sets])


def _at(r, name: str, t_s: float) -> float:
    return float(r.signals[name][np.searchsorted(r.time_s, t_s)])


def test_a_fault_that_does_not_fit_the_rig_or_its_part_is_refused_naming_the_field(tmp_path):
    for sets, field in ((['faults=[{kind="jam", ema=3, onset_s=1.0}]'], "faults[0].ema"),
                        (['faults=[{kind="jam", ema=1, onset_s=-1.0}]'], "faults[0].onset_s"),
                        (['faults=[{kind="jam", ema=1, onset_s=5.0}]'], "faults[0].onset_s"),
                        (['faults=[{kind="jam", ema=1, onset_s=0.9999}]'], "faults[0].onset_s"),  # after the last tick
                        (['faults=[{kind="lvdt", ema=1, onset_s=0.1, mode="bias"}]'], "faults[0]"),
                        (['faults=[{kind="lvdt", ema=1, onset_s=0.1, mode="drift", rate_m_per_s=1e-4, size_m=-1e-3}]'],
                         "faults[0]"),
                        (['faults=[{kind="seize", ema=1, onset_s=0.1}]'], "faults[0]"),
                        (["monitors.tracking.threshold_m=0"], "monitors.tracking.threshold_m")):
        res = run_cli_in_process("run", "uncompensated", "--set", "duration_s=1", *[a for s in sets for a in ("--set", s)],
                                 "--out", str(tmp_path / "run"))
        assert res.returncode == 2 and field in res.stderr, (sets, res.stderr)
        assert not (tmp_path / "run").exists()


def test_monitors_that_do_not_fire_leave_a_healthy_run_unchanged_bit_for_bit():
    sets = ["duration_s=1.5", "controllers.feedback.enabled=true"]
    plain = run(load_scenario("imperfections", sets))
    watched = run(load_scenario("imperfections", sets + ["monitors.enabled=true"]))
    assert watched.events == [] and watched.metrics["false_alarms"] == 0
    health = {s.name for s in HEALTH_RIG_SIGNALS} | {f"{e}/{s.name}" for e in ("ema1", "ema2") for s in HEALTH_EMA_SIGNALS}
    assert set(watched.signals) - set(plain.signals) == health and "monitor/force_fight_N" not in plain.signals
    for name, values in plain.signals.items():
        np.testing.assert_array_equal(watched.signals[name], values, err_msg=name)


@pytest.mark.slow  # a run per shipped scenario; the default tier holds `monitored`'s false_alarms = 0 (golden)
@pytest.mark.parametrize("name", [n for n in shipped_scenarios() if n not in FAULT_SCENARIOS])
def test_no_monitor_raises_an_alarm_on_a_healthy_shipped_scenario(name):
    """The default thresholds hold on every shipped scenario's healthy run (its first stage, 3 s)."""
    sc = load_scenario(name, ["monitors.enabled=true"])
    sc = sc.stage_scenario(0) if sc.stages else sc
    r = run(sc.model_copy(update={"duration_s": min(sc.duration_s, 3.0)}))
    assert r.events == [], r.events
    assert r.metrics["false_alarms"] == 0
    assert not np.any(r.signals["monitor/corrections_held"]), "a load-cell monitor held the corrections"


def test_a_step_fault_is_detected_after_the_bus_latency_and_the_confirmation_time():
    """A load-cell bias of 20 kN: the force-fight monitor's first tick above its threshold is the first
    tick the biased sample reaches the rig computer (the bus latency after the fault's tick), and it
    confirms the confirmation time later, to the tick."""
    onset = 0.30013
    r = run(_still(0.6, f'faults=[{{kind="load_cell", ema=1, onset_s={onset}, mode="bias", size_N=20000.0}}]',
                   "monitors.enabled=true", "monitors.load_cell.enabled=false"))
    T = 1.0 / r.rig.rates.rig_rate_Hz
    latency_ticks = round(r.rig.rates.bus_latency_s / T)
    applied = math.ceil(onset / T - 1e-9) * T
    confirm = math.ceil(r.scenario.monitors.force_fight.confirmation_s / T - 1e-9) * T
    assert r.metrics["fault_onset_s"] == pytest.approx(applied, abs=1e-12)
    assert r.metrics["force_fight_monitor_latency_s"] == pytest.approx(latency_ticks * T + confirm, abs=1e-9)


def test_a_gross_wrong_reading_is_caught_by_the_unfiltered_level_after_the_bus_latency_and_its_confirmation():
    """A load-cell bias far above the gross threshold: the load-cell monitor's first tick above its
    unfiltered level is the tick the biased sample reaches the rig computer, and it confirms the gross
    confirmation time later, to the tick; the filtered level alone takes longer."""
    onset = 0.30013
    sets = (f'faults=[{{kind="load_cell", ema=1, onset_s={onset}, mode="bias", size_N=8000.0}}]',
            "monitors.enabled=true", "monitors.force_fight.enabled=false")
    r = run(_still(0.6, *sets))
    T = 1.0 / r.rig.rates.rig_rate_Hz
    lc = r.scenario.monitors.load_cell
    confirm = math.ceil(lc.gross_confirmation_s / T - 1e-9) * T
    assert r.metrics["load_cell_monitor_latency_s"] == pytest.approx(round(r.rig.rates.bus_latency_s / T) * T + confirm,
                                                                     abs=1e-9)
    filtered = run(_still(0.6, *sets, "monitors.load_cell.gross_threshold_N=1e6"))
    assert filtered.metrics["load_cell_monitor_latency_s"] > r.metrics["load_cell_monitor_latency_s"] + lc.confirmation_s


def test_a_jam_gives_the_force_fight_of_the_stiffness_chain():
    """EMA 1 seized, EMA 2 moves its rod by Δx: the surface sits where the seized chain (attachment,
    gearbox and screw, link in series: k_1) and the healthy one (attachment and link: k_2; its gearbox
    is inside its position loop) balance, ΔF = F_1 − F_2 = ±2·Δx·k_1·k_2/(k_1 + k_2)."""
    dx = 1e-4
    sc = _still(1.6, 'faults=[{kind="jam", ema=1, onset_s=0.2}]',
                f'position={{kind="step", time_s=0.5, after={dx}}}')
    r = run(sc)
    rig = r.rig
    k_h, k_s, k_gb = rig.structure_attachment.stiffness, rig.surface_attachment.stiffness, rig.ema.drivetrain.stiffness_N_per_m
    k1 = 1.0 / (1.0 / k_h + 1.0 / k_gb + 1.0 / k_s)
    k2 = 1.0 / (1.0 / k_h + 1.0 / k_s)
    expected = 2.0 * dx * k1 * k2 / (k1 + k2)
    before = _at(r, "force_fight/true_N", 0.45)
    assert abs(abs(_at(r, "force_fight/true_N", 1.5) - before) - expected) < 5e-3 * expected
    # the seized rod gives only the gearbox and screw's compliance under its share of the fight
    moved = abs(_at(r, "ema1/rod/position_m", 1.5) - _at(r, "ema1/rod/position_m", 0.45))
    assert moved == pytest.approx(0.5 * expected / k_gb, rel=0.02)


def test_a_disconnected_ema_carries_nothing_and_the_other_holds_the_hinge_moment():
    """Statics without dry friction (with it, EMA 1's position loop hunts slowly under the doubled load):
    F_1 = T_h / l once EMA 2's link is broken, T_h / (2 l) before."""
    moment = 1000.0
    r = run(_still(2.0, f"hinge_moment={{kind=\"constant\", value={moment}}}", "rig.ema.drivetrain.friction=false",
                   'faults=[{kind="disconnect", ema=2, onset_s=0.3}]'))
    after = r.time_s > 0.3 + 1e-9
    assert np.all(r.signals["ema2/force_N"][after] == 0.0)
    lever = r.rig.surface.lever_arm_m
    assert abs(_at(r, "ema1/force_N", 0.25)) == pytest.approx(moment / lever / 2.0, rel=1e-3)
    assert abs(_at(r, "ema1/force_N", 1.9)) == pytest.approx(moment / lever, rel=1e-3)


def test_an_ecu_loss_with_open_windings_leaves_no_current_and_no_torque():
    r = run(_still(0.5, 'faults=[{kind="ecu_loss", ema=2, onset_s=0.2, windings="open"}]'))
    after = r.time_s > 0.2 + 1e-9
    for name in ("ema2/motor/current_q_A", "ema2/motor/current_d_A", "ema2/motor/torque_N_m"):
        assert np.all(r.signals[name][after] == 0.0), name
    assert np.all(r.signals["ema2/motor/mode"][after] == MOTOR_OPEN)


def test_the_damping_mode_torque_is_the_pmsm_short_circuit_torque_through_the_damping_resistor():
    """In damping mode (v = 0, the windings closed through R_d) the steady current of Eq. 2-3 with the d
    axis is i = −j·ω_e·ψ/(R + R_d + j·ω_e·L), so T = 1.5·k_t·i_q = −1.5·k_t·ω_e·ψ·R'/(R'² + (ω_e·L)²): the
    logged torque against the logged speed (the electrical time constant L/R', 50 µs, is far below the
    speed's)."""
    r = run(load_scenario("ecu_loss", ["duration_s=4.0"]))
    mot = r.rig.ema.motor
    s = r.signals
    on = (s["ema1/motor/mode"] == MOTOR_SHORT) & (np.abs(s["ema1/motor/speed_rad_s"]) > 20.0)
    assert np.count_nonzero(on) > 500
    w = s["ema1/motor/speed_rad_s"][on]
    we, R = mot.pole_pairs * w, mot.resistance_ohm + mot.damping_resistance_ohm
    k_t = mot.pole_pairs * mot.pm_flux_Wb
    expected = -1.5 * k_t * we * mot.pm_flux_Wb * R / (R ** 2 + (we * mot.inductance_q_H) ** 2)
    np.testing.assert_allclose(s["ema1/motor/torque_N_m"][on], expected, rtol=0.02, atol=1e-4)


def test_an_lvdt_bias_gives_the_static_force_fight_of_eq_10():
    """A bias b on EMA 1's LVDT is an offset from its onset: once settled, the force fight is the static
    force fight Eq. 10 gives for an LVDT offset b (the ground truth the simulator computes in closed
    form for that imperfection)."""
    b = 2e-5
    fault = run(_still(1.5, f'faults=[{{kind="lvdt", ema=1, onset_s=0.3, mode="bias", size_m={b}}}]'))
    offset = run(_still(1.5, f"imperfections.ema1.lvdt_offset_m={b}"))
    eq10 = _at(offset, "truth/static_force_fight_N", 1.4)
    assert abs(eq10) > 500.0
    assert _at(fault, "force_fight/true_N", 1.4) == pytest.approx(eq10, rel=0.01)
    assert abs(_at(fault, "force_fight/true_N", 0.25)) < 0.01 * abs(eq10)  # nothing before the onset
    # the faulty run's own ground truth: the same closed form, from the fault's applied onset
    truth = fault.signals["truth/fault/static_force_fight_N"]
    assert np.all(truth[fault.time_s < 0.3 - 1e-9] == 0.0)
    assert _at(fault, "truth/fault/static_force_fight_N", 1.4) == pytest.approx(eq10, rel=1e-9)
    assert [e["what"] for e in fault.events if e["kind"] == "fault"] == ["fault: lvdt bias 0.02 mm on EMA 1"]


def test_the_truth_of_an_lvdt_drift_follows_its_growth_and_an_intermittent_fault_its_on_phases():
    """A slow drift up to its size: the rig follows it quasi-statically, so the true force fight is the
    closed form along the ramp and after it; an intermittent bias: the truth is the bias's in the on
    phases and zero in the off phases, as the loop applies it."""
    from rigsim.blocks.faults import sensor_fault_on
    from rigsim.model.truth import sensor_fault_on_along

    r = run(_still(1.6, 'faults=[{kind="lvdt", ema=2, onset_s=0.2, mode="drift", rate_m_per_s=2e-5, size_m=1e-5}]'))
    truth = r.signals["truth/fault/static_force_fight_N"]
    full = _at(r, "truth/fault/static_force_fight_N", 1.5)
    assert abs(full) > 250.0
    assert _at(r, "truth/fault/static_force_fight_N", 0.45) == pytest.approx(0.5 * full, rel=0.02)  # half way up
    settled = r.time_s > 1.0
    np.testing.assert_allclose(r.signals["force_fight/true_N"][settled], truth[settled], rtol=0.01)
    # the array law against the loop's kernel, on an intermittent fault's times
    f = load_scenario("uncompensated", ['faults=[{kind="lvdt", ema=1, onset_s=0.1, mode="bias", size_m=1e-5, '
                                        'period_s=0.05, on_s=0.02, duration_s=0.33}]']).faults[0]
    t = np.arange(0.0, 0.6, 2.5e-4)
    law = getattr(sensor_fault_on, "py_func", sensor_fault_on)
    expected = [tt >= 0.1 - 1e-12 and law(0.1, f.duration_s, f.period_s, f.on_s, tt) for tt in t]
    np.testing.assert_array_equal(sensor_fault_on_along(f, 0.1, t), expected)


def test_the_truth_of_a_load_cell_fault_is_where_an_integrating_compensation_settles():
    """A load-cell gain G on EMA 1 under the PI (monitors off), the EMAs sharing a hinge load: the PI
    nulls G·F_1 − F_2 with F_1 + F_2 the load, so F_1 − F_2 = (1 − G)/(1 + G)·(F_1 + F_2); the logged truth
    gives it, and the rig settles on it."""
    gain = 1.3
    r = run(_still(2.5, 'hinge_moment={kind="constant", value=800.0}', "controllers.feedback.enabled=true",
                   f'faults=[{{kind="load_cell", ema=1, onset_s=0.5, mode="gain", gain={gain}}}]'))
    load = _at(r, "ema1/force_N", 2.4) + _at(r, "ema2/force_N", 2.4)
    closed = (1.0 - gain) / (1.0 + gain) * load
    assert abs(closed) > 100.0
    assert _at(r, "truth/fault/compensated_force_fight_N", 2.4) == pytest.approx(closed, rel=1e-6)
    assert _at(r, "force_fight/true_N", 2.4) == pytest.approx(closed, rel=0.02)
    assert np.all(r.signals["truth/fault/compensated_force_fight_N"][r.time_s < 0.5 - 1e-9] == 0.0)


def test_a_stuck_lvdt_is_caught_by_the_lvdt_resolver_monitor_and_the_ema_passivated():
    r = run(load_scenario("monitored", ["duration_s=4.0", 'faults=[{kind="lvdt", ema=1, onset_s=1.0, mode="stuck"}]']))
    assert r.metrics["lvdt_resolver_monitor_latency_s"] is not None
    assert r.metrics["passivated_faulty_ema"] == 1
    stuck = r.signals["ema1/lvdt/position_m"][(r.time_s > 1.0 + 1e-9) & (r.time_s < 1.0 + r.metrics["passivation_latency_s"])]
    assert np.ptp(stuck) == 0.0  # the reading kept its last value


def test_the_last_ema_driven_is_never_passivated():
    r = run(load_scenario("jam", ["duration_s=3.0"]))
    passivated = [e["ema"] for e in r.events if e["kind"] == "passivation"]
    alarmed = {e["ema"] for e in r.events if e["kind"] == "alarm" and e["ema"] is not None}
    assert passivated == [1] and 2 in alarmed  # EMA 2 cannot track the locked surface, yet stays driven
    assert np.all(r.signals["ema2/motor/mode"] == 0.0)


def test_the_load_cell_monitor_stops_the_compensation_acting_on_a_wrong_reading():
    """Without the monitors the PI nulls the measured force fight and makes a real one of the bias's size;
    with them the corrections hold from the first tick the wrong sample arrives until the alarm confirms,
    so the compensation stops before it has moved the references on it: the real force fight stays the
    healthy twin's to a small fraction of the bias."""
    watched = Simulator(load_scenario("load_cell_failure", ["duration_s=3.0"])).run()
    blind = run(load_scenario("load_cell_failure", ["duration_s=3.0", "monitors.enabled=false"]))
    bias = watched.scenario.faults[0].size_N
    onset, t_alarm = watched.metrics["fault_onset_s"], watched.metrics["fault_onset_s"] + watched.metrics["load_cell_monitor_latency_s"]
    assert _at(blind, "truth/fault/compensated_force_fight_N", 2.9) == pytest.approx(-bias, rel=1e-9)  # two EMAs: -b
    assert _at(blind, "force_fight/true_N", 2.9) == pytest.approx(-bias, rel=0.02)
    s = watched.signals
    held = s["monitor/corrections_held"] > 0
    assert np.any(held) and watched.time_s[held][0] > onset and watched.time_s[held][-1] <= t_alarm + 1e-9
    np.testing.assert_array_equal(np.diff((s["ema1/position_ref_m"] - s["ema2/position_ref_m"])[held]), 0.0)
    # in the PI's own rise time (the blind run's force fight reaches most of the bias in it)
    window = (watched.time_s >= onset) & (watched.time_s < t_alarm + 0.01)
    twin = watched.arrays["healthy_twin/force_fight/true_N"][window]
    assert np.max(np.abs(blind.signals["force_fight/true_N"][window] - twin)) > 0.5 * bias
    assert np.max(np.abs(s["force_fight/true_N"][window] - twin)) < 0.05 * bias
    after = watched.time_s > t_alarm + 0.01
    assert np.all(s["monitor/compensation_on"][after] == 0.0)
    # the correction fades out (monitors.compensation_fade_s): six time constants later both EMAs get the
    # same position reference to a fraction of a micrometre
    settled = watched.time_s > t_alarm + 6.0 * watched.scenario.monitors.compensation_fade_s
    np.testing.assert_allclose(s["ema1/position_ref_m"][settled], s["ema2/position_ref_m"][settled], rtol=0, atol=5e-7)
    late = watched.time_s > 2.5
    assert np.sqrt(np.mean(s["force_fight/true_N"][late] ** 2)) < 0.5 * np.sqrt(
        np.mean(blind.signals["force_fight/true_N"][late] ** 2))


def test_a_fault_run_writes_its_events_figure_and_metrics(tmp_path):
    import json

    res = run_cli_in_process("run", "ecu_loss", "--set", "duration_s=3", "--out", str(tmp_path / "run"))
    assert res.returncode == 0, res.stderr
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["passivated_faulty_ema"] == 1 and m["fault_detection_latency_s"] > 0
    # the load control's hinge-moment tracking after the onset, and what the fault alone did to it
    sig = np.load(tmp_path / "run" / "signals.npz")
    on = sig["time_s"] >= m["fault_onset_s"]
    err = sig["surface/hinge_moment_N_m"] - sig["surface/hinge_moment_ref_N_m"]
    assert m["hinge_moment_error_max_abs_after_onset_N_m"] == pytest.approx(np.max(np.abs(err[on])), rel=1e-12)
    assert m["fault_hinge_moment_error_max_abs_N_m"] > 0.0
    # the summary line says it, from the metrics
    assert (f"fault at {m['fault_onset_s']:.3f} s detected after {m['fault_detection_latency_s'] * 1e3:.1f} ms, "
            f"EMA passivated after {m['passivation_latency_s'] * 1e3:.1f} ms") in res.stdout, res.stdout
    assert (tmp_path / "run" / "health.png").stat().st_size > 10_000
    series = np.load(tmp_path / "run" / "series.npz")
    assert "healthy_twin/surface/deflection_rad" in series.files


def test_the_healthy_twin_is_the_same_run_without_its_faults():
    sc = load_scenario("ecu_loss", ["duration_s=2.5"])
    r = Simulator(sc).run()
    twin = run(sc.model_copy(update={"faults": []}))
    np.testing.assert_array_equal(r.arrays["healthy_twin/surface/deflection_rad"], twin.signals["surface/deflection_rad"])
    before = r.time_s < 2.0
    np.testing.assert_array_equal(r.signals["force_fight/true_N"][before], twin.signals["force_fight/true_N"][before])


def test_the_damping_mode_coefficients_the_documents_give():
    """docs/guide/faults.md and rigsim/data/default_rig.toml give the rod damping of damping mode at low
    speed, c = 1.5·k_t²/((R + R_d)·r²): about 5e4 N·s/m with the default 30 Ω, about 4e6 with a dead short."""
    from rigsim.model.params import load_rig

    rig = load_rig()
    mot, r = rig.ema.motor, rig.ema.drivetrain.ratio_m_per_rad
    k_t = mot.pole_pairs * mot.pm_flux_Wb
    c = lambda extra: 1.5 * k_t ** 2 / ((mot.resistance_ohm + extra) * r ** 2)  # noqa: E731
    assert c(mot.damping_resistance_ohm) == pytest.approx(5e4, rel=0.05)
    assert c(0.0) == pytest.approx(4e6, rel=0.1)


def test_the_events_reach_the_log_foxglove_and_rerun_replay(tmp_path):
    """The faults, alarms and passivations of a run: on the log's ``/events`` channel as foxglove.Log
    messages at their simulated times (the official mcap reader, Foxglove's own schema), and, replayed,
    on Rerun's ``/run/events`` text log (read back through Rerun's own reader)."""
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from mcap.reader import make_reader
    import rerun.chunk as rrc

    out = tmp_path / "run"
    res = run_cli_in_process("run", "ecu_loss", "--set", "duration_s=2.5", "--no-figures", "--out", str(out))
    assert res.returncode == 0, res.stderr
    expected = run(load_scenario("ecu_loss", ["duration_s=2.5"])).events
    with open(out / "log.mcap", "rb") as f:
        logged = [(m.log_time, Log.FromString(m.data)) for _, _, m in make_reader(f).iter_messages(topics=["/events"])]
    assert [(round(t * 1e-9, 9), m.name, m.message) for t, m in logged] == \
        [(round(e["time_s"], 9), e["kind"], e["what"]) for e in expected]
    assert [m.level for _, m in logged][0] == Log.ERROR  # the fault first
    rrd = tmp_path / "replay.rrd"
    res = run_cli_in_process("replay", str(out / "log.mcap"), "--save", str(rrd))
    assert res.returncode == 0, res.stderr
    texts = [c for c in rrc.RrdReader(rrd).stream() if c.entity_path == "/run/events"
             and any(f.name.startswith("TextLog:text") for f in c.to_record_batch().schema)]
    assert sum(c.num_rows for c in texts) == len(expected)


def test_a_flux_loss_takes_more_current_for_the_same_load_and_an_inter_turn_short_changes_the_windings():
    """Demagnetisation to ψ' = s·ψ: the same static load needs I_q/s (T = 1.5·k_t·I_q, k_t ∝ ψ); without
    friction the loads stay where they were. An inter-turn short (R and L scaled) holds the same current
    at rest (the speed loop's integrator supplies the voltage)."""
    moment, s = 1000.0, 0.8
    base = ["rig.ema.drivetrain.friction=false", f'hinge_moment={{kind="constant", value={moment}}}']
    r = run(_still(1.5, *base, f'faults=[{{kind="motor", ema=1, onset_s=0.5, flux_scale={s}}}]'))
    before, after = _at(r, "ema1/motor/current_q_A", 0.45), _at(r, "ema1/motor/current_q_A", 1.4)
    assert after == pytest.approx(before / s, rel=1e-3)
    assert _at(r, "ema2/motor/current_q_A", 1.4) == pytest.approx(before, rel=1e-3)
    assert _at(r, "ema1/force_N", 1.4) == pytest.approx(_at(r, "ema1/force_N", 0.45), rel=1e-3)
    short = run(_still(1.5, *base, 'faults=[{kind="motor", ema=1, onset_s=0.5, resistance_scale=0.7, inductance_scale=0.6}]'))
    assert _at(short, "ema1/motor/current_q_A", 1.4) == pytest.approx(before, rel=1e-3)
    assert _at(short, "ema1/motor/voltage_q_V", 1.4) == pytest.approx(0.7 * _at(r, "ema2/motor/voltage_q_V", 1.4),
                                                                    rel=0.02)


def test_the_stopped_compensation_fades_out_without_a_step():
    """Once the compensation stops, the correction last applied decays as exp(−t/τ) (τ =
    monitors.compensation_fade_s): the EMAs' references, apart by the differential correction, come
    together smoothly."""
    sc = load_scenario("lvdt_drift", ["duration_s=6.0"])
    r = run(sc)
    s, t = r.signals, r.time_s
    t_stop = next(e["time_s"] for e in r.events if e["kind"] == "passivation")
    corr = s["ema1/position_ref_m"] - s["ema2/position_ref_m"]  # the common reference cancels
    c0 = corr[np.searchsorted(t, t_stop + 0.002)]
    tau = sc.monitors.compensation_fade_s
    assert abs(c0) > 20e-6  # the PI held a correction against the drift
    assert corr[np.searchsorted(t, t_stop + 0.002 + tau)] == pytest.approx(c0 * math.exp(-1.0), rel=0.02)
    abrupt = run(load_scenario("lvdt_drift", ["duration_s=6.0", "monitors.compensation_fade_s=0"]))
    jump = lambda res: np.max(np.abs(np.diff(res.signals["ema2/position_ref_m"][(t > t_stop - 0.01) & (t < t_stop + 0.01)])))  # noqa: E731
    assert jump(r) < 0.2 * jump(abrupt)


def test_the_controllers_see_the_monitors_decisions_and_the_grnn_stops_learning():
    """After the monitors stop the compensation the rig computer's inputs say so (``compensation_on`` 0,
    the passivated EMA's ``passivated`` 1), and the GRNN's weights stop moving."""
    sc = load_scenario("lvdt_drift", ["duration_s=6.0", "controllers.grnn.enabled=true"])
    sim = Simulator(sc)
    sim.reset()
    seen, modes = [], []
    while not sim.done:
        inputs = sim.advance(50)
        seen.append((inputs["time_s"], inputs["compensation_on"], int(inputs["passivated"][0]),
                     int(inputs["passivated"][1])))
        modes.append((inputs["time_s"], tuple(inputs["motor_mode"]), tuple(inputs["alarms"])))
    r = sim.finish()
    t_stop = next(e["time_s"] for e in r.events if e["kind"] == "passivation")
    assert all(c == 1 and p1 == 0 for t, c, p1, _ in seen if t < t_stop - 1e-9)
    assert all(c == 0 and p1 == 1 and p2 == 0 for t, c, p1, p2 in seen if t > t_stop + 1e-9)
    # each EMA's motor mode and latched alarms: EMA 1 shorted (damping) with its LVDT/resolver alarm after
    assert all(m == (0, 0) and a == (0, 0) for t, m, a in modes if t < t_stop - 1e-9)
    assert all(m == (MOTOR_SHORT, 0) and a[0] & ALARM_LVDT_RESOLVER and a[1] == 0
               for t, m, a in modes if t > t_stop + 1e-9)
    w_t, w = r.arrays["grnn/weights_time_s"], r.arrays["grnn/weights_m"]
    frozen = w[w_t > t_stop + 0.01]
    assert len(frozen) > 10 and np.ptp(frozen, axis=0).max() == 0.0
    learning = w[(w_t > t_stop - 1.0) & (w_t < t_stop)]
    assert np.ptp(learning, axis=0).max() > 0.0  # it learnt up to the stop



def test_a_surface_turned_past_a_quarter_turn_is_a_divergence_naming_the_deflection(tmp_path):
    """Both rod ends broken: nothing holds the surface against the hinge moment; the run stops (exit 3)
    naming the surface deflection and the time, not a completed run of a spinning surface."""
    out = tmp_path / "run"
    res = run_cli_in_process("run", "jam", "--no-figures", "--set", "duration_s=2", "--set",
                             'faults=[{kind="disconnect", ema=1, onset_s=0.5}, {kind="disconnect", ema=2, onset_s=0.5}]',
                             "--out", str(out))
    assert res.returncode == 3 and "surface/deflection_rad" in res.stderr, res.stderr


def test_the_health_signals_are_in_the_signal_catalogue(tmp_path):
    res = run_cli_in_process("signals", "jam")
    assert res.returncode == 0 and "monitor/force_fight_N" in res.stdout and "ema2/motor/mode" in res.stdout
    res = run_cli_in_process("run", "jam", "--set", "duration_s=2.1", "--no-figures", "--out", str(tmp_path / "run"))
    assert res.returncode == 0, res.stderr
    import json

    names = {row["name"] for row in json.loads((tmp_path / "run" / "signals.json").read_text())}
    assert set(np.load(tmp_path / "run" / "signals.npz").files) <= names


def test_a_worn_rod_end_fights_as_the_clearance_built_into_the_model():
    """Wear widens EMA 2's surface link dead band every rig tick (MuJoCo's tendon and the loop's link law):
    once grown to its size c the static force fight under a constant hinge moment is the one of a rig
    built with that clearance (mjcf's tendon spring length), for two sizes."""
    load = ["hinge_moment={kind=\"constant\", value=2000.0}"]
    plain = run(_still(1.6, *load))
    for c in (1e-4, 5e-5):
        wear = run(_still(1.6, *load, f'faults=[{{kind="wear", ema=2, onset_s=0.2, rate_m_per_s=1.7e-4, size_m={c}}}]'))
        built = run(_still(1.6, *load, f"imperfections.ema2.surface_clearance_m={c}"))
        ff_built = _at(built, "force_fight/true_N", 1.55)
        assert abs(ff_built) > 1000.0 and abs(_at(plain, "force_fight/true_N", 1.55)) < 1e-3 * abs(ff_built)
        assert _at(wear, "force_fight/true_N", 1.55) == pytest.approx(ff_built, rel=0.01)
        assert abs(_at(wear, "force_fight/true_N", 0.15)) < 1e-3 * abs(ff_built)  # nothing before the onset


def test_a_trigger_applies_the_fault_when_the_surface_or_the_load_gets_there():
    sc = load_scenario("monitored", ["duration_s=3.0", "monitors.enabled=false",
                                     'faults=[{kind="jam", ema=1, onset_s=0.2, trigger_deflection_rad=-0.05}, '
                                     '{kind="load_cell", ema=2, onset_s=0.0, mode="zero", trigger_hinge_moment_N_m=500.0}]'])
    r = run(sc)
    t_rig = 1.0 / sc.rig_parameters().rates.rig_rate_Hz
    onsets = {e["what"]: e["time_s"] for e in r.events if e["kind"] == "fault"}
    t_jam, t_lc = onsets["fault: jam on EMA 1"], onsets["fault: load_cell zero on EMA 2"]
    # the first rig tick at which the reference trajectories (evaluated independently) reach the levels
    ticks = np.arange(0.0, 3.0, t_rig)
    moment = sc.hinge_moment.evaluate(ticks)
    assert t_lc == pytest.approx(ticks[np.argmax(moment >= 500.0)], abs=1e-9)
    d = r.signals["surface/deflection_rad"]
    assert np.all(d[r.time_s < t_jam - 1e-3] > -0.05) and np.interp(t_jam, r.time_s, d) == pytest.approx(-0.05, abs=2e-4)
    assert np.all(r.signals["ema2/load_cell/force_N"][r.time_s > t_lc + 0.01] == 0.0)  # it reads zero since


def test_a_timed_intermittent_sensor_fault_acts_only_in_its_on_parts():
    sets = ["duration_s=2.0", "monitors.enabled=false"]
    r = run(load_scenario("monitored", sets + ['faults=[{kind="load_cell", ema=2, onset_s=0.5, mode="bias", size_N=3000.0, '
                                               'period_s=0.2, on_s=0.05, duration_s=1.0}]']))
    t, active = r.time_s, r.signals["ema2/fault/active"]
    since = t - 0.5
    on = (since >= 0) & (since < 1.0 - 1e-9) & ((since + 1e-9) % 0.2 < 0.05 - 1e-9)
    # the ground truth is on in the on parts (to the log sample at each edge) and off after the duration
    edge = np.abs(((since + 0.1) % 0.2) - 0.1) < 1.5e-3
    edge |= np.abs(((since - 0.05 + 0.1) % 0.2) - 0.1) < 1.5e-3
    assert np.array_equal(active[~edge] > 0, on[~edge])
    assert not active[t > 1.5 + 1e-3].any()
    # and the reading the rig computer samples carries the bias exactly then
    err = r.signals["ema2/load_cell/sampled_N"] - r.signals["ema2/force_N"]
    assert np.mean(err[on & ~edge]) == pytest.approx(3000.0, abs=100.0)
    assert abs(np.mean(err[~on & ~edge & (t > 0.5)])) < 100.0


def test_a_noise_burst_is_white_noise_of_its_size_for_its_duration_only():
    sigma = 1e-4
    sets = ["duration_s=1.5", "monitors.enabled=false", "sensors.noise=false", "sensors.quantization=false"]
    burst = run(load_scenario("monitored", sets + [f'faults=[{{kind="lvdt", ema=1, onset_s=0.5, mode="noise", '
                                                   f'size_m={sigma}, duration_s=0.5}}]']))
    twin = run(load_scenario("monitored", sets))
    t = burst.time_s
    dev = burst.signals["ema1/lvdt/position_m"] - twin.signals["ema1/lvdt/position_m"]
    inside = (t > 0.5 + 1e-3) & (t < 1.0 - 1e-3)
    # the reading's deviation is the burst plus the loop's reaction to it (small: the rod stays put)
    assert np.std(dev[inside]) == pytest.approx(sigma, rel=0.1)
    assert abs(np.corrcoef(dev[inside][1:], dev[inside][:-1])[0, 1]) < 0.2  # white at the rig rate
    assert np.all(dev[t < 0.5 - 1e-3] == 0.0)
    same = run(load_scenario("monitored", sets + [f'faults=[{{kind="lvdt", ema=1, onset_s=0.5, mode="noise", '
                                                  f'size_m={sigma}, duration_s=0.5}}]']))
    np.testing.assert_array_equal(same.signals["ema1/lvdt/position_m"], burst.signals["ema1/lvdt/position_m"])


def test_a_lost_resolver_freezes_the_angle_the_lvdt_resolver_monitor_compares():
    """From the onset the monitor's residual d − d_0 grows by the LVDT's travel plus the load cell's change
    over k_GB (d = x_LVDT − (r·φ − F_lc/k_GB) with φ frozen), and the rig computer reads a zero speed."""
    # logged at the rig rate: the row at t holds the inputs the rig computer measured at t - T_rig
    sc = load_scenario("monitored", ["duration_s=1.3", "log_rate_Hz=2000.0", 'faults=[{kind="resolver", ema=1, onset_s=1.0}]'])
    sim = Simulator(sc)
    sim.reset()
    speeds = []
    while not sim.done:
        inputs = sim.advance(1)
        speeds.append((inputs["time_s"], inputs["motor_speed_rad_s"][0], inputs["motor_speed_rad_s"][1]))
    r = sim.finish()
    k_gb = sim.builds["ema1"].gearbox_stiffness_N_per_m
    t = r.time_s
    t_pass = next(e["time_s"] for e in r.events if e["kind"] == "passivation")
    # the LVDT/resolver monitor passivates (the load-cell monitor, whose drivetrain model reads the frozen
    # speed, may stop the compensation first)
    assert any(e["kind"] == "alarm" and e["monitor"] == "lvdt_resolver" and e["time_s"] == t_pass for e in r.events)
    k0 = np.searchsorted(t, 1.0 - 1e-9)  # the row at the onset: the last tick before it, and φ_0 (the state at 1.0)
    window = (t > 1.0 + 1e-9) & (t < t_pass)
    x, f = r.signals["ema1/lvdt/position_m"], r.signals["ema1/load_cell/force_N"]
    phi = r.signals["ema1/motor/angle_rad"]
    res = r.signals["ema1/monitor/lvdt_residual_m"]
    ratio = sc.rig_parameters().ema.drivetrain.ratio_m_per_rad
    # before the onset the residual follows the true angle (φ at row k0 - 1: that tick's); from it, the frozen φ_0
    expected = res[k0] + (x[window] - x[k0]) + (f[window] - f[k0]) / k_gb - ratio * (phi[k0] - phi[k0 - 1])
    assert np.max(np.abs(phi[window] - phi[k0])) * ratio > 1e-4  # the rotor moved: a live angle would differ
    np.testing.assert_allclose(res[window], expected, atol=2e-6)
    assert all(w1 == 0.0 and w2 != 0.0 for tt, w1, w2 in speeds if tt > 1.0 + 1e-9)
    assert all(w1 != 0.0 for tt, w1, _ in speeds if 0.5 < tt < 1.0 - 1e-9)


def test_a_resolver_loss_needs_the_d_axis(tmp_path):
    res = run_cli_in_process("run", "monitored", "--set", "duration_s=0.5", "--set", "rig.ema.motor.d_axis=false",
                             "--set", 'faults=[{kind="resolver", ema=1, onset_s=0.1}]', "--out", str(tmp_path / "run"))
    assert res.returncode == 2 and "faults[0].kind" in res.stderr and "d_axis" in res.stderr, res.stderr


def test_the_3d_views_mark_the_faulty_and_the_passivated_ema(tmp_path):
    """Foxglove's ``/rig/status`` (official mcap reader, Foxglove's schema) and Rerun's replay
    (``/rig/status/emaN``, read back through Rerun's reader): EMA 1's marker green before the jam, amber
    while it acts, grey once passivated; EMA 2's green throughout."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap.reader import make_reader
    import rerun.chunk as rrc

    from rigsim.outputs.scene import STATUS_COLORS, STATUS_FAULTY, STATUS_HEALTHY, STATUS_PASSIVATED

    out = tmp_path / "run"
    res = run_cli_in_process("run", "jam", "--set", "duration_s=2.3", "--no-figures", "--out", str(out))
    assert res.returncode == 0, res.stderr
    evs = run(load_scenario("jam", ["duration_s=2.3"])).events
    t_on = next(e["time_s"] for e in evs if e["kind"] == "fault")
    t_pass = next(e["time_s"] for e in evs if e["kind"] == "passivation")
    seen = {"ema1": [], "ema2": []}
    with open(out / "log.mcap", "rb") as f:
        for _, _, m in make_reader(f).iter_messages(topics=["/rig/status"]):
            for ent in SceneUpdate.FromString(m.data).entities:
                c = ent.spheres[0].color
                seen[ent.id.split("/")[1]].append((m.log_time * 1e-9, (round(c.r, 3), round(c.g, 3), round(c.b, 3))))
    color = {k: tuple(round(v, 3) for v in rgb) for k, rgb in STATUS_COLORS.items()}
    frame = 1.0 / 30.0 + 2e-3  # a 3D frame's period and a log sample
    assert all(c == color[STATUS_HEALTHY] for t, c in seen["ema2"])
    assert all(c == color[STATUS_HEALTHY] for t, c in seen["ema1"] if t < t_on - 1e-9)
    assert all(c == color[STATUS_FAULTY] for t, c in seen["ema1"] if t_on + 2e-3 < t < t_pass - 1e-9)
    assert all(c == color[STATUS_PASSIVATED] for t, c in seen["ema1"] if t > t_pass + 2e-3)
    assert any(t_pass + 2e-3 < t < t_pass + frame + 0.1 for t, _ in seen["ema1"])  # a frame after it
    rrd = tmp_path / "replay.rrd"
    res = run_cli_in_process("replay", str(out / "log.mcap"), "--save", str(rrd))
    assert res.returncode == 0, res.stderr
    colours = set()
    for c in rrc.RrdReader(rrd).stream():
        if c.entity_path == "/rig/status/ema1":
            batch = c.to_record_batch()
            for field in batch.schema:
                if field.name.startswith("Points3D:colors"):
                    colours.update(v for row in batch.column(field.name).to_pylist() if row for v in row)
    packed = {k: int.from_bytes(bytes((np.array(rgb) * 255).astype(np.uint8).tolist() + [255]), "big")
              for k, rgb in STATUS_COLORS.items()}
    assert {packed[STATUS_HEALTHY], packed[STATUS_FAULTY], packed[STATUS_PASSIVATED]} <= colours, colours


@pytest.mark.slow
def test_the_correction_limit_contains_the_force_fight_a_wrong_reading_makes():
    """The PI's authority bounds what a wrong load-cell reading can make it do before the filtered level
    confirms (the gross level raised out of reach: a reading only the filtered level finds): a limit the
    healthy run does not reach leaves that run's force fight as it is and lowers the fault's peak force
    fight."""
    sets = ["duration_s=4.0", "monitors.load_cell.gross_threshold_N=1e6"]
    wide = run(load_scenario("load_cell_failure", sets))
    tight_sets = sets + ["controllers.feedback.correction_limit_m=1e-4"]
    tight = run(load_scenario("load_cell_failure", tight_sets))
    healthy = run(load_scenario("monitored", tight_sets))
    healthy_wide = run(load_scenario("monitored", sets))
    assert healthy.metrics["feedback_correction_max_of_limit"] < 0.9  # the healthy run stays within it
    assert healthy.metrics["force_fight_rms_N"] == pytest.approx(healthy_wide.metrics["force_fight_rms_N"], rel=1e-6)
    assert tight.metrics["fault_force_fight_max_abs_N"] < 0.8 * wide.metrics["fault_force_fight_max_abs_N"]


def test_the_load_cell_monitors_drivetrain_model_inverts_the_friction_law_of_the_plant():
    """Round trip: the motor torque the plant's friction law (rigsim.blocks.drivetrain) needs for a rod force
    F at speed ω and acceleration ω̇, through the monitor's model, gives F back, driving and back-driven."""
    from rigsim.blocks.drivetrain import DRIVETRAIN_PARAMETERS, friction_torque_N_m
    from rigsim.blocks.monitors import MONITOR_PARAMETERS, drivetrain_force_N
    from rigsim.simulation import derivation

    sc = load_scenario("monitored")
    rig = sc.rig_parameters()
    row = derivation.monitor_row(sc.monitors, rig, 10.0, 5e-4)
    p = MONITOR_PARAMETERS.pack(**row)[0]
    dr = rig.ema.drivetrain
    d = DRIVETRAIN_PARAMETERS.zeros()[0]
    d.ratio_m_per_rad, d.coulomb_torque_N_m = dr.ratio_m_per_rad, dr.coulomb_torque_N_m
    d.drive_loss, d.back_loss = 1.0 / dr.driving_efficiency - 1.0, 1.0 - dr.backdriving_efficiency
    d.stiction_ratio, d.stiction_speed_rad_s = dr.stiction_ratio, dr.stiction_speed_rad_s
    J, r = rig.ema.motor.rotor_inertia_kg_m2, dr.ratio_m_per_rad
    rng = np.random.default_rng(4)
    kinds = set()
    for _ in range(400):
        F, w, a = rng.uniform(-3e4, 3e4), rng.choice([-1, 1]) * rng.uniform(1.0, 300.0), rng.uniform(-5e3, 5e3)
        s = np.sign(w)
        for guess in (1.0, -1.0):  # the torque of a driving motor (τ·ω > 0) or of a back-driven one
            tau = r * F + J * a + s * float(friction_torque_N_m(d, guess * s, w, F))
            if (tau * w > 0) == (guess > 0):
                break
        kinds.add(tau * w > 0)
        assert float(drivetrain_force_N(p, tau, w, a)) == pytest.approx(F, rel=1e-9, abs=1e-6)
    assert kinds == {True, False}
