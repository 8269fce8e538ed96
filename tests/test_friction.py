"""Dry friction of gear and ball screw (rigsim.blocks.drivetrain.friction_torque_N_m on MuJoCo's friction loss).

Against closed forms: the breakaway torque of a loaded drivetrain, the hold inside the stiction band
without creep, the energy the friction dissipates, and in the rig the steady motor torque driving and
back-driven under load, r·F/η_d + T_c and r·F·η_b − T_c.
"""

import numpy as np
import pytest
import mujoco

from rigsim import load_scenario, run
from rigsim.blocks.drivetrain import DRIVETRAIN_PARAMETERS, friction_torque_N_m
from rigsim.model.params import load_rig

RIG = load_rig()
DR = RIG.ema.drivetrain
R = DR.ratio_m_per_rad

# one drivetrain: a rotor on a hinge, a rod on a slide, the gearbox as a stiff tendon r·φ − x
MJCF = f"""
<mujoco><option timestep="1e-4" gravity="0 0 0" integrator="implicitfast" noslip_iterations="10">
  <flag contact="disable"/></option>
<worldbody>
  <body name="rotor"><joint name="motor" type="hinge" axis="1 0 0"/>
    <geom type="cylinder" size="0.03 0.05" mass="1" euler="0 90 0"/></body>
  <body name="rod"><joint name="rod" type="slide" axis="1 0 0"/><geom type="sphere" size="0.01" mass="4"/></body>
</worldbody>
<tendon><fixed name="gearbox" stiffness="{DR.stiffness_N_per_m}" damping="{DR.damping_N_s_per_m}" springlength="0 0">
  <joint joint="motor" coef="{R}"/><joint joint="rod" coef="-1"/></fixed></tendon>
</mujoco>"""


def _params(scale=1.0):
    return DRIVETRAIN_PARAMETERS.pack(
        ratio_m_per_rad=R, gearbox_stiffness_N_per_m=DR.stiffness_N_per_m, lead_error_per_m=0.0,
        lead_error_periodic_m=0.0, lead_wavenumber_rad_per_m=1.0, link_stiffness_N_per_m=0.0,
        link_damping_N_s_per_m=0.0, link_low_m=0.0, link_high_m=0.0, friction_on=1,
        coulomb_torque_N_m=DR.coulomb_torque_N_m * scale, drive_loss=(1 / DR.driving_efficiency - 1) * scale,
        back_loss=(1 - DR.backdriving_efficiency) * scale, stiction_ratio=DR.stiction_ratio,
        stiction_speed_rad_s=DR.stiction_speed_rad_s)[0]


def _drive(torque_N_m, load_N, seconds=0.3, settle_s=0.05):
    """Rod loaded by ``load_N`` (pushing it back, + compresses the screw), motor torque ``torque_N_m``;
    the load and the torque ramp in over ``settle_s`` so that the springs settle. Returns the model,
    the data and the logs of rotor angle, speed and friction level."""
    m = mujoco.MjModel.from_xml_string(MJCF)
    d = mujoco.MjData(m)
    p = _params()
    n = int(seconds / m.opt.timestep)
    phi, w, tf = np.empty(n), np.empty(n), np.empty(n)
    for k in range(n):
        a = min(1.0, k * m.opt.timestep / settle_s)
        tau = a * torque_N_m
        screw = DR.stiffness_N_per_m * d.ten_length[0]
        m.dof_frictionloss[0] = friction_torque_N_m(p, tau, d.qvel[0], screw)
        d.ctrl[:] = 0.0
        d.qfrc_applied[0] = tau
        d.qfrc_applied[1] = -a * load_N
        mujoco.mj_step(m, d)
        phi[k], w[k], tf[k] = d.qpos[0], d.qvel[0], m.dof_frictionloss[0]
    return m, d, phi, w, tf


def test_the_levels_are_the_efficiencies_closed_form():
    p = _params()
    F = 5000.0
    assert friction_torque_N_m(p, 2.0, 10.0, F) == pytest.approx(DR.coulomb_torque_N_m + R * F * (1 / DR.driving_efficiency - 1))
    assert friction_torque_N_m(p, 0.5, -10.0, F) == pytest.approx(DR.coulomb_torque_N_m + R * F * (1 - DR.backdriving_efficiency))
    # at rest the breakaway level, by the direction the motor would win
    assert friction_torque_N_m(p, 2.0, 0.0, F) == pytest.approx(DR.stiction_ratio * friction_torque_N_m(p, 2.0, 10.0, F))
    assert friction_torque_N_m(p, 0.5, 0.0, F) == pytest.approx(DR.stiction_ratio * friction_torque_N_m(p, 0.5, -10.0, F))
    assert 0.89 < DR.driving_efficiency < 0.91 and 0.89 < DR.backdriving_efficiency < DR.driving_efficiency


@pytest.mark.parametrize("side", ["driving", "back-driven"])
def test_breakaway_at_the_closed_form_and_no_creep_inside_the_band(side):
    """The rotor holds (no creep: under 1e-6 rad in 0.25 s) 1 % inside the breakaway torque and slips 1 % beyond it:
    breakaway at r·F ± s·(T_c + λ·r·F) (λ = 1/η_d − 1 driving, 1 − η_b back-driven)."""
    F = 5000.0
    p = _params()
    if side == "driving":
        edge = R * F + DR.stiction_ratio * (p.coulomb_torque_N_m + p.drive_loss * R * F)
        inside, outside = 0.99 * edge, 1.01 * edge
    else:
        edge = R * F - DR.stiction_ratio * (p.coulomb_torque_N_m + p.back_loss * R * F)
        inside, outside = 1.01 * edge, 0.99 * edge
    _, _, phi, _, _ = _drive(inside, F)
    hold = phi[int(0.05 / 1e-4):]
    assert np.ptp(hold) < 1e-6  # rad (0.2 nm of rod)
    _, _, phi, w, _ = _drive(outside, F)
    assert abs(phi[-1] - phi[int(0.05 / 1e-4)]) > 1e-3  # it moved
    assert np.sign(w[-1]) == (1.0 if side == "driving" else -1.0)


def test_the_friction_dissipates_its_work():
    """Slipping: the work in (motor torque, load) less the kinetic and spring energy gained and the
    tendon's damping is ∫ T_f·|ω| dt, the friction's work, to 0.5 %."""
    F = 3000.0
    tau = 1.3 * (R * F + DR.stiction_ratio * (DR.coulomb_torque_N_m + (1 / DR.driving_efficiency - 1) * R * F))
    m = mujoco.MjModel.from_xml_string(MJCF)
    d = mujoco.MjData(m)
    p = _params()
    dt = m.opt.timestep
    w_in = w_fric = w_damp = 0.0
    e0 = None
    for k in range(4000):
        a = min(1.0, k * dt / 0.05)
        screw = DR.stiffness_N_per_m * d.ten_length[0]
        m.dof_frictionloss[0] = friction_torque_N_m(p, a * tau, d.qvel[0], screw)
        d.qfrc_applied[:] = [a * tau, -a * F]
        v0 = d.qvel.copy()
        mujoco.mj_step(m, d)
        vm = 0.5 * (v0 + d.qvel)  # the step's mean velocity (implicit in the velocity: the work of held forces)
        if k == 500:  # after the ramps
            mujoco.mj_energyPos(m, d)
            mujoco.mj_energyVel(m, d)
            e0 = d.energy.sum()
            w_in = w_fric = w_damp = 0.0
        w_in += (d.qfrc_applied @ vm) * dt
        w_fric += m.dof_frictionloss[0] * abs(vm[0]) * dt
        w_damp += DR.damping_N_s_per_m * (R * vm[0] - vm[1]) ** 2 * dt
    mujoco.mj_energyPos(m, d)
    mujoco.mj_energyVel(m, d)
    gained = d.energy.sum() - e0
    assert w_fric > 0.05 * w_in  # the friction takes a good part of it
    assert w_in - gained - w_damp == pytest.approx(w_fric, rel=5e-3)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_the_rig_drives_and_is_back_driven_at_the_efficiencies(direction):
    """In the rig, a constant rod speed under a constant hinge moment: the mean motor torque is
    r·F/η_d + T_c driving (moving against the load) and r·F·η_b − T_c back-driven (moving with it), plus
    the rotor's viscous drag, within 1 % (F from the link force, no imperfections, no noise)."""
    speed = 0.01 * direction  # m/s
    sets = ["duration_s=1.2", "sensors.noise=false", "sensors.quantization=false", "imperfections.ema1={}",
            "hinge_moment={kind=\"constant\", value=1200.0}",
            f"position={{kind=\"piecewise_linear\", times_s=[0.0, 0.2, 1.2], values=[0.0, 0.0, {speed}]}}"]
    r = run(load_scenario("uncompensated", sets))
    s, t = r.signals, r.time_s
    steady = (t > 0.6) & (t < 1.15)
    tau = np.mean(s["ema1/motor/torque_N_m"][steady])
    F = np.mean(s["ema1/force_N"][steady])
    w = np.mean(s["ema1/motor/speed_rad_s"][steady])
    load = R * abs(F)
    # a positive hinge moment pulls the rods (F < 0): extending the rod (speed > 0) moves with the load
    with_load = np.sign(speed) == -np.sign(F)
    drag = DR.coulomb_torque_N_m + RIG.ema.motor.viscous_friction_N_m_s_per_rad * abs(w)  # both oppose the motion
    expect = load * DR.backdriving_efficiency - drag if with_load else load / DR.driving_efficiency + drag
    assert abs(tau) == pytest.approx(expect, rel=1e-2)
    no_friction = run(load_scenario("uncompensated", sets + ["rig.ema.drivetrain.friction=false"]))
    tau0 = np.mean(no_friction.signals["ema1/motor/torque_N_m"][steady])
    assert abs(abs(tau) - abs(tau0)) > 0.05 * abs(tau0)  # the friction shows


def test_a_friction_mismatch_makes_force_fight_at_motion_reversal_and_the_pi_takes_most_of_it():
    """friction_reversal (shortened): the 1.5x / 0.5x friction spread makes the force fight, concentrated
    at the motion reversals (3x its RMS elsewhere); with equal friction it is a fraction; the PI removes
    most of it."""
    base = ["duration_s=4.0", "stages=[]"]
    m = lambda *s: run(load_scenario("friction_reversal", base + list(s))).metrics  # noqa: E731
    spread = m()
    equal = m("imperfections.ema1.friction_scale=1.0", "imperfections.ema2.friction_scale=1.0")
    pi = m("controllers.feedback.enabled=true")
    assert spread["force_fight_rms_reversals_N"] > 2.0 * spread["force_fight_rms_N"]
    assert equal["force_fight_rms_reversals_N"] < 0.2 * spread["force_fight_rms_reversals_N"]
    assert pi["force_fight_rms_reversals_N"] < 0.5 * spread["force_fight_rms_reversals_N"]


def test_the_reversal_mask_finds_the_reversals_and_not_a_hold():
    from rigsim.simulation.metrics import reversal_mask

    t = np.arange(0, 4, 1e-3)
    x = 0.02 * np.cos(np.pi * t)  # reversals at t = 1, 2, 3
    mask = reversal_mask(t, x)
    assert set(np.round(t[mask & (np.abs(t - np.round(t)) < 1e-9)])) == {1.0, 2.0, 3.0}
    assert np.isclose(mask.sum() * 1e-3, 3 * 0.1, atol=3e-3)
    hold = np.where(t < 2, 0.01 * t, 0.02)  # a ramp then a hold: no reversal
    assert not reversal_mask(t, hold).any()


def _friction_force(m, d, dof: int) -> float:
    """The friction-loss constraint's torque on ``dof`` in MuJoCo's last step."""
    rows = np.nonzero((d.efc_type[:d.nefc] == mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)
                      & (d.efc_id[:d.nefc] == dof))[0]
    return float(d.efc_force[rows[0]]) if len(rows) else 0.0


SLIDING_RAD_S = 1e-4  # above the no-slip pass's residual speed of a held rotor (~1e-6 rad/s)


def _coulomb_violations(samples, dt_s: float):
    """From (friction torque, speed at the step's start, at its end, level) samples of physics steps: how
    many steps slide throughout (the speed's sign kept, above the held rotor's residual) with a torque
    that is not the full level against the motion; how many of those put power in; and the energy the
    friction puts in over the ratio of the energy it takes out. In MuJoCo's implicit step the position
    moves by the end speed times the step, so f·ω_end·dt is the friction's work in the step."""
    f, w0, w1, level = (np.array(c) for c in zip(*samples))
    sliding = (w0 * w1 > 0.0) & (np.abs(w0) > SLIDING_RAD_S)
    wrong = np.count_nonzero(np.abs(f[sliding] + level[sliding] * np.sign(w1[sliding])) > 1e-6 * level[sliding])
    power = f * w1
    created = float(np.sum(power[power > 0.0])) * dt_s
    taken = float(-np.sum(power[power < 0.0])) * dt_s
    return dict(wrong=wrong, pushing=int(np.count_nonzero(sliding & (power > 0.0))), created_over_taken=created / taken,
                sliding=int(np.count_nonzero(sliding)))


def test_the_friction_opposes_the_motion_at_its_full_level_on_every_physics_step_through_reversals():
    """The rig's own model (every EMA's rotor), a torque reversing at 5 Hz with 4 times the friction level:
    on every physics step that slides throughout, the rotor gets the Coulomb torque, the full level
    against its motion, so the friction puts no power in; the steps that start from rest or cross zero
    put in a few 1e-8 of what the friction takes out (MuJoCo's soft friction constraint at its default
    time constant pushes along the motion for milliseconds after each reversal: 2 % of it)."""
    from rigsim import Simulator

    sim = Simulator(load_scenario("uncompensated", ["rig.ema_count=3"]))
    m = sim.model
    d = mujoco.MjData(m)
    dofs = [m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{e}_motor")] for e in sim.ema_names]
    level = m.dof_frictionloss[dofs[0]]
    assert level > 0.0
    samples, reversals = [], 0
    for k in range(int(1.0 / m.opt.timestep)):
        t = k * m.opt.timestep
        for j, dof in enumerate(dofs):
            d.qfrc_applied[dof] = 4.0 * level * np.sin(2.0 * np.pi * 5.0 * t + j)
        w0 = d.qvel[dofs].copy()
        mujoco.mj_step(m, d)
        reversals += int(w0[0] * d.qvel[dofs[0]] < 0.0)
        samples += [(_friction_force(m, d, dof), w0[j], d.qvel[dof], m.dof_frictionloss[dof])
                    for j, dof in enumerate(dofs)]
    v = _coulomb_violations(samples, m.opt.timestep)
    assert reversals >= 9 and v["sliding"] > 0.8 * len(samples)
    assert v["wrong"] == 0 and v["pushing"] == 0
    # what is left is the implicit step's transition at rest or through zero: a few 1e-8 of the work
    assert v["created_over_taken"] < 1e-6


@pytest.mark.parametrize("duration_s", [pytest.param(2.2, id="first-reversals"),
                                        pytest.param(None, id="whole-run", marks=pytest.mark.slow)])
def test_the_rig_friction_is_coulomb_at_every_reversal_of_friction_reversal(duration_s):
    """The closed-loop rig (the loop sets the friction level from the load every step): at each rig
    tick's last physics step, every EMA, through every reversal of `friction_reversal`, a rotor sliding
    throughout the step gets the full level against its motion and puts no power in."""
    from rigsim import Simulator

    sets = [f"duration_s={duration_s}"] if duration_s else []
    sim = Simulator(load_scenario("friction_reversal", sets))
    sim.reset()
    m, d = sim.model, sim.data
    dofs = [m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{e}_motor")] for e in sim.ema_names]
    plant = sim._loop.emas.plant  # the loop's record: each rotor's speed at the start of its last step
    samples, reversals, last = [], 0, np.zeros(len(dofs))
    while not sim.done:
        sim.advance(1)
        w = d.qvel[dofs]
        reversals += int(np.count_nonzero(w * last < 0.0))
        last = np.where(np.abs(w) > SLIDING_RAD_S, w, last)
        samples += [(_friction_force(m, d, dof), plant[j].speed_rad_s, d.qvel[dof], m.dof_frictionloss[dof])
                    for j, dof in enumerate(dofs)]
    v = _coulomb_violations(samples, m.opt.timestep)
    assert reversals >= 2 * len(dofs)
    assert v["wrong"] == 0 and v["pushing"] == 0
    assert v["created_over_taken"] < 1e-6
