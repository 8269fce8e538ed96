"""The rig computer's monitors and its redundancy management, every rig tick, on what it measures.

Each monitor compares a residual r with its threshold; r above it for the confirmation time latches
its alarm (the time it confirmed, :data:`MONITOR_STATE`, :data:`EMA_MONITOR_STATE`; −1: none). With
the tick counter ``n`` of consecutive ticks above, the alarm confirms when (n − 1)·T_rig reaches the
confirmation time: a step fault's detection latency is the time to the first tick above the threshold
plus the confirmation time (rounded up to ticks).

- force fight (rig-wide): r = max_j |z_j|, z = S·F_lc the measured force-fight coordinates. Its
  action stops the force-fight compensation (the controllers' corrections stop reaching the references).
- position tracking (per EMA): r = x_meas − x_model, x_model a first-order model of the closed position
  loop driven by the command the loop got, x_model += α·(x*_cmd − x_model), α = 1 − exp(−K_PP·r·T_rig)
  (the P position loop's closed-loop pole, the speed and current loops taken as fast). Its action
  passivates the EMA.
- load cell against motor current (per EMA): r = LP(F_lc − F_m), F_m the force the motor's torque
  1.5·k_t·I_q implies at the rod through the nominal drivetrain model (:func:`drivetrain_force_N`: the
  rotor's inertia J·ω̇ and the gear and screw friction inverted), LP a first-order low-pass (coefficient
  ``lc_alpha``); its threshold is ``lc_threshold_N`` + ``lc_relative``·|F_lc| (what the model leaves:
  the stiction band at reversals, the EMAs' own spread of friction and k_t). A second, gross level
  compares the unfiltered F_lc − F_m with ``lc_gross_threshold_N`` + ``lc_relative``·|F_lc| over the
  short ``lc_gross_confirm_s``: a large wrong reading is caught within milliseconds, before the
  force-fight feedback has turned it into a real force fight of its size, and a small one by the
  filtered level (a threshold that falls with the time a residual lasts). Either level raises the
  alarm; its action stops the force-fight compensation. While a level is above its threshold and not
  yet confirmed (``lc_hold``), the rig computer holds every correction at the value it had before and
  tells the controllers the compensation is off (:data:`MONITOR_STATE` ``holding``): the references do
  not move on a suspect reading, so the compensation stops from the last trusted correction; a
  suspicion that clears resumes the corrections through a fading offset (bumpless).
- LVDT against resolver (per EMA): r = d − d_0, d = x_LVDT − (r·φ − F_lc/k_GB): the LVDT against the rod
  position that the motor angle and the gearbox's compliance under the measured load imply; d_0 at
  the first tick (the static offset the rig calibrates out). Its action passivates the EMA.

Passivation: the rig computer switches the EMA's motor off (windings shorted through the damping resistor: a damper; or open: free,
``monitors.passivation``); the last EMA still driven is never passivated (its alarm still latches).
The rest is re-planned (:func:`passivated`):

- with two or more EMAs still driven (a rig of three or four), they go on in active/active mode with
  the force-fight compensation of that set (``monitors.reduced_set_compensation``): the rig computer
  switches to the set's coordinates (:func:`rigsim.blocks.rig_computer.reconfigure`, made before the
  run), and the compensation, if the force-fight monitor or the passivated EMA's load-cell monitor
  had stopped it, starts again (the passivation isolated the fault those alarms saw; the force-fight
  monitor is re-armed on the new set). The commanded positions stay continuous: the difference between
  the correction applied before and the new one is kept as an offset that fades out with
  ``monitors.compensation_fade_s``;
- with one left, the force-fight compensation stops: the controllers' corrections stop reaching the
  references, and the correction last applied fades out with the time constant
  ``monitors.compensation_fade_s`` (no step in the healthy EMA's reference; 0: at once).

The compensation stops for as long as any of its reasons holds (``stop_reasons``, a bit mask: the
force-fight alarm, a passivation that left one EMA, an alarm on each EMA's readings). With monitors off
(``enabled`` 0) nothing runs.

User monitors (``[[monitors.custom]]``) are controllers that correct nothing: they run before the
controllers every rig tick and write requests into their rows of :data:`MONITOR_REQUESTS` (passivate
an EMA, stop the compensation). The rig computer takes a request at its next tick, as its own
monitors' alarms (:func:`act_on_requests`), and records when and what it did in its own
:data:`REQUEST_ACTIONS` rows.
"""

from __future__ import annotations

import math

from rigsim.base.jit import kernel
from rigsim.base.records import Record
from rigsim.blocks.rig_computer import measured_coordinate_N, reconfigure

MONITOR_PARAMETERS = Record("monitor parameters", {
    "enabled": "1: the monitors run", "ff_on": "1: the force-fight monitor runs", "ff_threshold_N": "its threshold",
    "ff_confirm_s": "its confirmation time", "tracking_on": "1: the tracking monitor runs",
    "tracking_threshold_m": "its threshold", "tracking_confirm_s": "its confirmation time",
    "tracking_alpha": "1 - exp(-K_PP r T_rig): the position-loop model's step",
    "lvdt_on": "1: the LVDT/resolver monitor runs", "lvdt_threshold_m": "its threshold",
    "lvdt_confirm_s": "its confirmation time", "lc_on": "1: the load-cell/current monitor runs",
    "lc_threshold_N": "its threshold", "lc_relative": "its threshold's share of |F_lc|",
    "lc_alpha": "1 - exp(-T_rig/tau): its low-pass step", "lc_confirm_s": "its confirmation time",
    "lc_gross_threshold_N": "its unfiltered level's threshold", "lc_gross_confirm_s": "that level's confirmation time",
    "lc_hold": "1: while a level is above its threshold and not confirmed, the corrections hold",
    "lc_ratio_m_per_rad": "r (nominal)", "lc_torque_per_amp_N_m_per_A": "1.5 k_t (nominal)", "lc_inertia_kg_m2": "J_m: the rotor's inertia (nominal)",
    "lc_coulomb_N_m": "T_c (nominal)", "lc_drive_loss": "1/η_d - 1 (nominal)", "lc_back_loss": "1 - η_b (nominal)",
    "lc_stiction_speed_rad_s": "below it the friction's direction is unknown",
    "passivation_mode": "MOTOR_* of a passivated EMA",
    "reduced_set_on": "1: two or more EMAs left driven go on with the compensation of their set",
    "correction_fade": "exp(-T_rig/tau): the stopped compensation's correction, kept a tick later",
    "rig_period_s": "T_rig",
}, integers=("enabled", "ff_on", "tracking_on", "lvdt_on", "lc_on", "lc_hold", "passivation_mode", "reduced_set_on"))
MONITOR_STATE = Record("monitor state (rig-wide)", {
    "ff_residual_N": "max_j |z_j| this tick", "ff_ticks": "consecutive ticks above the threshold",
    "ff_alarm_s": "when the force-fight alarm first confirmed (-1: none)",
    "ff_latched": "1: the force-fight alarm holds (a reconfiguration re-arms it)",
    "compensation_off": "1: the force-fight compensation is stopped (stop_reasons not 0)",
    "stop_reasons": "why: STOP_FORCE_FIGHT | STOP_PASSIVATION | 1 << (STOP_EMA_BIT + i) (an alarm on EMA i's readings)",
    "passivated_mask": "bit i: EMA i + 1 passivated", "reconfigured": "1: the coordinates changed this tick",
    "started": "1: past the first tick",
    "holding": "1: a load-cell monitor is confirming (a level above its threshold): the corrections hold",
    "held": "holding at the last tick's command (its end resumes the corrections bumplessly)",
}, integers=("ff_ticks", "ff_latched", "compensation_off", "stop_reasons", "passivated_mask", "reconfigured",
             "started", "holding", "held"))
# the bits of MONITOR_STATE.stop_reasons
STOP_FORCE_FIGHT, STOP_PASSIVATION = 1, 2  # a passivation that left one EMA (or reduced sets off)
STOP_EMA_BIT = 2  # an alarm on EMA i's readings (its load-cell monitor, a user monitor): 1 << (STOP_EMA_BIT + i)
# the bits of EMA_INPUTS.alarms: the EMA's latched alarms, as the controllers see them
ALARM_TRACKING, ALARM_LVDT_RESOLVER, ALARM_LOAD_CELL = 1, 2, 4
# what a user monitor asks of the rig computer: one row per EMA (rigsim.simulation.controller.RigContext.requests)
MONITOR_REQUESTS = Record("a user monitor's requests", {
    "passivate": "set to 1: passivate this EMA", "stop_compensation": "set to 1: stop the force-fight compensation "
    "(this EMA's readings are not to be trusted)",
}, integers=("passivate", "stop_compensation"))
# what the rig computer did with each request (its own record, beside the monitor's): when, and how
ACT_DONE, ACT_REFUSED, ACT_NO_EFFECT = 1, 2, 3  # done; refused (the last EMA driven); the EMA passivated already
REQUEST_ACTIONS = Record("the rig computer's actions on a user monitor's requests", {
    "passivate_s": "when it took the passivation request (-1: none)", "passivate_result": "ACT_*",
    "stop_s": "when it took the stop request (-1: none)", "stop_result": "ACT_*",
}, integers=("passivate_result", "stop_result"))
EMA_MONITOR_STATE = Record("EMA monitor state", {
    "model_m": "the position-loop model's x", "tracking_residual_m": "x_meas - x_model",
    "tracking_ticks": "consecutive ticks above", "tracking_alarm_s": "when confirmed (-1: none)",
    "lvdt_d0_m": "d at the first tick", "lvdt_residual_m": "d - d_0", "lvdt_ticks": "consecutive ticks above",
    "lvdt_alarm_s": "when confirmed (-1: none)", "lc_residual_N": "LP(F_lc - F_m)",
    "lc_ticks": "consecutive ticks above", "lc_alarm_s": "when confirmed (-1: none)",
    "lc_raw_N": "F_lc - F_m (unfiltered)", "lc_gross_ticks": "consecutive ticks it is above its threshold",
    "lc_speed_rad_s": "the resolver speed of the last tick (for ω̇)",
}, integers=("tracking_ticks", "lvdt_ticks", "lc_ticks", "lc_gross_ticks"))


@kernel
def confirm(residual, threshold, ticks, period_s, confirm_s):
    """(ticks above the threshold, confirmed) after this tick's ``residual``."""
    ticks = ticks + 1 if abs(residual) > threshold else 0
    return ticks, ticks > 0 and (ticks - 1) * period_s >= confirm_s - 1e-12


@kernel
def lvdt_resolver_gap_m(lvdt_m, motor_angle_rad, ratio_m_per_rad, load_cell_N, gearbox_stiffness_N_per_m):
    """d = x_LVDT − (r·φ − F/k_GB) [m]: the rod position the LVDT reads against the one the motor angle
    and the gearbox's compliance under the load cell's force imply."""
    return lvdt_m - (ratio_m_per_rad * motor_angle_rad - load_cell_N / gearbox_stiffness_N_per_m)


@kernel
def driven_count(faults):
    """How many EMAs the rig computer still drives (not passivated)."""
    driven = 0
    for k in range(faults.shape[0]):
        if not faults[k].passivated:
            driven += 1
    return driven


@kernel
def passivate(i, faults, mode):
    """Passivate EMA ``i`` (its motor ``mode``: MOTOR_SHORT or MOTOR_OPEN) unless it is the last one
    driven; True: done."""
    driven = driven_count(faults)
    if faults[i].passivated or driven <= 1:
        return False
    faults[i].passivated, faults[i].passivation_mode = 1, mode
    faults[i].passivation_order = faults.shape[0] - driven + 1
    return True


@kernel
def force_fight_monitor(p, st, S, ema_inputs, time_s):
    """The rig-wide monitor on the measured force-fight coordinates, while two or more EMAs are driven
    (with one left, F_1 − F_2 is load sharing, not a fight); returns True at the run's first tick (the
    per-EMA monitors initialise their models then)."""
    first = st.started == 0
    st.started = 1
    driven = 0
    for i in range(ema_inputs.shape[0]):
        driven += 1 - ema_inputs[i].passivated
    if p.ff_on and driven >= 2:
        level = 0.0
        for j in range(S.shape[0]):
            level = max(level, abs(measured_coordinate_N(S, j, ema_inputs)))
        st.ff_residual_N = level
        st.ff_ticks, ok = confirm(level, p.ff_threshold_N, st.ff_ticks, p.rig_period_s, p.ff_confirm_s)
        if ok and not st.ff_latched:
            st.ff_latched = 1
            if st.ff_alarm_s < 0.0:
                st.ff_alarm_s = time_s
            stop_compensation(st, STOP_FORCE_FIGHT)
    return first


@kernel
def alarm_bits(e):
    """EMA monitor state ``e``'s latched alarms as ALARM_* bits."""
    return ((ALARM_TRACKING if e.tracking_alarm_s >= 0.0 else 0) | (ALARM_LVDT_RESOLVER if e.lvdt_alarm_s >= 0.0 else 0)
            | (ALARM_LOAD_CELL if e.lc_alarm_s >= 0.0 else 0))


@kernel
def stop_compensation(st, reason):
    """The force-fight compensation stops for ``reason`` (a STOP_* bit)."""
    st.stop_reasons |= reason
    st.compensation_off = 1


@kernel
def passivated(i, rig, faults):
    """EMA ``i`` has just been passivated: re-plan the rest (see the module docstring). True: the
    remaining EMAs go on with the compensation of their set."""
    p, st = rig.monitor_params[0], rig.monitor_state[0]
    st.passivated_mask |= 1 << i
    if driven_count(faults) < 2:
        stop_compensation(st, STOP_PASSIVATION)
        return False
    # two or more left: their set's coordinates (the monitors and the logs read them), composed with a
    # switch earlier in this tick so that the controllers map their state once, from the last tick's set
    reconfigure(st.passivated_mask, rig.S, rig.D, rig.S_sets, rig.D_sets, rig.T, st.reconfigured)
    st.reconfigured = 1
    st.ff_latched, st.ff_ticks = 0, 0  # re-armed on the new set
    if p.reduced_set_on:  # the passivation isolated what the force-fight alarm and this EMA's readings' saw
        st.stop_reasons &= ~(STOP_FORCE_FIGHT | (1 << (STOP_EMA_BIT + i)))
    else:
        st.stop_reasons |= STOP_PASSIVATION
    st.compensation_off = 1 if st.stop_reasons != 0 else 0
    faults[i].reconfigured = 1 if st.compensation_off == 0 else 2
    return st.compensation_off == 0


@kernel
def drivetrain_force_N(p, torque_N_m, speed_rad_s, accel_rad_s2):
    """F [N] the motor's torque implies at the rod through the nominal drivetrain: the rotor's inertia
    out (τ_net = τ − J·ω̇), then the efficiency-based friction of :mod:`rigsim.blocks.drivetrain`
    inverted: τ_net − s·T_c = r·F·(1 + λ) when F points along the motion s, r·F·(1 − λ) against it
    (λ = 1/η_d − 1 driving, 1 − η_b back-driven). Below the stiction speed the friction's direction is
    unknown: τ_net/r."""
    r = p.lc_ratio_m_per_rad
    tau = torque_N_m - p.lc_inertia_kg_m2 * accel_rad_s2
    if abs(speed_rad_s) <= p.lc_stiction_speed_rad_s:
        return tau / r
    s = 1.0 if speed_rad_s > 0.0 else -1.0
    lam = p.lc_drive_loss if torque_N_m * speed_rad_s > 0.0 else p.lc_back_loss
    g = tau - s * p.lc_coulomb_N_m
    return g / (r * (1.0 + lam)) if g * s > 0.0 else g / (r * (1.0 - lam))


@kernel
def load_cell_monitor(p, e, m, first, time_s):
    """One EMA's load cell against the force its motor current implies through the drivetrain model
    (:func:`drivetrain_force_N`, ω̇ from the resolver speed of the last tick; 0 at the run's ``first``
    tick); True when its alarm confirmed this tick."""
    accel = 0.0 if first else (m.motor_speed_rad_s - e.lc_speed_rad_s) / p.rig_period_s
    e.lc_speed_rad_s = m.motor_speed_rad_s
    motor_force_N = drivetrain_force_N(p, p.lc_torque_per_amp_N_m_per_A * m.motor_current_q_A, m.motor_speed_rad_s,
                                       accel)
    e.lc_raw_N = m.load_cell_force_N - motor_force_N
    e.lc_residual_N += p.lc_alpha * (e.lc_raw_N - e.lc_residual_N)
    if not p.lc_on:
        return False
    relative = p.lc_relative * abs(m.load_cell_force_N)
    e.lc_ticks, ok = confirm(e.lc_residual_N, p.lc_threshold_N + relative, e.lc_ticks, p.rig_period_s, p.lc_confirm_s)
    e.lc_gross_ticks, gross = confirm(e.lc_raw_N, p.lc_gross_threshold_N + relative, e.lc_gross_ticks, p.rig_period_s,
                                      p.lc_gross_confirm_s)
    if (ok or gross) and e.lc_alarm_s < 0.0:
        e.lc_alarm_s = time_s
        return True
    return False


@kernel
def load_cell_confirming(p, monitors, faults):
    """True while a driven EMA's load-cell monitor has a level above its threshold and has not confirmed
    its alarm (with ``lc_hold``): the rig computer holds the corrections meanwhile."""
    if not (p.lc_on and p.lc_hold):
        return False
    for i in range(monitors.shape[0]):
        e = monitors[i]
        if not faults[i].passivated and e.lc_alarm_s < 0.0 and (e.lc_ticks > 0 or e.lc_gross_ticks > 0):
            return True
    return False


@kernel
def ema_monitors(p, e, m, command_m, gap_m, first, passivated, time_s):
    """One EMA's tracking and LVDT/resolver monitors (``e``: its :data:`EMA_MONITOR_STATE` row, ``m``: its
    rig-computer inputs, ``command_m``: the position command its loop got over the last tick, ``gap_m``:
    :func:`lvdt_resolver_gap_m`); True when an alarm confirmed this tick (a passivated EMA raises none)."""
    if first:
        e.model_m, e.lvdt_d0_m = m.position_meas_m, gap_m
    else:
        e.model_m += p.tracking_alpha * (command_m - e.model_m)
    e.tracking_residual_m = m.position_meas_m - e.model_m
    e.lvdt_residual_m = gap_m - e.lvdt_d0_m
    if passivated:
        return False
    alarm = False
    if p.tracking_on:
        e.tracking_ticks, ok = confirm(e.tracking_residual_m, p.tracking_threshold_m, e.tracking_ticks,
                                       p.rig_period_s, p.tracking_confirm_s)
        if ok and e.tracking_alarm_s < 0.0:
            e.tracking_alarm_s, alarm = time_s, True
    if p.lvdt_on:
        e.lvdt_ticks, ok = confirm(e.lvdt_residual_m, p.lvdt_threshold_m, e.lvdt_ticks, p.rig_period_s,
                                   p.lvdt_confirm_s)
        if ok and e.lvdt_alarm_s < 0.0:
            e.lvdt_alarm_s, alarm = time_s, True
    return alarm


def tracking_alpha(position_gain_rad_per_m_s: float, ratio_m_per_rad: float, rig_period_s: float) -> float:
    """α of the position-loop model: its pole K_PP·r [1/s] sampled at T_rig."""
    return 1.0 - math.exp(-position_gain_rad_per_m_s * ratio_m_per_rad * rig_period_s)


@kernel
def act_on_requests(rig, faults, time_s):
    """The user monitors' requests (``rig.requests``: a row of :data:`MONITOR_REQUESTS` per monitor and EMA),
    each taken once, the outcome in ``rig.request_actions``: a stop as an alarm on that EMA's readings, a
    passivation as the built-in monitors' (refused for the last EMA driven)."""
    req, act, mp, st = rig.requests, rig.request_actions, rig.monitor_params[0], rig.monitor_state[0]
    for k in range(req.shape[0]):
        for i in range(req.shape[1]):
            r, a = req[k, i], act[k, i]
            if r.stop_compensation and a.stop_s < 0.0:
                a.stop_s, a.stop_result = time_s, ACT_NO_EFFECT
                if not faults[i].passivated:
                    stop_compensation(st, 1 << (STOP_EMA_BIT + i))
                    a.stop_result = ACT_DONE
            if r.passivate and a.passivate_s < 0.0:
                a.passivate_s = time_s
                if faults[i].passivated:
                    a.passivate_result = ACT_NO_EFFECT
                elif passivate(i, faults, mp.passivation_mode):
                    faults[i].passivated_s, a.passivate_result = time_s, ACT_DONE
                    passivated(i, rig, faults)
                else:
                    a.passivate_result = ACT_REFUSED
