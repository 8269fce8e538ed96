"""The compiled rig loop: a rig tick's sensors, then (after the controllers) its actuation, ECU ticks and physics steps.

A rig tick is two kernels with the force-fight controllers between them (:mod:`rigsim.engine.loopgen`
compiles the three into one span function, :mod:`rigsim.simulation.simulator` runs spans of ``CHUNK_RIG_TICKS``):

- :func:`measure_tick`: the sensors of every EMA into the rig computer's inputs (:mod:`rigsim.blocks.rig_computer`);
- the controllers' ``correct`` and ``update`` (:mod:`rigsim.simulation.controller`);
- :func:`advance_tick`: each EMA's commanded position (reference + corrections), its P position loop,
  the hydraulic load control; then per ECU tick the PI speed and current loops, per physics step the
  PMSM, the ball screw's lead error, ``mj_step`` itself, the link forces and the load-cell filters;
  per log sample a row of the log records (:mod:`rigsim.engine.signals`) and the divergence checks.

Every EMA is a row of its blocks' records (``for i in range(n_ema)``): the number of EMAs is data.
``mj_step`` is called through its C symbol (ctypes, :func:`mj_step_c`) on the model and data the Python
bindings own (``MjModel._address``, ``MjData._address``): the loop reads and writes the same memory as
the bindings' array views it is given. All loop state lives in records, so a call resumes where the
last one stopped. The blocks' arithmetic is in their own modules; this module only sequences them.

The kernels take a few named tuples (built once by :mod:`rigsim.simulation.simulator`; fields by name, :data:`Mj` ...
:data:`Io` below): MuJoCo's ``mj_step`` and addresses, its array views, the rig-wide records
(:data:`RIG_PARAMETERS`, :data:`RIG_STATE`, the force-fight coordinates S and D, the references), each
block's per-EMA records, the load cylinders' records, the pre-drawn noise, the log records, and the
rig computer's inputs with the corrections (``u``, ``c``, the stepping API's ``external``).
"""

from __future__ import annotations

import ctypes
import math
from collections import namedtuple
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

from rigsim.blocks.cascade import ecu_tick, position_tick
from rigsim.blocks.drivetrain import friction_torque_N_m, lead_error_m, link_force_N
from rigsim.blocks.faults import (JAM_TORQUE_N_M, MOTOR_DRIVEN, MOTOR_SHORT, SENSOR_NOISE, activate_faults,
                                  load_cell_with_fault_N, lvdt_with_fault_m, motor_mode, resolver_angle_rad,
                                  resolver_speed_rad_s, sensor_faults_off, worn_clearance_m)
from rigsim.base.jit import inline_kernel
from rigsim.blocks.load_control import applied_hinge_moment_N_m, load_tick
from rigsim.blocks.monitors import (STOP_EMA_BIT, act_on_requests, alarm_bits, ema_monitors, force_fight_monitor,
                                   load_cell_confirming, load_cell_monitor, lvdt_resolver_gap_m, passivate, passivated,
                                   stop_compensation)
from rigsim.blocks.motor import back_emf_speed, cogging_torque_N_m, dead_time_error_dq_V, pmsm_step
from rigsim.base.records import Record
from rigsim.blocks.sensors import NOISE_CURRENT, NOISE_CURRENT_D, NOISE_LOAD_CELL, NOISE_LVDT, NOISE_SPEED, load_cell_filter_step, load_cell_sample_N, lvdt_reading_m, measured_position_m

CHUNK_RIG_TICKS = 100  # rig ticks per call (50 ms simulated at 2 kHz): divides the noise blocks

# the groups of arrays the kernels take, by name (numba compiles a named field to a fixed slot)
Mj = namedtuple("Mj", "step model data")  # mj_step and the addresses of the bindings' mjModel, mjData
Views = namedtuple("Views", "qpos qvel ctrl qfrc_applied ten_length ten_velocity actuator_moment frictionloss "
                   "tendon_stiffness tendon_damping tendon_lengthspring")  # MuJoCo's (the last four: mjModel's,
# changed by faults)
Rig = namedtuple("Rig", "params state S D S_sets D_sets T position_refs references faults fault_noise "
                 "monitor_params monitor_state requests request_actions")  # S, D: the driven set's (rig_computer.reconfigure); T: its state
# map; fault_noise: the noise bursts' standard normal samples (a row per burst, a column per rig tick);
# requests: the user monitors' (monitors.MONITOR_REQUESTS, one row per monitor and EMA), request_actions:
# what the rig computer did with them (monitors.REQUEST_ACTIONS, alike)
Emas = namedtuple("Emas", "ids sensors sensor_state latency drivetrain pmsm pmsm_damped pmsm_faulted "
                  "pmsm_faulted_damped pmsm_state cascade cascade_state plant faults monitors")
# pmsm_damped: the motor in damping mode (R + R_d); *_faulted: with the EMA's motor fault (its own motor otherwise)
Loads = namedtuple("Loads", "params state")
Noise = namedtuple("Noise", "rig ecu first_tick")  # (tick, sensor, EMA) blocks and the block's first rig tick
Log = namedtuple("Log", "rig emas health_rig health_emas")  # the rig-wide and per-EMA log rows (health: 0 rows when off)
Io = namedtuple("Io", "rig_inputs ema_inputs u c external")  # what the controllers read and write

RIG_PARAMETERS = Record("rig loop parameters", {
    "physics_step_s": "dt: MuJoCo's step", "rig_period_s": "T_rig: the rig computer's period",
    "ecu_div": "physics steps per ECU tick", "rig_div": "physics steps per rig tick",
    "log_div": "physics steps per log sample", "ecu_per_rig": "ECU ticks per rig tick",
    "n_steps": "physics steps of the run", "n_log": "log rows of the run",
    "hinge_qpos": "qpos index of the surface hinge", "lead_error_on": "1: apply the ball screws' lead error",
    "stroke_bound_m": "divergence: |x_rod| beyond this", "housing_bound_m": "divergence: |x_h| beyond this",
    "current_bound_A": "divergence: |I_q| beyond this", "force_bound_N": "divergence: |F| beyond this",
    "deflection_bound_rad": "divergence: |δ| beyond this",
}, integers=("ecu_div", "rig_div", "log_div", "ecu_per_rig", "n_steps", "n_log", "hinge_qpos", "lead_error_on"))
RIG_STATE = Record("rig loop state", {
    "step": "physics steps done", "row": "log rows written", "log_countdown": "physics steps to the next log row",
    "latency_index": "the load cells' latency ring position", "measured_tick": "the tick the inputs hold (-1: none)",
    "diverged": "divergence code (DIVERGED_STATES; 0: none)", "diverged_ema": "the EMA that diverged (0-based)",
    "divergence_value": "the value that crossed its bound", "divergence_bound": "that bound",
}, integers=("step", "row", "log_countdown", "latency_index", "measured_tick", "diverged", "diverged_ema"))
RIG_REFERENCES = Record("rig references", {
    "hinge_moment_N_m": "T_h demanded of the load control", "force_fight_N": "ΔF* demanded of the controllers",
})
EMA_IDS = Record("EMA ids", {
    "rod_qpos": "qpos of emaN_rod_slide", "rod_dof": "dof of emaN_rod_slide",
    "housing_qpos": "qpos of emaN_housing_slide", "motor_qpos": "qpos of emaN_motor",
    "motor_dof": "dof of emaN_motor", "motor_ctrl": "ctrl of emaN_motor_torque", "link_tendon": "emaN_surface_link",
    "gearbox_tendon": "emaN_gearbox",
}, integers=("rod_qpos", "rod_dof", "housing_qpos", "motor_qpos", "motor_dof", "motor_ctrl", "link_tendon",
             "gearbox_tendon"))
EMA_PLANT = Record("EMA values of the current tick and step", {
    "position_cmd_m": "commanded position x* (reference + corrections)",
    "speed_rad_s": "motor speed at the start of the physics step", "torque_N_m": "motor torque of the step",
    "previous_speed_rad_s": "motor speed at the start of the previous physics step",
    "force_N": "link force after the step (compression +)",
    "correction_m": "the correction applied on top of the reference (fades out once the compensation stops)",
    "bump_m": "a reconfiguration's offset: the correction before it less the new one, fading out",
})
# the divergence codes (0: none), by name, and the state each names in the error (with the EMA)
(DIVERGED_ROD, DIVERGED_HOUSING, DIVERGED_CURRENT, DIVERGED_FORCE, DIVERGED_DEFLECTION,
 DIVERGED_SPEED) = range(1, 7)
DIVERGED_STATES = {DIVERGED_ROD: "rod/position_m", DIVERGED_HOUSING: "housing/position_m",
                   DIVERGED_CURRENT: "motor/current_q_A", DIVERGED_FORCE: "force_N",
                   DIVERGED_DEFLECTION: "surface/deflection_rad",
                   DIVERGED_SPEED: "motor/speed_rad_s (not finite)"}


@lru_cache(maxsize=1)
def mj_step_c():
    """``mj_step(const mjModel*, mjData*)`` from the library the Python bindings loaded (same file,
    so the same loaded copy). Declared on 64-bit integers: on the 64-bit ABIs MuJoCo ships for,
    pointers and 64-bit integers are passed alike, and the addresses come as integers."""
    pkg = Path(mujoco.__file__).parent
    libs = sorted(pkg.glob("libmujoco.so*")) + sorted(pkg.glob("libmujoco*.dylib")) + sorted(pkg.glob("mujoco*.dll"))
    if not libs:
        raise RuntimeError(f"no MuJoCo shared library next to {mujoco.__file__}")
    lib = ctypes.CDLL(str(libs[0]))
    return ctypes.CFUNCTYPE(None, ctypes.c_uint64, ctypes.c_uint64)(("mj_step", lib))


@inline_kernel
def measure_tick(rk, views, rig, emas, noise, io):
    """Sensors in at rig tick ``rk``: fills the rig computer's inputs ``io`` (once per tick)."""
    qpos, qvel = views.qpos, views.qvel
    rig_p, st, pos_refs, refs = rig.params[0], rig.state[0], rig.position_refs, rig.references
    ids, sens_p, sens_st, lat_buf, mot_st = emas.ids, emas.sensors, emas.sensor_state, emas.latency, emas.pmsm_state
    rig_noise, noise_rk0 = noise.rig, noise.first_tick
    rig_in, ema_in = io.rig_inputs[0], io.ema_inputs
    if st.measured_tick == rk:
        return
    t = rk * rig_p.rig_period_s
    faults = emas.faults
    if rig.faults.shape[0]:
        activate_faults(rig.faults, faults, t, qpos[rig_p.hinge_qpos], refs[rk].hinge_moment_N_m)
        apply_fault_changes(views, emas, t)
    b = rk - noise_rk0
    idx = st.latency_index
    nxt = (idx + 1) % lat_buf.shape[1]
    for i in range(ids.shape[0]):
        m = ema_in[i]
        m.position_ref_m = pos_refs[i, rk]
        burst = rig.fault_noise[faults[i].lvdt_noise_row, rk] if faults[i].lvdt_mode == SENSOR_NOISE else 0.0
        m.lvdt_position_m = lvdt_with_fault_m(faults[i], lvdt_reading_m(sens_p[i], qpos[ids[i].rod_qpos],
                                                                         rig_noise[b, NOISE_LVDT, i]),
                                              m.lvdt_position_m, t, burst)
        m.position_meas_m = measured_position_m(sens_p[i], m.lvdt_position_m,
                                                resolver_angle_rad(faults[i], qpos[ids[i].motor_qpos]))
        sens_st[i].load_cell_sampled_N = load_cell_with_fault_N(
            faults[i], load_cell_sample_N(sens_st[i], sens_p[i], rig_noise[b, NOISE_LOAD_CELL, i]),
            sens_st[i].load_cell_sampled_N, t)
        lat_buf[i, idx] = sens_st[i].load_cell_sampled_N
        m.load_cell_force_N = lat_buf[i, nxt]
        m.motor_speed_rad_s = resolver_speed_rad_s(faults[i], qvel[ids[i].motor_dof])
        m.motor_current_q_A = mot_st[i].current_q_A
    st.latency_index = nxt
    rig_in.tick = rk
    rig_in.time_s = t
    rig_in.force_fight_ref_N = refs[rk].force_fight_N
    rig_in.hinge_moment_ref_N_m = refs[rk].hinge_moment_N_m
    st.measured_tick = rk
    if rig.monitor_params[0].enabled:
        monitor_tick(views, rig, emas, io, t)
    # what the monitors decided, for the controllers (a learning law stops learning on faulty data)
    rig_in.compensation_on = 1 - max(rig.monitor_state[0].compensation_off, rig.monitor_state[0].holding)
    rig_in.reconfigured = rig.monitor_state[0].reconfigured
    rig_in.force_fight_alarm = rig.monitor_state[0].ff_latched
    rig.monitor_state[0].reconfigured = 0
    for i in range(ids.shape[0]):
        ema_in[i].passivated = faults[i].passivated
        ema_in[i].motor_mode = motor_mode(faults[i])
        ema_in[i].alarms = alarm_bits(emas.monitors[i])


@inline_kernel
def apply_fault_changes(views, emas, time_s):
    """What the applied faults change in the model each rig tick: a broken rod end's surface link carries
    nothing from then on; a wearing rod end's dead band widens (MuJoCo's tendon and the loop's link law
    alike); a lost resolver's angle freezes at its onset."""
    for i in range(emas.ids.shape[0]):
        f = emas.faults[i]
        if f.resolver_lost and time_s == f.resolver_onset_s:  # its angle freezes where the rotor is
            f.resolver_angle_rad = views.qpos[emas.ids[i].motor_qpos]
        if f.wear_rate_m_per_s > 0.0:
            d, t = emas.drivetrain[i], emas.ids[i].link_tendon
            if time_s == f.wear_onset_s:  # its first tick: the band as built
                f.wear_low_m, f.wear_high_m = d.link_low_m, d.link_high_m
            half = 0.5 * worn_clearance_m(f, time_s)
            d.link_low_m, d.link_high_m = f.wear_low_m - half, f.wear_high_m + half
            views.tendon_lengthspring[t, 0], views.tendon_lengthspring[t, 1] = d.link_low_m, d.link_high_m
        if f.disconnected and not f.link_cut:
            t = emas.ids[i].link_tendon
            views.tendon_stiffness[t], views.tendon_damping[t] = 0.0, 0.0
            d = emas.drivetrain[i]
            d.link_stiffness_N_per_m, d.link_damping_N_s_per_m = 0.0, 0.0
            f.link_cut = 1


@inline_kernel
def monitor_tick(views, rig, emas, io, t):
    """The rig computer's monitors on this tick's inputs, and their actions (:mod:`rigsim.blocks.monitors`)."""
    mp, mst, ema_in = rig.monitor_params[0], rig.monitor_state[0], io.ema_inputs
    ids, sens_p, drive_p, faults = emas.ids, emas.sensors, emas.drivetrain, emas.faults
    first = force_fight_monitor(mp, mst, rig.S, ema_in, t)
    for i in range(ids.shape[0]):
        m = ema_in[i]
        gap = lvdt_resolver_gap_m(m.lvdt_position_m, resolver_angle_rad(faults[i], views.qpos[ids[i].motor_qpos]),
                                  sens_p[i].ratio_m_per_rad,
                                  m.load_cell_force_N, drive_p[i].gearbox_stiffness_N_per_m)
        if ema_monitors(mp, emas.monitors[i], m, emas.plant[i].position_cmd_m, gap, first, faults[i].passivated, t):
            if passivate(i, faults, mp.passivation_mode):
                faults[i].passivated_s = t
                passivated(i, rig, faults)
        if load_cell_monitor(mp, emas.monitors[i], m, first, t) and not faults[i].passivated:
            stop_compensation(mst, 1 << (STOP_EMA_BIT + i))
    if rig.requests.shape[0]:
        act_on_requests(rig, faults, t)
    mst.holding = load_cell_confirming(mp, emas.monitors, faults)


@inline_kernel
def start_corrections(io):
    """Before the controllers: u = 0, c = the stepping API's external correction."""
    u, c, external = io.u, io.c, io.external
    for j in range(u.shape[0]):
        u[j] = 0.0
    for i in range(c.shape[0]):
        c[i] = external[i]


@inline_kernel
def command_positions(rig, emas, io):
    """Each EMA's commanded position x*_i = x*_ref,i + Σ_j D_ij·u_j + c_i, into its position loop; at a
    reconfiguration the step between the correction applied before and the new one is kept as an
    offset that fades out (bumpless)."""
    D = rig.D
    casc_p, casc_st, plant = emas.cascade, emas.cascade_state, emas.plant
    ema_in, u, c = io.ema_inputs, io.u, io.c
    mst = rig.monitor_state[0]
    compensating = mst.compensation_off == 0
    holding = mst.holding == 1
    resumed = mst.held == 1 and not holding  # a suspicion cleared: resume from the held corrections
    mst.held = 1 if holding else 0
    reconfigured = io.rig_inputs[0].reconfigured
    fade = rig.monitor_params[0].correction_fade
    for i in range(ema_in.shape[0]):
        x = ema_in[i].position_ref_m
        if compensating and holding:  # a load-cell monitor is confirming: the last correction holds
            x += plant[i].correction_m
        elif compensating:
            for j in range(u.shape[0]):
                x += D[i, j] * u[j]
            x += c[i]
            pl = plant[i]
            if reconfigured or resumed:
                pl.bump_m = pl.correction_m - (x - ema_in[i].position_ref_m)
            elif pl.bump_m != 0.0:
                pl.bump_m *= fade
            if pl.bump_m != 0.0:
                x += pl.bump_m
            pl.correction_m = x - ema_in[i].position_ref_m
        else:  # the monitors stopped the compensation: its last correction fades out, the stepping API's stays
            plant[i].correction_m *= fade
            x += plant[i].correction_m + io.external[i]
        plant[i].position_cmd_m = x
        position_tick(casc_st[i], casc_p[i], x, ema_in[i].position_meas_m)


@inline_kernel
def physics_step(rk, j, mj, views, rig, emas, noise):
    """One physics step of rig tick ``rk`` (sub-step ``j``): ECU tick when due, PMSM, lead error, mj_step,
    link forces and load-cell filters."""
    qpos, qvel, ctrl, qfrc = views.qpos, views.qvel, views.ctrl, views.qfrc_applied
    ten_len, ten_vel = views.ten_length, views.ten_velocity
    rig_p = rig.params[0]
    ids, sens_p, sens_st, drive_p, plant = emas.ids, emas.sensors, emas.sensor_state, emas.drivetrain, emas.plant
    mot_p, mot_st, casc_p, casc_st = emas.pmsm, emas.pmsm_state, emas.cascade, emas.cascade_state
    ecu_noise = noise.ecu
    ecu_due = j % rig_p.ecu_div == 0
    e = (rk - noise.first_tick) * rig_p.ecu_per_rig + j // rig_p.ecu_div
    lead_on = rig_p.lead_error_on
    for i in range(ids.shape[0]):
        ema, pl, cs, ms = ids[i], plant[i], casc_st[i], mot_st[i]
        w = qvel[ema.motor_dof]
        pl.previous_speed_rad_s = pl.speed_rad_s
        pl.speed_rad_s = w
        mode = motor_mode(emas.faults[i])
        mp = emas.pmsm_faulted[i] if emas.faults[i].motor_faulted else mot_p[i]
        if mode == MOTOR_DRIVEN:
            lost = emas.faults[i].resolver_lost
            cd, sd = 1.0, 0.0
            if lost:  # the ECU's frame sits Δ = P·(φ − φ_0) behind the rotor's
                dl = mp.pole_pairs * (qpos[ema.motor_qpos] - emas.faults[i].resolver_angle_rad)
                cd, sd = math.cos(dl), math.sin(dl)
            if ecu_due:
                if lost:  # the currents it reads rotated into its frame; its speed reading 0
                    ecu_tick(cs, casc_p[i], 0.0,
                             sd * ms.current_d_A + cd * ms.current_q_A + ecu_noise[e, NOISE_CURRENT, i],
                             cd * ms.current_d_A - sd * ms.current_q_A + ecu_noise[e, NOISE_CURRENT_D, i])
                else:
                    ecu_tick(cs, casc_p[i], w + ecu_noise[e, NOISE_SPEED, i],
                             ms.current_q_A + ecu_noise[e, NOISE_CURRENT, i],
                             ms.current_d_A + ecu_noise[e, NOISE_CURRENT_D, i])
            # the back-EMF at the step's mid-point speed (MuJoCo integrates the torque over the step after this)
            v_d, v_q = cs.voltage_d_V, cs.voltage_q_V
            if lost:  # its voltages, on the rotor's axes
                v_d, v_q = cd * v_d + sd * v_q, cd * v_q - sd * v_d
            if mp.dead_time_voltage_V != 0.0:  # what the inverter delivers of the commanded voltages
                dv_d, dv_q = dead_time_error_dq_V(mp, ms.current_d_A, ms.current_q_A, qpos[ema.motor_qpos])
                v_d, v_q = v_d + dv_d, v_q + dv_q
            torque = pmsm_step(ms, mp, v_d, v_q, back_emf_speed(w, pl.previous_speed_rad_s))
        elif mode == MOTOR_SHORT:  # damping mode: the windings shorted through R_d, v = 0; the back-EMF current brakes
            damped = emas.pmsm_faulted_damped[i] if emas.faults[i].motor_faulted else emas.pmsm_damped[i]
            torque = pmsm_step(ms, damped, 0.0, 0.0, back_emf_speed(w, pl.previous_speed_rad_s))
        else:  # windings open: no current flows
            ms.current_d_A = ms.current_q_A = ms.mean_current_d_A = ms.mean_current_q_A = 0.0
            ms.mean_current_sq_A2 = 0.0
            torque = 0.0
        pl.torque_N_m = torque
        # the shaft gets the electromagnetic torque and the cogging torque at the step's start angle
        ctrl[ema.motor_ctrl] = (torque + cogging_torque_N_m(mp, qpos[ema.motor_qpos]) if mp.cogging_torque_N_m != 0.0
                                else torque)
        d = drive_p[i]
        # the drivetrain's dry friction level for this step (MuJoCo's friction loss holds or slips at it);
        # a seized screw holds the shaft
        if emas.faults[i].jammed:
            views.frictionloss[ema.motor_dof] = JAM_TORQUE_N_M
        else:
            views.frictionloss[ema.motor_dof] = (friction_torque_N_m(d, torque, w, d.gearbox_stiffness_N_per_m
                                                                     * ten_len[ema.gearbox_tendon])
                                                 if d.friction_on else 0.0)
        if lead_on:  # the ball screw's lead error: the nut sits e(s) off the nominal screw
            g = d.gearbox_stiffness_N_per_m * lead_error_m(d.ratio_m_per_rad * qpos[ema.motor_qpos],
                                                           d.lead_error_per_m, d.lead_error_periodic_m,
                                                           d.lead_wavenumber_rad_per_m)
            qfrc[ema.rod_dof] = g
            qfrc[ema.motor_dof] = -d.ratio_m_per_rad * g
    mj.step(mj.model, mj.data)
    for i in range(ids.shape[0]):
        d, t = drive_p[i], ids[i].link_tendon
        f = link_force_N(ten_len[t], ten_vel[t], d.link_stiffness_N_per_m, d.link_damping_N_s_per_m,
                         d.link_low_m, d.link_high_m)
        plant[i].force_N = f
        load_cell_filter_step(sens_st[i], sens_p[i], f)


@inline_kernel
def log_row(views, rig, emas, loads, log, io):
    """One row of the log records, from the state after the physics step."""
    qpos, act_moment = views.qpos, views.actuator_moment
    rig_p, st, S = rig.params[0], rig.state[0], rig.S
    ids, mot_st, casc_st, plant = emas.ids, emas.pmsm_state, emas.cascade_state, emas.plant
    rig_in, ema_in = io.rig_inputs[0], io.ema_inputs
    r = log.rig[st.row]
    r.time_s = st.step * rig_p.physics_step_s
    r.surface_deflection_rad = qpos[rig_p.hinge_qpos]
    r.surface_hinge_moment_ref_N_m = rig_in.hinge_moment_ref_N_m
    r.surface_hinge_moment_N_m = applied_hinge_moment_N_m(loads.params, loads.state, act_moment)
    true_ff = measured_ff = 0.0
    for i in range(ids.shape[0]):
        e = log.emas[st.row, i]
        e.position_ref_m = plant[i].position_cmd_m
        e.rod_position_m = qpos[ids[i].rod_qpos]
        e.lvdt_position_m = ema_in[i].lvdt_position_m
        e.position_meas_m = ema_in[i].position_meas_m
        e.housing_position_m = qpos[ids[i].housing_qpos]
        e.motor_angle_rad = qpos[ids[i].motor_qpos]
        e.motor_speed_rad_s = views.qvel[ids[i].motor_dof]  # at the stamp: after the physics step
        e.motor_speed_demand_rad_s = casc_st[i].speed_demand_rad_s
        e.motor_current_q_A = mot_st[i].current_q_A
        e.motor_current_demand_A = casc_st[i].current_demand_A
        e.motor_voltage_q_V = casc_st[i].voltage_q_V
        e.motor_current_d_A = mot_st[i].current_d_A
        e.motor_current_d_demand_A = casc_st[i].current_d_demand_A
        e.motor_voltage_d_V = casc_st[i].voltage_d_V
        e.motor_torque_N_m = plant[i].torque_N_m
        e.force_N = plant[i].force_N
        e.load_cell_force_N = ema_in[i].load_cell_force_N
        e.load_cell_sampled_N = emas.sensor_state[i].load_cell_sampled_N
        if S.shape[0] > 0:
            true_ff += S[0, i] * plant[i].force_N
            measured_ff += S[0, i] * ema_in[i].load_cell_force_N
    r.force_fight_true_N = true_ff
    r.force_fight_measured_N = measured_ff
    r.force_fight_reference_N = rig_in.force_fight_ref_N
    if log.health_rig.shape[0] > 0:
        health_row(rig, emas, log, st.row)
    st.row += 1


@inline_kernel
def health_row(rig, emas, log, row):
    """The rig's health signals of log row ``row`` (faults and monitors)."""
    mst = rig.monitor_state[0]
    h = log.health_rig[row]
    h.monitor_force_fight_N = mst.ff_residual_N
    h.monitor_compensation_on = 1.0 - mst.compensation_off
    h.monitor_corrections_held = mst.holding
    for i in range(emas.ids.shape[0]):
        f, e, he = emas.faults[i], emas.monitors[i], log.health_emas[row, i]
        he.fault_active = f.active - sensor_faults_off(f, log.rig[row].time_s)
        he.motor_mode = motor_mode(f)
        he.monitor_passivated = f.passivated
        he.monitor_tracking_residual_m = e.tracking_residual_m
        he.monitor_lvdt_residual_m = e.lvdt_residual_m
        he.monitor_load_cell_residual_N = e.lc_residual_N
        he.monitor_load_cell_raw_residual_N = e.lc_raw_N


@inline_kernel
def check_divergence(views, rig, emas):
    """Sets the rig state's divergence code, EMA, value and bound when a state left its bound."""
    qpos, qvel = views.qpos, views.qvel
    rig_p, st = rig.params[0], rig.state[0]
    ids, mot_st, plant = emas.ids, emas.pmsm_state, emas.plant
    n = ids.shape[0]
    for code in range(DIVERGED_ROD, DIVERGED_FORCE + 1):  # the bounded states, in this order
        for i in range(n):
            if code == DIVERGED_ROD:
                v, bound = qpos[ids[i].rod_qpos], rig_p.stroke_bound_m
            elif code == DIVERGED_HOUSING:
                v, bound = qpos[ids[i].housing_qpos], rig_p.housing_bound_m
            elif code == DIVERGED_CURRENT:
                v, bound = mot_st[i].current_q_A, rig_p.current_bound_A
            else:
                v, bound = plant[i].force_N, rig_p.force_bound_N
            if not abs(v) < bound:
                st.diverged, st.diverged_ema, st.divergence_value, st.divergence_bound = code, i, v, bound
                return
    if not abs(qpos[rig_p.hinge_qpos]) < rig_p.deflection_bound_rad:  # not finite, or turned past its range
        st.diverged, st.diverged_ema = DIVERGED_DEFLECTION, -1
        st.divergence_value, st.divergence_bound = qpos[rig_p.hinge_qpos], rig_p.deflection_bound_rad
        return
    # the states without a bound: one sum is the cheap test, then the culprit is named
    total = qpos[rig_p.hinge_qpos]
    for i in range(n):
        total += qvel[ids[i].motor_dof]
    if not np.isfinite(total):
        if not np.isfinite(qpos[rig_p.hinge_qpos]):
            st.diverged, st.diverged_ema = DIVERGED_DEFLECTION, -1
            st.divergence_value, st.divergence_bound = qpos[rig_p.hinge_qpos], np.nan
            return
        for i in range(n):
            if not np.isfinite(qvel[ids[i].motor_dof]):
                st.diverged, st.diverged_ema = DIVERGED_SPEED, i
                st.divergence_value, st.divergence_bound = qvel[ids[i].motor_dof], np.nan
                return


@inline_kernel
def advance_tick(rk, mj, views, rig, emas, loads, noise, log, io):
    """Rig tick ``rk`` after the controllers: commanded positions, load control, then its physics steps
    with log rows. Returns True when the run ends (its last step, or a divergence)."""
    rig_p, st = rig.params[0], rig.state[0]
    command_positions(rig, emas, io)
    load_tick(loads.params, loads.state, io.rig_inputs[0].hinge_moment_ref_N_m, views.actuator_moment, views.ctrl)
    for j in range(rig_p.rig_div):
        physics_step(rk, j, mj, views, rig, emas, noise)
        st.step += 1
        if st.log_countdown == 0:
            st.log_countdown = rig_p.log_div
            if st.row < rig_p.n_log:
                log_row(views, rig, emas, loads, log, io)
        st.log_countdown -= 1
        # every step, so that the reported time is the step that left a bound (a small cost a step;
        # bench/step_cost.py measures the loop)
        check_divergence(views, rig, emas)
        if st.diverged or st.step >= rig_p.n_steps:
            return True
    return False
