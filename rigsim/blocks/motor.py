"""PMSM electrical dynamics in the d,q rotor frame (Eq. 2-3), with the d axis or with I_d = 0 as in the paper.

With the d axis (``d_axis`` on, the default), a surface-magnet machine (L_d = L_q = L) in rotor
coordinates, the current as one complex number i = i_d + j·i_q, electrical speed ω_e = P·ω:

    L·di/dt = v − R·i − j·ω_e·L·i − j·ω_e·ψ_PM        (i_d: L di_d/dt = v_d − R i_d + ω_e L i_q;
                                                       i_q: L di_q/dt = v_q − R i_q − ω_e L i_d − ω_e ψ_PM)
    T = 3/2·P·ψ_PM·i_q = 3/2·k_t·i_q                  (Eq. 3; no reluctance torque with L_d = L_q)

the same equations as the open-source drive simulator motulator's ``SynchronousMachine`` (a test
integrates its right-hand side against this). The cross-coupling ω_e·L·i_q is what the d-axis current
loop has to hold off (its PI in :mod:`rigsim.blocks.cascade`, reference I_d* = 0); at 503 rad/s and 30 A it
is 90 V, and |v_dq| reaches 144 V of the 156 V the inverter has. Without the d axis (``d_axis`` off)
only Eq. 2's q axis, L_q·dI_q/dt = V_q − R·I_q − k_t·ω, the paper's model.

Inputs: v_d, v_q [V] (held over a physics step, as the inverter's PWM holds them), rotor speed ω
[rad/s] (held over the step). State: i_d, i_q [A]. Output: electromagnetic torque [N*m], the exact
mean over the step. For held inputs the step is the exact solution of the linear ODE (a complex
exponential: decay R/L, rotation ω_e), stable for any step (the electrical time constant L/R = 3.75
ms of the default motor is 37 physics steps).

The speed is not constant over a step: MuJoCo integrates the torque after this. Holding the speed
at the step's start lags the back-EMF coupling by half a step (first order: the free rotor's speed
response 1.14 % off the exact coupled solution at the 100 µs step, 0.11 % at 10 µs). The loop holds
it at the step's mid-point instead, extrapolated from the last two speeds (:func:`back_emf_speed`):
second order, 0.020 % at 100 µs and 0.0002 % at 10 µs (``tests/test_powertrain.py``).
"""

from __future__ import annotations

import math

from rigsim.base.jit import kernel
from rigsim.base.records import Record


PMSM_PARAMETERS = Record("pmsm parameters", {
    "d_axis": "1: the d axis and its cross-coupling (L_d = L_q); 0: Eq. 2's q axis alone",
    "resistance_ohm": "R, stator winding resistance",
    "inductance_H": "L = L_d = L_q",
    "pole_pairs": "P: electrical over mechanical speed",
    "flux_Wb": "ψ_PM",
    "step_s": "the physics step",
    "torque_constant_V_s_per_rad": "k_t = P * psi_PM (Eq. 3)",
    "decay": "exp(-step/tau), tau = L_q/R: the current's decay over one step",
    "mean_factor": "mean of exp(-t/tau) over a step (exact mean current)",
    "sq_factor": "mean of exp(-2t/tau) over a step (exact mean of I_q^2)",
    "torque_per_amp_N_m_per_A": "3/2 k_t",
    "saturation_knee_A": "|i| above which the iron saturates (k_t and L fall linearly)",
    "saturation_span_A": "from the knee to the current limit",
    "flux_drop_at_max": "fraction of ψ_PM (k_t, back-EMF) lost at the current limit",
    "inductance_drop_at_max": "fraction of L lost at the current limit",
    "dead_time_voltage_V": "ΔV = V_dc·t_dead·f_PWM: the inverter's dead-time voltage error per phase (0: none)",
    "cogging_torque_N_m": "amplitude of the cogging torque (0: none)",
    "cogging_periods": "cogging periods per mechanical revolution (lcm of slots and poles)",
    "cogging_phase_rad": "phase of the cogging pattern at rotor angle 0 (where this unit was assembled)",
}, integers=("d_axis",))
PMSM_STATE = Record("pmsm state", {
    "current_q_A": "I_q at the end of the step",
    "current_d_A": "I_d at the end of the step",
    "mean_current_q_A": "mean of I_q over the step",
    "mean_current_d_A": "mean of I_d over the step",
    "mean_current_sq_A2": "mean of I_d^2 + I_q^2 over the step (copper loss 3/2 R times it)",
})


def pmsm_parameters(*, resistance_ohm: float, inductance_q_H: float, torque_constant_V_s_per_rad: float,
                    step_s: float, pole_pairs: int = 4, d_axis: bool = False, cogging_torque_N_m: float = 0.0,
                    cogging_periods: int = 24, cogging_phase_rad: float = 0.0, dead_time_voltage_V: float = 0.0,
                    saturation_knee_A: float = 1e9, saturation_span_A: float = 1.0, flux_drop_at_max: float = 0.0,
                    inductance_drop_at_max: float = 0.0) -> dict:
    """The fields of :data:`PMSM_PARAMETERS` for one motor and a physics step."""
    tau = inductance_q_H / resistance_ohm
    decay = math.exp(-step_s / tau)
    return dict(d_axis=int(d_axis), inductance_H=inductance_q_H, pole_pairs=float(pole_pairs),
                cogging_torque_N_m=cogging_torque_N_m, cogging_periods=float(cogging_periods),
                cogging_phase_rad=cogging_phase_rad, dead_time_voltage_V=dead_time_voltage_V,
                saturation_knee_A=saturation_knee_A, saturation_span_A=saturation_span_A,
                flux_drop_at_max=flux_drop_at_max, inductance_drop_at_max=inductance_drop_at_max,
                flux_Wb=torque_constant_V_s_per_rad / pole_pairs, step_s=step_s,
                resistance_ohm=resistance_ohm, torque_constant_V_s_per_rad=torque_constant_V_s_per_rad, decay=decay,
                mean_factor=tau / step_s * (1.0 - decay), sq_factor=tau / (2.0 * step_s) * (1.0 - decay ** 2),
                torque_per_amp_N_m_per_A=1.5 * torque_constant_V_s_per_rad)


@kernel
def back_emf_speed(speed_rad_s, previous_speed_rad_s):
    """The speed to hold over a physics step [rad/s]: its mid-point, linearly extrapolated from the
    speeds at the start of this step and of the previous one (see the module docstring)."""
    return speed_rad_s + 0.5 * (speed_rad_s - previous_speed_rad_s)


@kernel
def saturation_over(p, current_abs_A):
    """How far |i| is beyond the saturation knee, over the span to the current limit (0 below the knee):
    L and ψ_PM fall by their drop at the limit times this."""
    over = (current_abs_A - p.saturation_knee_A) / p.saturation_span_A
    return over if over > 0.0 else 0.0


@kernel
def pmsm_step(st, p, voltage_d_V, voltage_q_V, speed_rad_s):
    """Advance one step with v_d, v_q and omega held; returns the mean torque [N*m] over it.
    ``st``, ``p``: one row of :data:`PMSM_STATE`, :data:`PMSM_PARAMETERS`."""
    if p.d_axis:
        # i' = b - a i (complex, i = i_d + j i_q), a = R/L + j w_e, b = (v - j w_e psi)/L:
        # i(t) = i_ss + (i0 - i_ss) exp(-a t). Written out in real arithmetic: the compiled loop and its
        # plain-Python execution then round alike (complex division and exp differ between them)
        we = p.pole_pairs * speed_rad_s
        # saturation: L and ψ_PM at the step's start current (linear drop beyond the knee; 1 below it)
        over = saturation_over(p, math.sqrt(st.current_d_A ** 2 + st.current_q_A ** 2))
        ind = p.inductance_H * (1.0 - p.inductance_drop_at_max * over)
        flux_factor = 1.0 - p.flux_drop_at_max * over
        ar, ai = p.resistance_ohm / ind, we  # a
        br, bi = voltage_d_V / ind, (voltage_q_V - we * p.flux_Wb * flux_factor) / ind  # b
        a2 = ar * ar + ai * ai
        sr, si = (br * ar + bi * ai) / a2, (bi * ar - br * ai) / a2  # i_ss = b / a
        cr, ci = st.current_d_A - sr, st.current_q_A - si  # i0 - i_ss
        h = p.step_s
        decay = math.exp(-ar * h)
        er, ei = decay * math.cos(ai * h), -decay * math.sin(ai * h)  # exp(-a h)
        # m1 = (1 - exp(-a h)) / (a h): the mean of exp(-a t) over the step
        nr, ni = 1.0 - er, -ei
        m1r, m1i = (nr * ar + ni * ai) / (a2 * h), (ni * ar - nr * ai) / (a2 * h)
        m2 = (1.0 - decay * decay) / (2.0 * ar * h)  # the mean of |exp(-a t)|^2
        cmr, cmi = cr * m1r - ci * m1i, cr * m1i + ci * m1r  # (i0 - i_ss) m1
        st.mean_current_d_A = sr + cmr
        mean = si + cmi
        st.mean_current_sq_A2 = sr * sr + si * si + 2.0 * (sr * cmr + si * cmi) + (cr * cr + ci * ci) * m2
        st.current_d_A, st.current_q_A = sr + cr * er - ci * ei, si + cr * ei + ci * er
        st.mean_current_q_A = mean
        mean *= flux_factor  # the torque: 3/2·P·ψ(|i|)·i_q
    else:
        steady = (voltage_q_V - p.torque_constant_V_s_per_rad * speed_rad_s) / p.resistance_ohm
        c = st.current_q_A - steady
        mean = steady + c * p.mean_factor
        st.mean_current_sq_A2 = steady * steady + 2.0 * steady * c * p.mean_factor + c * c * p.sq_factor
        st.current_q_A = steady + c * p.decay
        st.mean_current_q_A = mean
    return p.torque_per_amp_N_m_per_A * mean


def current_for_torque_A(p, torque_N_m: float) -> float:
    """The q current that makes ``torque_N_m`` at rest (I_d = 0), with the saturated k_t where it applies:
    a fixed point of I = T / (3/2·k_t·(1 − drop·over(I))), a contraction for drops below 0.5."""
    i = torque_N_m / p.torque_per_amp_N_m_per_A
    if not p.d_axis or p.flux_drop_at_max == 0.0:
        return i
    for _ in range(60):
        i = torque_N_m / (p.torque_per_amp_N_m_per_A * (1.0 - p.flux_drop_at_max * saturation_over(p, abs(i))))
    return i


@kernel
def dead_time_error_dq_V(p, current_d_A, current_q_A, rotor_angle_rad):
    """(Δv_d, Δv_q) [V]: the inverter's dead time as an averaged voltage error. Each phase loses
    ΔV = V_dc·t_dead·f_PWM against its current, Δv_k = −ΔV·sign(i_k), the phase currents from i_dq at the
    electrical angle θ_e = P·φ; back to d,q by the amplitude-invariant Park transform. A six-step
    pattern with |Δv_dq| = 4/3·ΔV that flips where a phase current crosses zero."""
    th = p.pole_pairs * rotor_angle_rad
    ed, eq = 0.0, 0.0
    for k in range(3):
        ang = th - k * (2.0 * math.pi / 3.0)
        ca, sa = math.cos(ang), math.sin(ang)
        i_k = current_d_A * ca - current_q_A * sa  # Re(i_dq e^{j(θ - 2πk/3)})
        s = 1.0 if i_k > 0.0 else (-1.0 if i_k < 0.0 else 0.0)
        ed += -p.dead_time_voltage_V * s * ca
        eq += -p.dead_time_voltage_V * s * -sa
    return (2.0 / 3.0) * ed, (2.0 / 3.0) * eq


@kernel
def cogging_torque_N_m(p, rotor_angle_rad):
    """The cogging torque [N*m] at a rotor angle: A·sin(N·φ + phase), the magnets' pull on the stator
    teeth, periodic N times a revolution (N = lcm(slots, 2P): 24 for 12 slots and 8 poles); a
    position-dependent ripple on the shaft, with or without current."""
    return p.cogging_torque_N_m * math.sin(p.cogging_periods * rotor_angle_rad + p.cogging_phase_rad)


class PmsmElectrical:
    """The d,q currents of one PMSM (the q axis alone without ``d_axis``), stepped exactly over a fixed step ``step_s``.

    Parameters: resistance_ohm (R), inductance_q_H (L_q, and L_d with the d axis), torque_constant_V_s_per_rad
    (k_t), step_s, pole_pairs (P), d_axis. Attributes after :meth:`step`: ``current_q_A`` (end of step), ``mean_current_q_A``
    (mean over the step), ``mean_current_sq_A2`` (mean of I_q^2 over the step, for the copper loss).
    A Python face on :func:`pmsm_step`, which the compiled rig loop calls on the same records.
    """

    def __init__(self, resistance_ohm: float, inductance_q_H: float, torque_constant_V_s_per_rad: float,
                 step_s: float, pole_pairs: int = 4, d_axis: bool = False):
        self.params = PMSM_PARAMETERS.pack(**pmsm_parameters(
            resistance_ohm=resistance_ohm, inductance_q_H=inductance_q_H,
            torque_constant_V_s_per_rad=torque_constant_V_s_per_rad, step_s=step_s, pole_pairs=pole_pairs, d_axis=d_axis))
        self.state = PMSM_STATE.zeros()

    def step(self, voltage_q_V: float, speed_rad_s: float, voltage_d_V: float = 0.0) -> float:
        """Advance one step; returns the mean torque [N*m] over it."""
        return pmsm_step(self.state[0], self.params[0], voltage_d_V, voltage_q_V, speed_rad_s)

    current_q_A = property(lambda self: float(self.state[0]["current_q_A"]))
    current_d_A = property(lambda self: float(self.state[0]["current_d_A"]))
    mean_current_q_A = property(lambda self: float(self.state[0]["mean_current_q_A"]))
    mean_current_sq_A2 = property(lambda self: float(self.state[0]["mean_current_sq_A2"]))
