"""The compiled rig loop: rig-computer ticks, ECU ticks and physics steps around MuJoCo's ``mj_step``.

:func:`rig_ticks` runs a span of rig-computer ticks in one call (``rigsim.sim`` calls it every
``CHUNK_RIG_TICKS`` ticks, between which it hands blocks to the sinks, reports progress and checks
for Ctrl-C). Per tick: sensors in (LVDT or resolver, load cells through the bus latency), the
force-fight feedback and GRNN feedforward, the P position loops, the hydraulic load control; per
ECU tick: the PI speed and current loops; per physics step: the PMSM, the ball screw's lead error,
``mj_step`` itself, the link forces and the load-cell analogue filters; per log sample: a row of the
signal table and the divergence checks.

``mj_step`` is called through its C symbol (ctypes, :func:`mj_step_c`) on the model and data the
Python bindings own (``MjModel._address``, ``MjData._address``): the loop reads and writes the same
memory as the bindings' array views it is given (qpos, qvel, ctrl, ...), so the state is the
bindings' state between calls. All loop state lives in arrays, so a call resumes where the last one
stopped. The blocks' arithmetic is in their own modules (:mod:`rigsim.motor`, :mod:`rigsim.cascade`,
:mod:`controllers.feedforward`, :mod:`rigsim.pi`); this module only sequences them.
"""

from __future__ import annotations

import ctypes
import math
from functools import lru_cache
from pathlib import Path

import mujoco

from controllers.feedforward import ff_correction, ff_learn
from .cascade import CURRENT_DEMAND, SPEED_DEMAND, VOLTAGE, ecu_tick, position_tick
from .jit import kernel
from .motor import CURRENT_Q, pmsm_step
from .pi import clamped_pi_step, clip

CHUNK_RIG_TICKS = 100  # rig ticks per call (50 ms simulated at 2 kHz): divides the noise blocks

# --- integer parameters (ids into the MuJoCo arrays, rate ratios, switches)
(I_HINGE_Q, I_ROD1_Q, I_ROD2_Q, I_HOUSING1_Q, I_HOUSING2_Q, I_MOTOR1_Q, I_MOTOR2_Q, I_MOTOR1_V, I_MOTOR2_V,
 I_ROD1_V, I_ROD2_V, I_TORQUE1_U, I_TORQUE2_U, I_LINK1_T, I_LINK2_T, I_LOAD1_U, I_LOAD2_U, I_MOMENT1,
 I_MOMENT2, I_ECU_DIV, I_RIG_DIV, I_LOG_DIV, I_N_STEPS, I_RESOLVER, I_LEAD_ON, I_FEEDBACK_ON, I_GRNN_ON,
 I_WEIGHTS_DIV, I_N_LOG, I_ECU_PER_RIG) = range(30)
N_INT = 30
# --- float parameters
(F_DT, F_T_RIG, F_SPLIT1, F_SPLIT2, F_LVDT_RES, F_LVDT_G1, F_LVDT_O1, F_LVDT_G2, F_LVDT_O2, F_LC_G1, F_LC_O1,
 F_LC_G2, F_LC_O2, F_LC_ALPHA, F_R_DRIVE, F_RES_Q, F_KGB1, F_KGB2, F_EPS1, F_LPA1, F_EPS2, F_LPA2, F_KW, F_K1,
 F_K2, F_DMP1, F_DMP2, F_LO1, F_HI1, F_LO2, F_HI2, F_LOAD_ALPHA, F_LOAD_FMAX, F_STROKE_BOUND,
 F_HOUSING_BOUND, F_CURRENT_BOUND, F_FORCE_BOUND) = range(37)
N_FLOAT = 37
# --- float state carried between calls (the filters), and the value and bound that diverged
S_F1_FILT, S_F2_FILT, S_LOAD_F1, S_LOAD_F2, S_DIV_VALUE, S_DIV_BOUND = range(6)
N_STATE = 6
# --- integer state: counters, the latency ring index, and the divergence code (0: none)
J_STEP, J_ROW, J_LOG_COUNTDOWN, J_LAT_INDEX, J_N_WEIGHTS, J_DIVERGED = range(6)
N_ISTATE = 6
# divergence codes -> the state named in the error
DIVERGED_STATES = {1: "ema rod position_m", 2: "ema housing position_m", 3: "ema motor current_q_A",
                   4: "ema force_N", 5: "surface/deflection_rad or motor speed"}
# rows of the per-tick reference table
REF_EMA1, REF_EMA2, REF_HINGE_MOMENT, REF_FORCE_FIGHT = range(4)
# the GRNN's possible inputs (controllers.grnn.inputs names), as the loop computes them
GRNN_INPUTS = ("force", "stroke", "speed")
GRNN_FORCE, GRNN_STROKE, GRNN_SPEED = range(3)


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


def load_kernels() -> None:
    """Load (after a change: compile) the rig loop now, by a 1 ms run of a shipped scenario: the
    loop has one signature for every configuration, so this serves every later run of the process."""
    from .scenario import load_scenario
    from .sim import Simulator

    Simulator(load_scenario("uncompensated", ["duration_s=0.001"])).run()


def cache_present() -> bool:
    """Whether the compiled rig loop is on disk (False: the next run compiles it first, ~20 s).

    Reads numba's cache index path (not a public API): any surprise counts as present, so a
    changed numba only costs the notice."""
    try:
        return Path(rig_ticks._cache._cache_file._index_path).exists()
    except AttributeError:
        return True


@kernel
def _ema_row(r, k, xref, x, lvdt, pos, housing, angle, w, casc, current, torque, force, load_cell):
    """One EMA's columns of a log row from column k (the order of ``sim.SIGNALS_PER_EMA``)."""
    r[k] = xref
    r[k + 1] = x
    r[k + 2] = lvdt
    r[k + 3] = pos
    r[k + 4] = housing
    r[k + 5] = angle
    r[k + 6] = w
    r[k + 7] = casc[SPEED_DEMAND]
    r[k + 8] = current
    r[k + 9] = casc[CURRENT_DEMAND]
    r[k + 10] = casc[VOLTAGE]
    r[k + 11] = torque
    r[k + 12] = force
    r[k + 13] = load_cell


@kernel
def rig_ticks(mj_step, m_ptr, d_ptr, rk0, rk1, qpos, qvel, ctrl, qfrc, ten_len, ten_vel, act_moment,
              ip, fp, refs, rig_noise, ecu_noise, noise_rk0,
              casc_st, casc_p, mot_st, mot_p, st, ist, lat_buf,
              fb_st, fb_p,
              theta, ff_q, ff_inputs, ff_corr, ff_learn_arrays,
              buf, w_t, w_buf):
    """Run rig ticks rk0 .. rk1-1. Returns early, with ist[J_DIVERGED] set, when a bound is crossed.

    ``ff_corr`` and ``ff_learn_arrays`` are the tuples :class:`controllers.feedforward.GrnnFeedforward`
    gives (``correction_arrays``, ``learn_arrays``)."""
    dt, t_rig = fp[F_DT], fp[F_T_RIG]
    ecu_div, rig_div, log_div, n_steps = ip[I_ECU_DIV], ip[I_RIG_DIV], ip[I_LOG_DIV], ip[I_N_STEPS]
    epr = ip[I_ECU_PER_RIG]
    hq, r1q, r2q, h1q, h2q = ip[I_HINGE_Q], ip[I_ROD1_Q], ip[I_ROD2_Q], ip[I_HOUSING1_Q], ip[I_HOUSING2_Q]
    m1q, m2q, m1v, m2v = ip[I_MOTOR1_Q], ip[I_MOTOR2_Q], ip[I_MOTOR1_V], ip[I_MOTOR2_V]
    r1v, r2v, u1, u2 = ip[I_ROD1_V], ip[I_ROD2_V], ip[I_TORQUE1_U], ip[I_TORQUE2_U]
    l1t, l2t, la1, la2, ma1, ma2 = (ip[I_LINK1_T], ip[I_LINK2_T], ip[I_LOAD1_U], ip[I_LOAD2_U],
                                    ip[I_MOMENT1], ip[I_MOMENT2])
    fb_on, ff_on, resolver, lead_on = ip[I_FEEDBACK_ON], ip[I_GRNN_ON], ip[I_RESOLVER], ip[I_LEAD_ON]
    n_log = ip[I_N_LOG]
    r_drive, lvdt_res, res_q = fp[F_R_DRIVE], fp[F_LVDT_RES], fp[F_RES_Q]
    lc_alpha = fp[F_LC_ALPHA]
    k1, k2, dmp1, dmp2 = fp[F_K1], fp[F_K2], fp[F_DMP1], fp[F_DMP2]
    lo1, hi1, lo2, hi2 = fp[F_LO1], fp[F_HI1], fp[F_LO2], fp[F_HI2]
    kgb1, kgb2, eps1, lpa1, eps2, lpa2, kw = (fp[F_KGB1], fp[F_KGB2], fp[F_EPS1], fp[F_LPA1], fp[F_EPS2],
                                              fp[F_LPA2], fp[F_KW])
    c1, c2, p1, p2 = casc_st[0], casc_st[1], casc_p[0], casc_p[1]
    mo1, mo2, mp1, mp2 = mot_st[0], mot_st[1], mot_p[0], mot_p[1]
    f_ranges, f_exps, f_grid, f_inv2s2, f_scratch, f_a_now, f_sc = ff_corr
    nlat = lat_buf.shape[1]
    step, row, log_countdown, lat_idx = ist[J_STEP], ist[J_ROW], ist[J_LOG_COUNTDOWN], ist[J_LAT_INDEX]
    f1_filt, f2_filt, load_f1, load_f2 = st[S_F1_FILT], st[S_F2_FILT], st[S_LOAD_F1], st[S_LOAD_F2]
    # set every tick (or physics step) before use; 0.0 for a controller that is off
    fb_u = ff_u = torque1 = torque2 = 0.0
    diverged = 0
    div_value = div_bound = 0.0
    f1 = f2 = 0.0
    for rk in range(rk0, rk1):
        b = rk - noise_rk0
        # ---- rig computer tick: sensors in, position loops, load control
        x1 = qpos[r1q]
        x2 = qpos[r2q]
        lvdt1 = fp[F_LVDT_G1] * x1 + fp[F_LVDT_O1] + rig_noise[b, 0]
        lvdt2 = fp[F_LVDT_G2] * x2 + fp[F_LVDT_O2] + rig_noise[b, 1]
        if lvdt_res != 0.0:
            lvdt1 = round(lvdt1 / lvdt_res) * lvdt_res
            lvdt2 = round(lvdt2 / lvdt_res) * lvdt_res
        if resolver:  # nut travel from the resolver angle: r * phi
            a1 = qpos[m1q]
            a2 = qpos[m2q]
            if res_q != 0.0:
                a1 = round(a1 / res_q) * res_q
                a2 = round(a2 / res_q) * res_q
            pos1 = r_drive * a1
            pos2 = r_drive * a2
        else:
            pos1 = lvdt1
            pos2 = lvdt2
        lat_buf[0, lat_idx] = fp[F_LC_G1] * f1_filt + fp[F_LC_O1] + rig_noise[b, 2]
        lat_buf[1, lat_idx] = fp[F_LC_G2] * f2_filt + fp[F_LC_O2] + rig_noise[b, 3]
        lat_idx = (lat_idx + 1) % nlat
        lc1_seen = lat_buf[0, lat_idx]
        lc2_seen = lat_buf[1, lat_idx]
        ff_ref = refs[REF_FORCE_FIGHT, rk]
        dF_seen = lc1_seen - lc2_seen
        if fb_on:
            fb_u = clamped_pi_step(fb_st, 0, fb_p[0], fb_p[1], ff_ref - dF_seen, fb_p[2], fb_p[3])
            fb_st[1] = fb_u
        if ff_on:
            for k in range(ff_inputs.shape[0]):
                i = ff_inputs[k]  # mean of the two EMAs: load-cell force, measured position, rod speed
                if i == GRNN_FORCE:
                    ff_q[k] = 0.5 * (lc1_seen + lc2_seen)
                elif i == GRNN_STROKE:
                    ff_q[k] = 0.5 * (pos1 + pos2)
                else:
                    ff_q[k] = 0.5 * r_drive * (qvel[m1v] + qvel[m2v])
            ff_u = ff_correction(theta, ff_q, f_ranges, f_exps, f_grid, f_inv2s2, f_scratch, f_a_now, f_sc)
        u_corr = fb_u + ff_u  # 0.0 with both controllers off: the references pass unchanged
        xref1 = refs[REF_EMA1, rk] + fp[F_SPLIT1] * u_corr
        xref2 = refs[REF_EMA2, rk] - fp[F_SPLIT2] * u_corr
        if ff_on:
            ff_learn(dF_seen, u_corr, *ff_learn_arrays)
            if rk % ip[I_WEIGHTS_DIV] == 0:
                nw = ist[J_N_WEIGHTS]
                w_t[nw] = rk * t_rig
                w_buf[nw, :] = theta
                ist[J_N_WEIGHTS] = nw + 1
        position_tick(c1, p1, xref1, pos1)
        position_tick(c2, p2, xref2, pos2)
        # load control: demanded moment split over the two cylinders, divided by each moment arm
        t_h = refs[REF_HINGE_MOMENT, rk]
        load_f1 += fp[F_LOAD_ALPHA] * (0.5 * t_h / act_moment[ma1] - load_f1)
        load_f2 += fp[F_LOAD_ALPHA] * (0.5 * t_h / act_moment[ma2] - load_f2)
        load_f1 = clip(load_f1, fp[F_LOAD_FMAX])
        load_f2 = clip(load_f2, fp[F_LOAD_FMAX])
        ctrl[la1] = load_f1
        ctrl[la2] = load_f2

        for j in range(rig_div):
            w1 = qvel[m1v]
            w2 = qvel[m2v]
            if j % ecu_div == 0:
                e = b * epr + j // ecu_div
                ecu_tick(c1, p1, w1 + ecu_noise[e, 0], mo1[CURRENT_Q] + ecu_noise[e, 2])
                ecu_tick(c2, p2, w2 + ecu_noise[e, 1], mo2[CURRENT_Q] + ecu_noise[e, 3])
            torque1 = pmsm_step(mo1, mp1, c1[VOLTAGE], w1)
            torque2 = pmsm_step(mo2, mp2, c2[VOLTAGE], w2)
            ctrl[u1] = torque1
            ctrl[u2] = torque2
            if lead_on:  # the ball screw's lead error: the nut sits e(s) off the nominal screw
                s1 = r_drive * qpos[m1q]
                s2 = r_drive * qpos[m2q]
                g1 = kgb1 * (eps1 * s1 + lpa1 * math.sin(kw * s1))
                g2 = kgb2 * (eps2 * s2 + lpa2 * math.sin(kw * s2))
                qfrc[r1v] = g1
                qfrc[m1v] = -r_drive * g1
                qfrc[r2v] = g2
                qfrc[m2v] = -r_drive * g2
            mj_step(m_ptr, d_ptr)
            step += 1
            # load path forces (compression +), from the compliant links themselves
            L1 = ten_len[l1t]
            L2 = ten_len[l2t]
            f1 = (k1 * (hi1 - L1) if L1 > hi1 else (k1 * (lo1 - L1) if L1 < lo1 else 0.0)) - dmp1 * ten_vel[l1t]
            f2 = (k2 * (hi2 - L2) if L2 > hi2 else (k2 * (lo2 - L2) if L2 < lo2 else 0.0)) - dmp2 * ten_vel[l2t]
            f1_filt += lc_alpha * (f1 - f1_filt)
            f2_filt += lc_alpha * (f2 - f2_filt)

            if log_countdown == 0:
                log_countdown = log_div
                if row < n_log:
                    delta = qpos[hq]
                    x1 = qpos[r1q]
                    x2 = qpos[r2q]
                    i1 = mo1[CURRENT_Q]
                    i2 = mo2[CURRENT_Q]
                    r = buf[row]
                    r[0] = step * dt
                    r[1] = delta
                    r[2] = t_h
                    r[3] = load_f1 * act_moment[ma1] + load_f2 * act_moment[ma2]
                    _ema_row(r, 4, xref1, x1, lvdt1, pos1, qpos[h1q], qpos[m1q], w1, c1, i1, torque1, f1, lc1_seen)
                    _ema_row(r, 18, xref2, x2, lvdt2, pos2, qpos[h2q], qpos[m2q], w2, c2, i2, torque2, f2, lc2_seen)
                    r[32] = f1 - f2
                    r[33] = lc1_seen - lc2_seen
                    r[34] = ff_ref
                    r[35] = fb_u
                    r[36] = fb_st[0] if fb_on else 0.0
                    r[37] = ff_u
                    r[38] = f_sc[1] if ff_on else 0.0
                    r[39] = f_sc[2] if ff_on else 0.0
                    row += 1
                    sb, hb, cb, fbd = fp[F_STROKE_BOUND], fp[F_HOUSING_BOUND], fp[F_CURRENT_BOUND], fp[F_FORCE_BOUND]
                    if not (abs(x1) < sb and abs(x2) < sb):
                        diverged, div_value, div_bound = 1, (x1 if not abs(x1) < sb else x2), sb
                    elif not (abs(qpos[h1q]) < hb and abs(qpos[h2q]) < hb):
                        diverged, div_bound = 2, hb
                        div_value = qpos[h1q] if abs(qpos[h1q]) >= abs(qpos[h2q]) else qpos[h2q]
                    elif not (abs(i1) < cb and abs(i2) < cb):
                        diverged, div_value, div_bound = 3, (i1 if abs(i1) >= abs(i2) else i2), cb
                    elif not (abs(f1) < fbd and abs(f2) < fbd):
                        diverged, div_value, div_bound = 4, (f1 if abs(f1) >= abs(f2) else f2), fbd
                    elif not math.isfinite(delta + w1 + w2):
                        diverged, div_value, div_bound = 5, delta + w1 + w2, math.nan
            log_countdown -= 1
            if diverged or step >= n_steps:
                break
        if diverged or step >= n_steps:
            break
    ist[J_STEP], ist[J_ROW], ist[J_LOG_COUNTDOWN], ist[J_LAT_INDEX] = step, row, log_countdown, lat_idx
    ist[J_DIVERGED] = diverged
    st[S_F1_FILT], st[S_F2_FILT], st[S_LOAD_F1], st[S_LOAD_F2] = f1_filt, f2_filt, load_f1, load_f2
    st[S_DIV_VALUE], st[S_DIV_BOUND] = div_value, div_bound
