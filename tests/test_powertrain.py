"""EMA powertrain: PMSM against closed forms, power balance, limits and anti-windup."""

import math

import mujoco
import numpy as np
import pytest

from rigsim import load_scenario, run
from rigsim.blocks.motor import PmsmElectrical
from rigsim.model.params import load_rig
from rigsim.model.trajectory import Constant, Step

MOTOR = load_rig().ema.motor


@pytest.mark.blocks
def test_locked_rotor_current_rises_with_time_constant_L_over_R():
    dt = 1e-4
    m = PmsmElectrical(MOTOR.resistance_ohm, MOTOR.inductance_q_H, MOTOR.torque_constant_V_s_per_rad, dt)
    V = 10.0
    tau = MOTOR.inductance_q_H / MOTOR.resistance_ohm
    n = int(round(tau / dt))
    for _ in range(n):
        m.step(V, 0.0)
    assert m.current_q_A == pytest.approx(V / MOTOR.resistance_ohm * (1 - math.exp(-n * dt / tau)), rel=1e-9)
    for _ in range(20 * n):
        torque = m.step(V, 0.0)
    assert m.current_q_A == pytest.approx(V / MOTOR.resistance_ohm, rel=1e-6)
    assert torque == pytest.approx(1.5 * MOTOR.torque_constant_V_s_per_rad * V / MOTOR.resistance_ohm, rel=1e-6)


@pytest.mark.blocks
def test_free_rotor_at_constant_voltage_reaches_no_load_speed():
    """Rotor alone in MuJoCo, driven by the PMSM at constant V_q: speed -> V_q / k_t (Eq. 2 at rest)."""
    J = MOTOR.rotor_inertia_kg_m2
    xml = f"""<mujoco><option timestep="1e-4" gravity="0 0 0"/><worldbody><body name="rotor">
      <joint name="motor" type="hinge" axis="1 0 0"/><inertial pos="0 0 0" mass="1" diaginertia="{J} {J/2} {J/2}"/>
      </body></worldbody><actuator><motor name="torque" joint="motor"/></actuator></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    motor = PmsmElectrical(MOTOR.resistance_ohm, MOTOR.inductance_q_H, MOTOR.torque_constant_V_s_per_rad, 1e-4)
    V = 50.0
    for _ in range(20000):  # 2 s; mechanical time constant J*R/(1.5*k_t^2) = 2 ms
        d.ctrl[0] = motor.step(V, d.qvel[0])
        mujoco.mj_step(m, d)
    assert d.qvel[0] == pytest.approx(V / MOTOR.torque_constant_V_s_per_rad, rel=1e-4)


def _free_rotor_speed_error(step_s: float, mid_point: bool) -> float:
    """Max |ω - ω_exact| over a 0.1 s voltage step of the free rotor in MuJoCo, relative to V/k_t;
    ω_exact from the exact solution of the coupled 2-state system (L dI/dt = V - RI - k_t ω, J dω/dt = 1.5 k_t I)."""
    from scipy.linalg import expm

    from rigsim.blocks.motor import back_emf_speed

    J, R, L, kt = (MOTOR.rotor_inertia_kg_m2, MOTOR.resistance_ohm, MOTOR.inductance_q_H,
                   MOTOR.torque_constant_V_s_per_rad)
    xml = f"""<mujoco><option timestep="{step_s}" gravity="0 0 0"/><worldbody><body name="rotor">
      <joint name="motor" type="hinge" axis="1 0 0"/><inertial pos="0 0 0" mass="1" diaginertia="{J} {J/2} {J/2}"/>
      </body></worldbody><actuator><motor name="torque" joint="motor"/></actuator></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    motor = PmsmElectrical(R, L, kt, step_s)
    V, n = 10.0, int(round(0.1 / step_s))
    A = np.array([[-R / L, -kt / L], [1.5 * kt / J, 0.0]])
    M = np.zeros((3, 3))
    M[:2, :2], M[0, 2] = A * step_s, V / L * step_s
    Phi = expm(M)  # one exact step of [I, ω, 1]
    x, w_prev, err = np.array([0.0, 0.0, 1.0]), 0.0, 0.0
    for _ in range(n):
        w = d.qvel[0]
        d.ctrl[0] = motor.step(V, back_emf_speed(w, w_prev) if mid_point else w)
        w_prev = w
        mujoco.mj_step(m, d)
        x = Phi @ x
        err = max(err, abs(d.qvel[0] - x[1]))
    return err / (V / kt)


@pytest.mark.blocks
def test_the_motor_mechanics_coupling_is_second_order_in_the_step():
    """Holding the speed at the step's start lags the back-EMF by half a step: 1.14 % at 100 µs,
    0.11 % at 10 µs (first order). The loop's mid-point speed (back_emf_speed): 0.020 % and 0.0002 %."""
    held = [_free_rotor_speed_error(dt, mid_point=False) for dt in (1e-4, 1e-5)]
    mid = [_free_rotor_speed_error(dt, mid_point=True) for dt in (1e-4, 1e-5)]
    assert held[0] == pytest.approx(0.0114, rel=0.05) and held[0] / held[1] == pytest.approx(10.0, rel=0.1)
    assert mid[0] < 3e-4 and mid[0] / mid[1] > 50.0  # second order: 100x for 10x


def _motion_scenario(*sets):
    sc = load_scenario("uncompensated", ["sensors.noise=false", "sensors.quantization=false", *sets])
    return sc


def test_power_balance_electrical_equals_mechanical_plus_copper_plus_stored():
    """Over a run: ∫1.5*(v_q i_q + v_d i_d) dt = ∫T*ω dt + ∫1.5*R*|i|² dt + ΔE_L within 1 % (logged at the
    physics rate)."""
    sc = _motion_scenario("duration_s=1.0", "log_rate_Hz=10000.0")
    # the hinge moment opposes the motion, so the motors deliver work against it
    sc = sc.model_copy(update={"position": Step(kind="step", time_s=0.05, after=0.01),
                               "hinge_moment": Constant(value=-2400.0)})
    res = run(sc)
    s, dt = res.signals, res.rig.rates.physics_step_s
    kt, R, L = MOTOR.torque_constant_V_s_per_rad, MOTOR.resistance_ohm, MOTOR.inductance_q_H
    for e in ("ema1", "ema2"):
        torque, v, w, i_end = (s[f"{e}/motor/{k}"] for k in ("torque_N_m", "voltage_q_V", "speed_rad_s", "current_q_A"))
        i_mean = torque / (1.5 * kt)  # the torque is the step mean of the current times 1.5*k_t
        i_d, v_d = s[f"{e}/motor/current_d_A"], s[f"{e}/motor/voltage_d_V"]  # the d axis (end of step)
        e_el = np.sum(1.5 * (v * i_mean + v_d * i_d)) * dt
        e_mech = np.sum(torque * w) * dt
        e_cu = np.sum(1.5 * R * (i_mean**2 + i_d**2)) * dt
        e_l = 0.75 * L * (i_end[-1] ** 2 + i_d[-1] ** 2)
        assert e_mech > 0.05 * e_el  # a run with real mechanical work, not only losses
        print(f"{e}: E_el {e_el:.3f} J, E_mech {e_mech:.3f} J, E_cu {e_cu:.3f} J, E_L {e_l:.4f} J, "
              f"balance error {100 * (e_el - e_mech - e_cu - e_l) / e_el:.4f} %")
        assert e_el == pytest.approx(e_mech + e_cu + e_l, rel=0.01), e


def test_large_step_saturates_without_windup():
    """30 mm step: current and speed limits reached, voltage limited, overshoot < 1 % of the step.

    Without anti-windup the speed integrator would charge during the ~0.3 s speed-limited travel
    (> 100 rad of error) and the position would overshoot by several millimetres.
    """
    step = 0.03
    sc = _motion_scenario("duration_s=1.5", "rig.ema.motor.bus_voltage_V=190.0", "log_rate_Hz=10000.0")
    sc = sc.model_copy(update={"position": Step(kind="step", time_s=0.05, after=step), "hinge_moment": Constant(value=0.0)})
    res = run(sc)
    rig, s = res.rig, res.signals
    for e in ("ema1", "ema2"):
        i = s[f"{e}/motor/current_q_A"]
        v = s[f"{e}/motor/voltage_q_V"]
        x = s[f"{e}/rod/position_m"]
        w = s[f"{e}/motor/speed_rad_s"]
        assert np.max(np.abs(s[f"{e}/motor/current_demand_A"])) == pytest.approx(rig.ema.motor.current_max_A)
        assert np.max(np.abs(i)) < 1.1 * rig.ema.motor.current_max_A
        assert np.max(np.abs(v)) == pytest.approx(rig.ema.motor.voltage_max_V)  # the voltage limit is reached
        v_dq = np.hypot(v, s[f"{e}/motor/voltage_d_V"])  # the inverter's circle holds both axes
        assert np.max(v_dq) <= rig.ema.motor.voltage_max_V * (1 + 1e-12)
        assert np.max(np.abs(s[f"{e}/motor/voltage_d_V"])) > 10.0  # the d axis took its share at speed
        assert np.max(np.abs(w)) < 1.05 * rig.ema.motor_speed_max_rad_s
        assert np.max(np.abs(w)) > 0.95 * rig.ema.motor_speed_max_rad_s
        overshoot = (np.max(x) - step) / step
        print(f"{e}: overshoot {100 * overshoot:.3f} %")
        assert overshoot < 0.01
        assert x[-1] == pytest.approx(step, rel=1e-3)


@pytest.mark.blocks
@pytest.mark.parametrize("designed_for,delay", [(0, 0), (0, 1), (1, 1)])
def test_current_step_with_the_ecu_computation_delay_follows_the_z_domain_loop(designed_for, delay):
    """A 10 A current-demand step, rotor locked: the PMSM (exact over each step) under the ECU's PI current
    loop (``current_tick``) against the loop's z-domain step response from python-control — the plant
    discretised exactly (ZOH), the PI as the ECU runs it, z^-1 for the computation delay. The delay-free
    design peaks at 10.004 A (first order); the same gains with the delay at 14.76 A; the gains designed
    for the delay (damping 1/√2) at 10.45 A, with 60.7 deg of phase margin."""
    import control

    from rigsim.blocks.cascade import CASCADE_PARAMETERS, CASCADE_STATE, cascade_parameters, current_tick
    from rigsim.model.tuning import design_gains

    rig = load_rig({"cascade": {"computation_delay_samples": delay}})
    T = 1.0 / rig.rates.ecu_rate_Hz
    g = design_gains(load_rig({"cascade": {"computation_delay_samples": designed_for}}))
    p = CASCADE_PARAMETERS.pack(**cascade_parameters(gains=g, ecu_period_s=T, speed_max_rad_s=1e3, current_max_A=1e3, voltage_max_V=1e6,
                                                      computation_delay_samples=rig.cascade.computation_delay_samples))[0]
    st = CASCADE_STATE.zeros()[0]
    m = PmsmElectrical(MOTOR.resistance_ohm, MOTOR.inductance_q_H, MOTOR.torque_constant_V_s_per_rad, T)
    n = 60
    sim = np.empty(n)
    for k in range(n):
        current_tick(st, p, 10.0, m.current_q_A)
        m.step(st.voltage_q_V, 0.0)
        sim[k] = m.current_q_A
    R, L = MOTOR.resistance_ohm, MOTOR.inductance_q_H
    a = math.exp(-R * T / L)
    z = control.TransferFunction.z
    plant = control.tf([(1 - a) / R], [1, -a], T)
    pi = g.current_p_V_per_A + g.current_i_V_per_A_s * T / (z - 1)  # the integral takes e after the output
    loop = pi * plant * (1 / z if delay else 1)
    _, y = control.step_response(10.0 * control.feedback(loop, 1), T=np.arange(n + 1) * T)
    np.testing.assert_allclose(sim, y[1:], rtol=0, atol=1e-9)
    peak = sim.max()
    if delay and not designed_for:
        assert round(peak, 2) == 14.76  # 48 % overshoot
    elif delay:
        assert round(peak, 2) == 10.45  # 4.5 %: the damping of 1/√2
        _, pm_deg, _, w_gc = control.margin(loop)
        assert round(pm_deg, 1) == 60.7
        assert round(w_gc / (2 * math.pi)) == 543  # Hz: the crossover, below current_bandwidth_Hz
    else:
        assert round(peak, 3) == 10.004  # first order but for the discrete integrator


def test_the_rig_runs_the_ecu_computation_delay_when_switched_on(monkeypatch):
    """The switch reaches the compiled loop: on the current-limited step the delayed ECU with the delay-free
    design's gains overshoots its 30 A current demand by 10 % (33.1 A); the delay-free ECU, and the delayed
    one with the gains designed for the delay, stay within 2 %."""
    from rigsim.model import tuning
    from rigsim.simulation import simulator

    peaks = {}
    for designed_for, delay in ((0, 0), (0, 1), (1, 1)):
        gains = tuning.design_gains(load_rig({"cascade": {"computation_delay_samples": designed_for}}))
        monkeypatch.setattr(simulator, "design_gains", lambda rig, g=gains: g)
        sc = _motion_scenario("duration_s=0.3", "rig.ema.motor.bus_voltage_V=190.0", "log_rate_Hz=10000.0",
                              f"rig.cascade.computation_delay_samples={delay}")
        sc = sc.model_copy(update={"position": Step(kind="step", time_s=0.05, after=0.03),
                                   "hinge_moment": Constant(value=0.0)})
        peaks[designed_for, delay] = np.max(np.abs(run(sc).signals["ema1/motor/current_q_A"]))
    limit = MOTOR.current_max_A
    print(peaks)
    assert peaks[0, 0] < 1.02 * limit < 1.05 * limit < peaks[0, 1]
    assert peaks[1, 1] < 1.02 * limit


def test_cogging_torque_is_a_ripple_at_n_periods_per_revolution():
    """Cogging on (0.03 N·m, 24 periods a revolution) with the rod moving at constant speed: the shaft
    torque the drivetrain passes on ripples at 24 x the rotor's revolution frequency; the link force
    carries it, against none without cogging (the closed form: frequency N·ω/2π)."""
    sets = ["duration_s=0.8", "sensors.noise=false", "sensors.quantization=false", "imperfections.ema1={}",
            "hinge_moment={kind=\"constant\", value=0.0}",
            "position={kind=\"piecewise_linear\", times_s=[0.0, 0.2, 0.8], values=[0.0, 0.0, 0.006]}",
            "log_rate_Hz=10000.0"]
    base = run(load_scenario("uncompensated", sets))
    cog = run(load_scenario("uncompensated", sets + ["rig.ema.motor.cogging_torque_N_m=0.03"]))
    t = cog.time_s
    steady = t > 0.4
    w = np.mean(cog.signals["ema1/motor/speed_rad_s"][steady])  # 50 rad/s at 10 mm/s
    f = cog.signals["ema1/force_N"][steady] - base.signals["ema1/force_N"][steady]
    spec = np.abs(np.fft.rfft((f - f.mean()) * np.hanning(len(f))))
    freqs = np.fft.rfftfreq(len(f), 1e-4)
    expect = 24 * w / (2 * np.pi)
    band = (freqs > 100.0) & (freqs < 1000.0)  # above the loops' own response (a 60 Hz mode is excited too)
    assert abs(freqs[band][np.argmax(spec[band])] - expect) < 2 * (freqs[1] - freqs[0])
    assert np.ptp(f) > 5.0  # N of ripple at the rod (9.9 N here: the loops reject most of 150 N)


def test_dead_time_is_four_thirds_of_the_phase_error_against_the_current():
    """Locked rotor at θ_e = 0 with a d current: phase a carries +i, b and c −i/2, so every phase loses ΔV
    against its current and Park gives Δv_d = −4/3·ΔV (closed form of the averaged six-step error):
    the steady current is (v_d − 4/3·ΔV)/R; the sign flips with the current."""
    from rigsim.blocks.motor import PMSM_PARAMETERS, dead_time_error_dq_V, pmsm_parameters

    dv = MOTOR.bus_voltage_V * 1e-6 * 1e4  # 1 µs at 10 kHz: 2.7 V
    p = PMSM_PARAMETERS.pack(**pmsm_parameters(resistance_ohm=MOTOR.resistance_ohm, inductance_q_H=MOTOR.inductance_q_H,
                                               torque_constant_V_s_per_rad=MOTOR.torque_constant_V_s_per_rad,
                                               step_s=1e-4, pole_pairs=MOTOR.pole_pairs, d_axis=True,
                                               dead_time_voltage_V=dv))[0]
    assert dead_time_error_dq_V(p, 5.0, 0.0, 0.0) == pytest.approx((-4.0 / 3.0 * dv, 0.0), abs=1e-12)
    assert dead_time_error_dq_V(p, -5.0, 0.0, 0.0) == pytest.approx((4.0 / 3.0 * dv, 0.0), abs=1e-12)
    # any current at any angle: the error vector has the six-step magnitude 4/3·ΔV and opposes the current
    # within ±30 degrees (the centre of its sextant); at θ_e = 45° and a q current: (−0.345, −1.288)·ΔV
    dd, dq = dead_time_error_dq_V(p, 0.0, 5.0, math.radians(45.0) / MOTOR.pole_pairs)
    assert math.hypot(dd, dq) == pytest.approx(4.0 / 3.0 * dv, rel=1e-12)
    assert (dd, dq) == pytest.approx((-0.3451 * dv, -1.2879 * dv), abs=1e-3 * dv)
    # in the rig: an EMA holding a load (DC phase currents) with dead time needs 4/3·ΔV more of its PI;
    # the loops absorb it (the position and force are the same to < 0.1 %)
    sets = ["duration_s=0.3", "sensors.noise=false", "hinge_moment={kind=\"constant\", value=1200.0}",
            "position={kind=\"constant\", value=0.0}"]
    base = run(load_scenario("uncompensated", sets))
    dt = run(load_scenario("uncompensated", sets + ["rig.ema.motor.dead_time_s=1e-6"]))
    assert dt.signals["ema1/force_N"][-1] == pytest.approx(base.signals["ema1/force_N"][-1], rel=1e-3)
    v_shift = np.hypot(dt.signals["ema1/motor/voltage_d_V"][-1] - base.signals["ema1/motor/voltage_d_V"][-1],
                       dt.signals["ema1/motor/voltage_q_V"][-1] - base.signals["ema1/motor/voltage_q_V"][-1])
    assert v_shift == pytest.approx(4.0 / 3.0 * dv, rel=0.05)


@pytest.mark.blocks
def test_saturation_lowers_the_torque_per_amp_and_speeds_up_the_current_beyond_the_knee():
    """Locked rotor, a voltage step to 12 V (30 A steady): beyond the 20 A knee k_t falls linearly to
    −10 % at 30 A and L to −20 %. The steady torque is 1.5·k_t·0.9·30 A (closed form), and where the
    current crosses 25 A its slope is (V − R·i)/L(i) with L 10 % down."""
    R, L, kt = MOTOR.resistance_ohm, MOTOR.inductance_q_H, MOTOR.torque_constant_V_s_per_rad
    from rigsim.blocks.motor import PMSM_PARAMETERS, PMSM_STATE, pmsm_parameters, pmsm_step

    p = PMSM_PARAMETERS.pack(**pmsm_parameters(resistance_ohm=R, inductance_q_H=L, torque_constant_V_s_per_rad=kt, step_s=1e-5,
                                               pole_pairs=MOTOR.pole_pairs, d_axis=True, saturation_knee_A=20.0,
                                               saturation_span_A=10.0, flux_drop_at_max=0.1,
                                               inductance_drop_at_max=0.2))[0]
    st = PMSM_STATE.zeros()[0]
    V = 12.0
    prev, slope25 = 0.0, None
    for _ in range(40000):  # 0.4 s = 100 time constants
        torque = pmsm_step(st, p, 0.0, V, 0.0)
        if slope25 is None and st.current_q_A >= 25.0:
            slope25 = (st.current_q_A - prev) / 1e-5
        prev = st.current_q_A
    assert st.current_q_A == pytest.approx(V / R, rel=1e-9)
    assert torque == pytest.approx(1.5 * kt * 0.9 * V / R, rel=1e-6)
    assert slope25 == pytest.approx((V - R * 25.0) / (L * 0.9), rel=1e-3)
    with pytest.raises(Exception, match="d_axis"):
        load_rig({"ema": {"motor": {"d_axis": False, "torque_constant_drop_at_max": 0.1}}})


def test_a_saturation_spread_between_the_emas_is_a_torque_mismatch_at_high_current():
    """saturation_scale 1.5 / 0.5 on a 10 % k_t drop: holding 35 kN per EMA (about 26 A, beyond the 20 A knee)
    EMA 1 needs more current than EMA 2 for the same force; without saturation they need the same."""
    sets = ["duration_s=0.3", "sensors.noise=false", "imperfections.ema1={saturation_scale=1.5}",
            "imperfections.ema2={saturation_scale=0.5}", "hinge_moment={kind=\"constant\", value=8400.0}",
            "position={kind=\"constant\", value=0.0}", "rig.ema.motor.torque_constant_drop_at_max=0.1",
            # without dry friction: at a hold the stiction band (±0.9 N·m here) absorbs the 0.3 N·m deficit and
            # the currents stay where the (unsaturated) equilibrium put them, a physical result but not this test
            "rig.ema.drivetrain.friction=false"]
    r = run(load_scenario("uncompensated", sets))
    i1, i2 = (abs(r.signals[f"{e}/motor/current_q_A"][-1]) for e in ("ema1", "ema2"))
    assert i1 > 20.0 and i2 > 20.0
    assert i1 > i2 * 1.02  # the more saturated motor draws more current for its share of the load
