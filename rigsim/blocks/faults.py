"""Faults of an EMA while the rig runs (:mod:`rigsim.model.faults` describes each): their activation and their laws.

Each scenario fault is a row of :data:`FAULT_EVENTS`; at the first rig tick at or after its onset (and
at which its trigger, if any, holds) :func:`activate_faults` switches it on in its EMA's row of :data:`EMA_FAULT_STATE`, which the blocks read:

- the LVDT (:func:`lvdt_with_fault_m`) and the load cell (:func:`load_cell_with_fault_N`), every rig
  tick: bias, drift, gain, zero, a noise burst (a standard normal sample per tick, drawn before the run
  from the seed), or stuck (the previous tick's value kept); for its duration and, intermittent, in
  the on part of each period (:func:`sensor_fault_on`);
- the motor (``motor_mode``): driven by its ECU (0), windings open (1: no current, no torque) or
  short-circuited (2: v_d = v_q = 0, the PMSM's own back-EMF current brakes it, Eq. 2–3 with zero
  voltage), from an ECU loss or from the rig computer's passivation (:mod:`rigsim.blocks.monitors`);
- the motor's own parameters (``motor_faulted``): from a motor fault's onset the loop steps the PMSM with
  the EMA's faulty parameter row (flux, resistance, inductance scaled; built before the run);
- the ball screw (``jammed``): the rig loop holds the motor shaft with a dry-friction level of
  :data:`JAM_TORQUE_N_M`, far beyond any torque the motor (its stall torque) or the load puts on it;
- the resolver (``resolver_lost``): its angle frozen at the onset's (:func:`resolver_angle_rad`) and its
  speed 0, for the ECU and the rig computer; the ECU's voltages act on the rotor rotated by the frame
  error Δ = P·(φ − φ_0), and it reads the currents rotated back (sequenced in :mod:`rigsim.engine.core`);
- the surface link (``disconnected``): the loop sets its stiffness and damping to zero; (``wear_*``) its
  dead band widens every rig tick by the clearance the wear has added (:func:`worn_clearance_m`), in
  MuJoCo's tendon and in the loop's link law alike.

A fault-free row is all zeros and every law returns its input unchanged: a run without faults runs the
blocks' arithmetic exactly as without this module.
"""

from __future__ import annotations

from rigsim.base.jit import kernel
from rigsim.base.records import Record

# codes of FAULT_EVENTS.kind and of the modes (0: none)
KIND_JAM, KIND_DISCONNECT, KIND_ECU_LOSS, KIND_LVDT, KIND_LOAD_CELL, KIND_MOTOR, KIND_WEAR, KIND_RESOLVER = range(1, 9)
KIND_CODES = {"jam": KIND_JAM, "disconnect": KIND_DISCONNECT, "ecu_loss": KIND_ECU_LOSS, "lvdt": KIND_LVDT,
              "load_cell": KIND_LOAD_CELL, "motor": KIND_MOTOR, "wear": KIND_WEAR, "resolver": KIND_RESOLVER}
MOTOR_DRIVEN, MOTOR_OPEN, MOTOR_SHORT = range(3)
SENSOR_BIAS, SENSOR_DRIFT, SENSOR_STUCK, SENSOR_GAIN, SENSOR_NOISE, SENSOR_ZERO = range(1, 7)
SENSOR_MODES = {"bias": SENSOR_BIAS, "drift": SENSOR_DRIFT, "stuck": SENSOR_STUCK, "gain": SENSOR_GAIN,
                "noise": SENSOR_NOISE, "zero": SENSOR_ZERO}
TRIGGER_TIME, TRIGGER_DEFLECTION, TRIGGER_HINGE_MOMENT = range(3)  # FAULT_EVENTS.trigger
WINDINGS = {"open": MOTOR_OPEN, "short": MOTOR_SHORT}
# a seized screw's hold [N*m]: a thousand times what the motor (its stall torque, 9 N*m on the default
# rig) or the load through the screw (45 kN at r = 2e-4 m/rad, 9 N*m) can put on the shaft
JAM_TORQUE_N_M = 1.0e4

FAULT_EVENTS = Record("fault events", {
    "kind": "KIND_* code", "ema": "the faulty EMA (0-based)", "onset_s": "onset [s]",
    "mode": "SENSOR_* code (sensor faults) or MOTOR_* code (ECU loss)", "size": "bias or drift limit [m or N]",
    "rate": "drift rate [m/s]", "gain": "load-cell gain", "fired": "1: applied", "fired_s": "when applied [s]",
    "trigger": "TRIGGER_*: what else the onset waits for", "trigger_level": "the deflection [rad] or moment [N*m]",
    "duration_s": "a sensor fault's length (0: to the end)", "period_s": "intermittent: its period (0: always on)",
    "on_s": "intermittent: on for this of each period", "noise_row": "its row of the fault noise (-1: none)",
}, integers=("kind", "ema", "mode", "fired", "trigger", "noise_row"))
EMA_FAULT_STATE = Record("EMA fault state", {
    "active": "number of faults applied to this EMA", "jammed": "1: the ball screw is seized",
    "disconnected": "1: the surface link is broken", "link_cut": "1: the loop has cut the link",
    "motor_faulted": "1: the PMSM runs on its faulty parameters",
    "fault_motor_mode": "MOTOR_* from a fault (ECU loss)", "passivated": "1: passivated by the rig computer",
    "passivated_s": "when it was passivated [s]", "passivation_order": "1 for the first EMA passivated, 2 ...",
    "reconfigured": "its passivation switched the others to their set's coordinates: 1 with the compensation on, "
                    "2 with it stopped (0: not switched)",
    "passivation_mode": "MOTOR_* of the passivation", "lvdt_mode": "SENSOR_* of the LVDT",
    "lvdt_size_m": "bias, or the drift's limit (0: none)", "lvdt_rate_m_per_s": "drift rate",
    "lvdt_onset_s": "its onset", "lvdt_duration_s": "its length (0: to the end)",
    "lvdt_period_s": "intermittent period (0: always on)", "lvdt_on_s": "on in each period",
    "lvdt_noise_row": "a noise burst's row of the fault noise",
    "load_cell_mode": "SENSOR_* of the load cell", "load_cell_size_N": "bias", "load_cell_gain": "gain",
    "load_cell_onset_s": "its onset", "load_cell_duration_s": "its length (0: to the end)",
    "load_cell_period_s": "intermittent period (0: always on)", "load_cell_on_s": "on in each period",
    "wear_rate_m_per_s": "the clearance's growth (0: no wear)", "wear_size_m": "the most it adds",
    "wear_onset_s": "its onset", "wear_low_m": "the link's dead band as built: lower end",
    "wear_high_m": "upper end", "resolver_lost": "1: the resolver's signal is lost",
    "resolver_onset_s": "when", "resolver_angle_rad": "the angle it froze at",
}, integers=("active", "jammed", "disconnected", "link_cut", "motor_faulted", "fault_motor_mode", "passivated",
             "reconfigured", "passivation_order", "passivation_mode",
             "lvdt_mode", "lvdt_noise_row", "load_cell_mode", "resolver_lost"))


@kernel
def reached(value, level):
    """A trigger's condition: ``value`` at or beyond ``level`` on its side of zero."""
    return value >= level if level >= 0.0 else value <= level


@kernel
def activate_faults(events, faults, time_s, deflection_rad, hinge_moment_N_m):
    """Apply every fault whose onset has come (at rig time ``time_s``), and its trigger when it has one
    (the surface deflection, the demanded hinge moment), to its EMA's row of ``faults``."""
    for k in range(events.shape[0]):
        ev = events[k]
        if ev.fired or time_s < ev.onset_s:
            continue
        if ev.trigger == TRIGGER_DEFLECTION and not reached(deflection_rad, ev.trigger_level):
            continue
        if ev.trigger == TRIGGER_HINGE_MOMENT and not reached(hinge_moment_N_m, ev.trigger_level):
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
            f.lvdt_duration_s, f.lvdt_period_s, f.lvdt_on_s = ev.duration_s, ev.period_s, ev.on_s
            f.lvdt_noise_row = ev.noise_row
        elif ev.kind == KIND_RESOLVER:
            f.resolver_lost, f.resolver_onset_s = 1, time_s
        elif ev.kind == KIND_WEAR:
            f.wear_rate_m_per_s, f.wear_size_m, f.wear_onset_s = ev.rate, ev.size, time_s
        elif ev.kind == KIND_LOAD_CELL:
            f.load_cell_mode, f.load_cell_size_N, f.load_cell_gain = ev.mode, ev.size, ev.gain
            f.load_cell_onset_s, f.load_cell_duration_s = time_s, ev.duration_s
            f.load_cell_period_s, f.load_cell_on_s = ev.period_s, ev.on_s


@kernel
def sensor_fault_on(onset_s, duration_s, period_s, on_s, time_s):
    """Whether a sensor fault applied at ``onset_s`` acts at ``time_s``: within its ``duration_s`` (0: to
    the end), and in the on part of its period when intermittent."""
    since = time_s - onset_s
    if duration_s > 0.0 and since >= duration_s - 1e-12:
        return False
    if period_s > 0.0:
        return since % period_s < on_s - 1e-12
    return True


@kernel
def sensor_faults_off(f, time_s):
    """How many of the EMA's applied sensor faults do not act at ``time_s`` (ended, or off in their period)."""
    off = 0
    if f.lvdt_mode != 0 and not sensor_fault_on(f.lvdt_onset_s, f.lvdt_duration_s, f.lvdt_period_s, f.lvdt_on_s,
                                                time_s):
        off += 1
    if f.load_cell_mode != 0 and not sensor_fault_on(f.load_cell_onset_s, f.load_cell_duration_s,
                                                     f.load_cell_period_s, f.load_cell_on_s, time_s):
        off += 1
    return off


@kernel
def lvdt_with_fault_m(f, reading_m, previous_m, time_s, noise):
    """The LVDT reading the rig computer gets [m]: ``reading_m`` through the fault, if any (``noise``: this
    tick's standard normal sample of a noise burst)."""
    if f.lvdt_mode == 0:
        return reading_m
    if not sensor_fault_on(f.lvdt_onset_s, f.lvdt_duration_s, f.lvdt_period_s, f.lvdt_on_s, time_s):
        return reading_m
    if f.lvdt_mode == SENSOR_NOISE:
        return reading_m + f.lvdt_size_m * noise
    if f.lvdt_mode == SENSOR_BIAS:
        return reading_m + f.lvdt_size_m
    if f.lvdt_mode == SENSOR_DRIFT:
        drift = f.lvdt_rate_m_per_s * (time_s - f.lvdt_onset_s)
        if f.lvdt_size_m != 0.0 and abs(drift) > abs(f.lvdt_size_m):
            drift = f.lvdt_size_m
        return reading_m + drift
    return previous_m  # stuck


@kernel
def load_cell_with_fault_N(f, sample_N, previous_N, time_s):
    """The load cell's sample [N] through the fault, if any."""
    if f.load_cell_mode == 0:
        return sample_N
    if not sensor_fault_on(f.load_cell_onset_s, f.load_cell_duration_s, f.load_cell_period_s, f.load_cell_on_s,
                           time_s):
        return sample_N
    if f.load_cell_mode == SENSOR_BIAS:
        return sample_N + f.load_cell_size_N
    if f.load_cell_mode == SENSOR_GAIN:
        return sample_N * f.load_cell_gain
    if f.load_cell_mode == SENSOR_ZERO:
        return 0.0
    return previous_N  # stuck


@kernel
def motor_mode(f):
    """How the motor is driven now: MOTOR_DRIVEN, or open or shorted (a fault or the passivation)."""
    if f.fault_motor_mode != MOTOR_DRIVEN:
        return f.fault_motor_mode
    if f.passivated:
        return f.passivation_mode
    return MOTOR_DRIVEN


@kernel
def worn_clearance_m(f, time_s):
    """The clearance a wear fault has added by ``time_s`` [m]: its rate from its onset, up to its size."""
    return min(f.wear_rate_m_per_s * (time_s - f.wear_onset_s), f.wear_size_m)


@kernel
def resolver_angle_rad(f, motor_angle_rad):
    """The motor angle the resolver reports [rad]: frozen once lost."""
    return f.resolver_angle_rad if f.resolver_lost else motor_angle_rad


@kernel
def resolver_speed_rad_s(f, motor_speed_rad_s):
    """The motor speed the resolver reports [rad/s]: 0 once lost (its angle stays frozen)."""
    return 0.0 if f.resolver_lost else motor_speed_rad_s
