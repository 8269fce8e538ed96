"""Faults of an EMA while the rig runs (:mod:`rigsim.model.faults` describes each): their activation and their laws.

Each scenario fault is a row of :data:`FAULT_EVENTS`; at the first rig tick at or after its onset
:func:`activate_faults` switches it on in its EMA's row of :data:`EMA_FAULT_STATE`, which the blocks read:

- the LVDT (:func:`lvdt_with_fault_m`) and the load cell (:func:`load_cell_with_fault_N`), every rig
  tick: bias, drift, gain, or stuck (the previous tick's value kept);
- the motor (``motor_mode``): driven by its ECU (0), windings open (1: no current, no torque) or
  short-circuited (2: v_d = v_q = 0, the PMSM's own back-EMF current brakes it, Eq. 2–3 with zero
  voltage), from an ECU loss or from the rig computer's passivation (:mod:`rigsim.blocks.monitors`);
- the motor's own parameters (``motor_faulted``): from a motor fault's onset the loop steps the PMSM with
  the EMA's faulty parameter row (flux, resistance, inductance scaled; built before the run);
- the ball screw (``jammed``): the rig loop holds the motor shaft with a dry-friction level of
  :data:`JAM_TORQUE_N_M`, far beyond any torque the motor (its stall torque) or the load puts on it;
- the surface link (``disconnected``): the loop sets its stiffness and damping to zero.

A fault-free row is all zeros and every law returns its input unchanged: a run without faults runs the
blocks' arithmetic exactly as without this module.
"""

from __future__ import annotations

from rigsim.base.jit import kernel
from rigsim.base.records import Record

# codes of FAULT_EVENTS.kind and of the modes (0: none)
KIND_JAM, KIND_DISCONNECT, KIND_ECU_LOSS, KIND_LVDT, KIND_LOAD_CELL, KIND_MOTOR = range(1, 7)
KIND_CODES = {"jam": KIND_JAM, "disconnect": KIND_DISCONNECT, "ecu_loss": KIND_ECU_LOSS, "lvdt": KIND_LVDT,
              "load_cell": KIND_LOAD_CELL, "motor": KIND_MOTOR}
MOTOR_DRIVEN, MOTOR_OPEN, MOTOR_SHORT = range(3)
SENSOR_BIAS, SENSOR_DRIFT, SENSOR_STUCK, SENSOR_GAIN = range(1, 5)
SENSOR_MODES = {"bias": SENSOR_BIAS, "drift": SENSOR_DRIFT, "stuck": SENSOR_STUCK, "gain": SENSOR_GAIN}
WINDINGS = {"open": MOTOR_OPEN, "short": MOTOR_SHORT}
# a seized screw's hold [N*m]: a thousand times what the motor (its stall torque, 9 N*m on the default
# rig) or the load through the screw (45 kN at r = 2e-4 m/rad, 9 N*m) can put on the shaft
JAM_TORQUE_N_M = 1.0e4

FAULT_EVENTS = Record("fault events", {
    "kind": "KIND_* code", "ema": "the faulty EMA (0-based)", "onset_s": "onset [s]",
    "mode": "SENSOR_* code (sensor faults) or MOTOR_* code (ECU loss)", "size": "bias or drift limit [m or N]",
    "rate": "drift rate [m/s]", "gain": "load-cell gain", "fired": "1: applied", "fired_s": "when applied [s]",
}, integers=("kind", "ema", "mode", "fired"))
EMA_FAULT_STATE = Record("EMA fault state", {
    "active": "number of faults applied to this EMA", "jammed": "1: the ball screw is seized",
    "disconnected": "1: the surface link is broken", "link_cut": "1: the loop has cut the link",
    "motor_faulted": "1: the PMSM runs on its faulty parameters",
    "fault_motor_mode": "MOTOR_* from a fault (ECU loss)", "passivated": "1: passivated by the rig computer",
    "passivated_s": "when it was passivated [s]",
    "reconfigured": "1: its passivation switched the others to their reduced set's compensation",
    "passivation_mode": "MOTOR_* of the passivation", "lvdt_mode": "SENSOR_* of the LVDT",
    "lvdt_size_m": "bias, or the drift's limit (0: none)", "lvdt_rate_m_per_s": "drift rate",
    "lvdt_onset_s": "drift start", "load_cell_mode": "SENSOR_* of the load cell", "load_cell_size_N": "bias",
    "load_cell_gain": "gain",
}, integers=("active", "jammed", "disconnected", "link_cut", "motor_faulted", "fault_motor_mode", "passivated",
             "reconfigured", "passivation_mode",
             "lvdt_mode", "load_cell_mode"))


@kernel
def activate_faults(events, faults, time_s):
    """Apply every fault whose onset has come (at rig time ``time_s``) to its EMA's row of ``faults``."""
    for k in range(events.shape[0]):
        ev = events[k]
        if ev.fired or time_s < ev.onset_s:
            continue
        ev.fired, ev.fired_s = 1, time_s
        f = faults[ev.ema]
        f.active += 1
        if ev.kind == KIND_JAM:
            f.jammed = 1
        elif ev.kind == KIND_DISCONNECT:
            f.disconnected = 1
        elif ev.kind == KIND_ECU_LOSS:
            f.fault_motor_mode = ev.mode
        elif ev.kind == KIND_MOTOR:
            f.motor_faulted = 1
        elif ev.kind == KIND_LVDT:
            f.lvdt_mode, f.lvdt_size_m, f.lvdt_rate_m_per_s, f.lvdt_onset_s = ev.mode, ev.size, ev.rate, time_s
        elif ev.kind == KIND_LOAD_CELL:
            f.load_cell_mode, f.load_cell_size_N, f.load_cell_gain = ev.mode, ev.size, ev.gain


@kernel
def lvdt_with_fault_m(f, reading_m, previous_m, time_s):
    """The LVDT reading the rig computer gets [m]: ``reading_m`` through the fault, if any."""
    if f.lvdt_mode == 0:
        return reading_m
    if f.lvdt_mode == SENSOR_BIAS:
        return reading_m + f.lvdt_size_m
    if f.lvdt_mode == SENSOR_DRIFT:
        drift = f.lvdt_rate_m_per_s * (time_s - f.lvdt_onset_s)
        if f.lvdt_size_m != 0.0 and abs(drift) > abs(f.lvdt_size_m):
            drift = f.lvdt_size_m
        return reading_m + drift
    return previous_m  # stuck


@kernel
def load_cell_with_fault_N(f, sample_N, previous_N):
    """The load cell's sample [N] through the fault, if any."""
    if f.load_cell_mode == 0:
        return sample_N
    if f.load_cell_mode == SENSOR_BIAS:
        return sample_N + f.load_cell_size_N
    if f.load_cell_mode == SENSOR_GAIN:
        return sample_N * f.load_cell_gain
    return previous_N  # stuck


@kernel
def motor_mode(f):
    """How the motor is driven now: MOTOR_DRIVEN, or open or shorted (a fault or the passivation)."""
    if f.fault_motor_mode != MOTOR_DRIVEN:
        return f.fault_motor_mode
    if f.passivated:
        return f.passivation_mode
    return MOTOR_DRIVEN
