"""Field weakening above base speed (rigsim.blocks.cascade.field_weakening_step) against a peer and closed forms.

- The law against the drive simulator motulator's ``CurrentReference.update`` (voltage feedback on the
  unlimited voltage demand, its integral gain, its limits), fed the same voltage demands.
- The current loops with the field weakening on motulator's machine at a held speed above base speed: the
  same currents as on rigsim's PMSM, and the steady state where the voltage circle |v_dq| = k_u·V_max and
  the current demand meet (the closed form: a quadratic in I_d).
- The whole rig with a rod speed limit that needs field weakening: the rated rod speed reached inside the
  current and voltage circles; below base speed the field weakening leaves every signal as without it.
"""

import math
import types

import numpy as np
import pytest

from rigsim import load_scenario, run
from rigsim.base.errors import ScenarioError
from rigsim.blocks.cascade import CASCADE_PARAMETERS, current_q_max_at_speed_A, field_weakening_step
from rigsim.model.params import load_rig
from rigsim.model.tuning import design_gains
from rigsim.simulation.derivation import cascade_row
from rigsim.model.imperfections import EmaImperfections

RIG = load_rig({"cascade": {"field_weakening": True}})
MOT = RIG.ema.motor
DT = 1.0 / RIG.rates.ecu_rate_Hz


def _cascade_row(**limits):
    row = cascade_row(RIG, EmaImperfections(), design_gains(RIG), DT)
    row.update(limits)
    return CASCADE_PARAMETERS.pack(**row)[0]


def _circle_current_d_A(w_e: float, i_q: float, v_V: float) -> float:
    """The steady-state I_d [A] where |v_dq| = v_V at electrical speed w_e and current I_q (L_d = L_q):
    v_d = R·I_d − w_e·L·I_q, v_q = R·I_q + w_e·(L·I_d + ψ); the root nearer zero."""
    R, L, psi = MOT.resistance_ohm, MOT.inductance_q_H, MOT.pm_flux_Wb
    a, b, c = w_e * L * i_q, R * i_q + w_e * psi, w_e * L
    roots = np.roots([R * R + c * c, 2.0 * (b * c - R * a), a * a + b * b - v_V * v_V])
    return float(max(roots.real))


@pytest.mark.blocks
def test_the_law_is_motulators_voltage_feedback():
    """The same voltage demands into rigsim's step and motulator's CurrentReference.update (its gain from
    the same α_fw and rated speed, k_u 0.95): the same I_d* every tick, through the upper limit 0, the
    field weakening and the lower limit, the current limit at zero torque."""
    mot_utils = pytest.importorskip("motulator.drive.utils")
    sm = pytest.importorskip("motulator.drive.control.sm")
    par = mot_utils.SynchronousMachinePars(n_p=MOT.pole_pairs, R_s=MOT.resistance_ohm, L_d=MOT.inductance_q_H,
                                           L_q=MOT.inductance_q_H, psi_f=MOT.pm_flux_Wb)
    cfg = sm.CurrentReferenceCfg(par, max_i_s=MOT.current_max_A,
                                 nom_w_m=MOT.pole_pairs * RIG.ema.motor_speed_max_rad_s,
                                 alpha_fw=2.0 * math.pi * RIG.cascade.field_weakening_bandwidth_Hz,
                                 k_u=RIG.cascade.voltage_utilisation)
    peer = sm.CurrentReference(par, cfg)
    p = _cascade_row()
    assert p.field_weakening_gain_A_per_V_s == pytest.approx(cfg.k_fw, rel=1e-12)
    fbk = types.SimpleNamespace(u_dc=MOT.bus_voltage_V)
    i_d, worst, lowest = 0.0, 0.0, 0.0
    # below the utilised voltage, far above it (down to the current limit), then back below
    demands = np.concatenate([np.full(50, 120.0), np.linspace(150.0, 400.0, 400), np.full(800, 400.0),
                              np.full(2000, 60.0)])
    for v in demands:
        ref = types.SimpleNamespace(T_s=DT, u_s=complex(0.6 * v, -0.8 * v), tau_M=0.0)
        peer.update(fbk, ref)
        i_d = field_weakening_step(i_d, p, v)
        worst = max(worst, abs(i_d - peer.ref_i_sd))
        lowest = min(lowest, i_d)
    assert worst < 1e-9  # A
    assert lowest == -RIG.field_weakening_current_max_A == -MOT.current_max_A  # reached the limit
    assert i_d == 0.0  # and back at I_d* = 0 below base speed
    # the speed loop's current limit at speed: motulator's torque limit for the flux the voltage leaves (its
    # merged MTPV and current limits, a table it interpolates linearly: built here on 4000 points, not 20)
    limits = sm.TorqueCharacteristics(par).mtpv_and_current_limits(MOT.current_max_A, N=4000)
    for speed in (100.0, 600.0, 800.0, 1000.0, 1500.0, 3000.0, 6000.0):
        psi_max = RIG.cascade.voltage_utilisation * MOT.voltage_max_V / (MOT.pole_pairs * speed)
        i_q_peer = float(limits.tau_M_vs_abs_psi_s(psi_max)) / (1.5 * MOT.pole_pairs * MOT.pm_flux_Wb)
        assert current_q_max_at_speed_A(p, speed) == pytest.approx(i_q_peer, rel=1e-5), speed
    assert current_q_max_at_speed_A(p, 100.0) == MOT.current_max_A
    assert current_q_max_at_speed_A(p, 6000.0) < 0.5 * MOT.current_max_A  # deep in the field weakening
    # a machine whose characteristic current ψ_PM/L (20 A) is inside the current limit: the MTPV branch
    L = 2.5e-3
    par_mtpv = mot_utils.SynchronousMachinePars(n_p=MOT.pole_pairs, R_s=MOT.resistance_ohm, L_d=L, L_q=L,
                                                psi_f=MOT.pm_flux_Wb)
    limits = sm.TorqueCharacteristics(par_mtpv).mtpv_and_current_limits(MOT.current_max_A, N=4000)
    p_mtpv = _cascade_row(field_weakening_inductance_H=L)
    for speed in (1000.0, 1500.0, 3000.0, 6000.0):
        psi_max = RIG.cascade.voltage_utilisation * MOT.voltage_max_V / (MOT.pole_pairs * speed)
        i_q_peer = float(limits.tau_M_vs_abs_psi_s(psi_max)) / (1.5 * MOT.pole_pairs * MOT.pm_flux_Wb)
        assert current_q_max_at_speed_A(p_mtpv, speed) == pytest.approx(i_q_peer, rel=1e-5), speed
    assert current_q_max_at_speed_A(p_mtpv, 6000.0) == pytest.approx(psi_max / L)  # at the voltage circle's top


def _held_speed_run(field_weakening: bool, speed_rad_s: float, current_q_demand_A: float, ticks: int):
    """The d,q current loops on rigsim's PMSM and on motulator's machine at a held speed."""
    pytest.importorskip("motulator.drive.model")
    from test_motulator import current_loops_on_both

    p = _cascade_row() if field_weakening else _cascade_row(field_weakening=0)
    worst = v_peak = 0.0
    for _, rig_m, st_rig, peer in current_loops_on_both(p, speed_rad_s, lambda k: current_q_demand_A, ticks):
        i = peer.out.i_s
        worst = max(worst, abs(rig_m.current_d_A - i.real), abs(rig_m.current_q_A - i.imag))
        v_peak = max(v_peak, math.hypot(st_rig.voltage_d_V, st_rig.voltage_q_V))
    return types.SimpleNamespace(worst_A=worst, i_d=rig_m.current_d_A, i_q=rig_m.current_q_A, state=st_rig,
                                 v_peak=v_peak, p=p)


@pytest.mark.blocks
def test_above_base_speed_the_current_loops_settle_on_the_voltage_circle():
    """At 900 rad/s (ω_e = 3600 rad/s: a no-load back-EMF of 180 V against the 148 V the field weakening
    holds to) and I_q* = 10 A, 0.25 s: rigsim's PMSM and motulator's machine carry the same currents; the
    steady state is the closed form's I_d on the circle |v_dq| = k_u·V_max, with I_q = I_q*. Without the
    field weakening the same demand is not met (the voltage limit leaves I_q far below it)."""
    speed, i_q_ref = 900.0, 10.0
    w_e = MOT.pole_pairs * speed
    fw = _held_speed_run(True, speed, i_q_ref, 2500)
    assert fw.worst_A < 1e-6
    v_target = RIG.cascade.voltage_utilisation * MOT.voltage_max_V
    i_d_closed = _circle_current_d_A(w_e, i_q_ref, v_target)
    print(f"I_d {fw.i_d:.5f} A (closed form {i_d_closed:.5f} A), I_q {fw.i_q:.5f} A")
    assert i_d_closed < -3.0  # the point needs field weakening
    assert fw.i_q == pytest.approx(i_q_ref, abs=1e-3)
    assert fw.i_d == pytest.approx(i_d_closed, abs=1e-3)
    assert fw.state.current_d_demand_A == pytest.approx(i_d_closed, abs=1e-3)
    assert math.hypot(fw.state.voltage_d_V, fw.state.voltage_q_V) == pytest.approx(v_target, rel=1e-4)
    assert fw.v_peak <= MOT.voltage_max_V * (1.0 + 1e-12)  # the inverter's circle, on the way as well
    plain = _held_speed_run(False, speed, i_q_ref, 2500)
    assert plain.worst_A < 1e-6
    print(f"without field weakening: I_q {plain.i_q:.3f} A")
    assert plain.i_q < 0.0 < i_q_ref  # the back-EMF beyond the voltage limit drives the current backwards


def _fast_stroke(extra=()):
    """A 60 mm stroke at 1.5 Hz (peak demand 0.57 m/s) against a 0.2 m/s rod speed limit, no load."""
    return ["duration_s=0.6", "log_rate_Hz=10000.0", "position.amplitude=0.03", "position.frequency_Hz=1.5",
            "position.start_s=0.05", "hinge_moment.values=[0.0, 0.0]", *extra]


def _fast_run(extra=()):
    return run(load_scenario("uncompensated", _fast_stroke(
        ["rig.ema.drivetrain.rod_speed_max_m_s=0.2", "rig.cascade.field_weakening=true", *extra])))


def _current_peak_A(res) -> float:
    s = res.signals
    return max(float(np.hypot(s[f"ema{k}/motor/current_d_A"], s[f"ema{k}/motor/current_q_A"]).max()) for k in (1, 2))


# the current loops' overshoot allowed at twice base speed: the delay-free ECU's loops (1 kHz) hold the
# current circle to 2 %; with the computation delay their crossover (543 Hz) is below the electrical
# frequency there (4 x 1005 rad/s: 640 Hz), and braking from the rated speed overshoots by up to 10 %
CURRENT_OVERSHOOT = {0: 1.02, 1: 1.10}


@pytest.mark.parametrize("delay", [0, 1])
def test_the_rig_reaches_its_rated_rod_speed_beyond_base_speed(delay):
    """rod_speed_max_m_s = 0.2 needs 1005 rad/s at the motor, where the magnet's back-EMF (201 V) exceeds
    V_dc/√3 = 156 V: refused without field weakening; with it the rod moves at its rated speed inside the
    current circle |i| <= I_max and the voltage circle, I_d* < 0 only above base speed, and the voltage
    demand held at k_u·V_max while it runs at its limit."""
    with pytest.raises(ScenarioError, match="field_weakening"):
        load_scenario("uncompensated", _fast_stroke(["rig.ema.drivetrain.rod_speed_max_m_s=0.2"]))
    res = _fast_run([f"rig.cascade.computation_delay_samples={delay}"])
    s = res.signals
    rig = load_rig({"cascade": {"field_weakening": True}, "ema": {"drivetrain": {"rod_speed_max_m_s": 0.2}}})
    t = s["time_s"]
    for k in (1, 2):
        e = f"ema{k}"
        rod = s[f"{e}/rod/position_m"]
        rod_speed = np.gradient(rod, t)
        i_d, i_q = s[f"{e}/motor/current_d_A"], s[f"{e}/motor/current_q_A"]
        v = np.hypot(s[f"{e}/motor/voltage_d_V"], s[f"{e}/motor/voltage_q_V"])
        w = s[f"{e}/motor/speed_rad_s"]
        print(f"{e}: rod speed peak {np.abs(rod_speed).max():.4f} m/s, I_d* min {s[f'{e}/motor/current_d_demand_A'].min():.2f} A, "
              f"|i| max {np.hypot(i_d, i_q).max():.2f} A, |v| max {v.max():.2f} V")
        # the motor at its rated speed while the position loop demands more: on average over that time, and at
        # its peak within the speed loop's own overshoot (4.5 % on the shipped rig at 0.1 m/s, no field weakening)
        rated_s = rig.ema.motor_speed_max_rad_s
        saturated = np.abs(s[f"{e}/motor/speed_demand_rad_s"]) >= rated_s * (1.0 - 1e-12)
        assert saturated.sum() > 500
        assert np.abs(w[saturated]).mean() == pytest.approx(rated_s, rel=0.01)
        assert rated_s < np.abs(w).max() < 1.05 * rated_s
        assert np.abs(rod_speed).max() == pytest.approx(0.2, rel=0.05)
        assert np.hypot(i_d, i_q).max() <= rig.ema.motor.current_max_A * CURRENT_OVERSHOOT[delay]
        assert v.max() <= rig.ema.motor.voltage_max_V * (1.0 + 1e-12)
        demand = s[f"{e}/motor/current_d_demand_A"]
        assert demand.min() < -2.0  # it weakened the field
        # below base speed at no load (0.9 × the speed where ψ_PM·ω_e = k_u·V_max) I_d* is 0
        base = rig.cascade.voltage_utilisation * rig.ema.motor.voltage_max_V / rig.ema.motor.torque_constant_V_s_per_rad
        slow = np.abs(w) < 0.5 * base
        assert slow.any() and np.all(demand[slow] == 0.0)
        # at the rod speed limit (the motor at its rated speed, demand saturated) the demand sits on k_u·V_max
        rated = np.abs(w) > 0.99 * rig.ema.motor_speed_max_rad_s
        assert rated.sum() > 200
        assert np.median(v[rated]) == pytest.approx(rig.cascade.voltage_utilisation * rig.ema.motor.voltage_max_V,
                                                    rel=0.01)


@pytest.mark.blocks
def test_the_shipped_rig_reaches_its_rated_speed_below_base_speed():
    """At the rated rod speed and the current limit (I_d = 0, steady state) the voltage demand is 144 V, below
    the k_u·V_dc/√3 = 148 V the field weakening would hold it to: the shipped rig never needs it."""
    rig = load_rig()
    w_e = rig.ema.motor.pole_pairs * rig.ema.motor_speed_max_rad_s
    i_q = rig.ema.motor.current_max_A
    v = math.hypot(-w_e * MOT.inductance_q_H * i_q, MOT.resistance_ohm * i_q + w_e * MOT.pm_flux_Wb)
    assert round(v) == 144
    assert v < rig.cascade.voltage_utilisation * rig.ema.motor.voltage_max_V
    assert round(rig.cascade.voltage_utilisation * rig.ema.motor.voltage_max_V) == 148


def test_below_base_speed_the_field_weakening_changes_nothing():
    """The shipped rig with the field weakening on: every signal equal to the run without it (I_d* stays 0,
    the current circle is I_max), bit for bit."""
    sets = ["duration_s=0.3"]
    plain = run(load_scenario("uncompensated", sets))
    fw = run(load_scenario("uncompensated", [*sets, "rig.cascade.field_weakening=true"]))
    for name in plain.signals:
        np.testing.assert_array_equal(plain.signals[name], fw.signals[name], err_msg=name)


@pytest.mark.slow
def test_a_field_weakening_slower_than_the_speed_loop_loses_the_current():
    """Why the default bandwidth is 2.5× the speed loop's: at motulator's 20 Hz, I_d* lags the speed loop's
    braking from twice base speed, the voltage demand leaves the circle and the currents run away from
    their demands, far beyond the current limit (at the default, within the current loops' overshoot)."""
    slow = _current_peak_A(_fast_run(["rig.cascade.field_weakening_bandwidth_Hz=20.0"]))
    print(f"|i| peak at 20 Hz: {slow:.1f} A")
    assert slow > 1.5 * MOT.current_max_A
