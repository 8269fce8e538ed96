"""Cascade position control of one EMA (Eq. 5): P position -> PI speed -> PI current.

    e_s   = K_PP * (x*_rod - x_rod) - omega            speed error [rad/s]
    I*_q  = K_PS * e_s + K_IS * int(e_s)               current demand [A]
    e_c   = I*_q - I_q                                 current error [A]
    V_q   = K_PC * e_c + K_IC * int(e_c)               voltage [V]

The paper leaves the gains out of scope; here they follow from the parameter set, so that a changed
motor gets consistent gains (:func:`design_gains`):

- current loop, pole-zero cancellation: the PI zero K_IC/K_PC cancels the electrical pole R/L, the
  loop becomes an integrator K_PC/(L*s) crossing at omega_c: K_PC = L*omega_c, K_IC = R*omega_c (the
  delay-free ECU; with the computation delay, on the discrete model, below);
- speed loop on the torque-to-speed integrator 1.5*k_t/(J_eq*s), with J_eq the rotor plus the rod
  and half the surface inertia reflected through the drivetrain: K_PS = omega_s*J_eq/(1.5*k_t),
  its PI zero a factor ``speed_integral_ratio`` below the crossover (about 76 deg phase margin
  for ratio 4 with an ideal current loop);
- position loop P: closed-loop bandwidth omega_p with the speed loop ideal: K_PP = omega_p / r,
  r the rod travel per motor radian.

The ECU's computation delay (``cascade.computation_delay_samples``, 0 or 1, default 1): a digital drive samples
the currents at tick k, computes, and updates the PWM at tick k+1, so the voltage lags its computation by
one ECU period (100 µs at 10 kHz: 36 deg of phase at a 1 kHz current crossover). With it the current loop
is designed on its discrete model (:func:`rigsim.model.tuning.delayed_current_loop_gain`: damping 1/√2, a
10 A step peaking at 10.45 A); the delay-free gains under the delay would peak at 14.76 A (tests against
the loop's z-domain step response, python-control).

Field weakening (``cascade.field_weakening``, off by default: the paper's rig reaches its rated rod speed
below base speed, at 144 V of the 156 V it has): above base speed the back-EMF ω_e·ψ_PM leaves the current
loops no voltage, and a real drive takes flux off the magnet with I_d* < 0 (:func:`field_weakening_step`);
I_q* then takes what the current circle leaves, |I_q*| <= sqrt(I_max² − I_d*²).

Limits a real EMA has, applied here: speed demand |omega*| <= rod speed limit / r, current
demand |I*| <= I_max (the current circle with the field weakening), voltage |V_q| <= V_dc/sqrt(3). Both integrators use conditional
integration (clamping anti-windup): an integrator holds while its output is saturated and its
error would drive it further into the limit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from rigsim.base.jit import kernel
from rigsim.blocks.pi import clamped_pi_step, clip
from rigsim.base.records import Record


@dataclass(frozen=True)
class CascadeGains:
    """Gains of Eq. 5 in SI units."""

    current_p_V_per_A: float  # K_PC
    current_i_V_per_A_s: float  # K_IC
    speed_p_A_s_per_rad: float  # K_PS
    speed_i_A_per_rad: float  # K_IS
    position_p_rad_per_m_s: float  # K_PP: motor speed demand per metre of position error

    def scaled(self, factor: float) -> "CascadeGains":
        """All gains multiplied by ``factor`` (an ECU tuning mismatch between the EMAs)."""
        return CascadeGains(**{k: factor * v for k, v in dataclasses.asdict(self).items()})


CASCADE_PARAMETERS = Record("cascade parameters", {
    "current_p_V_per_A": "K_PC", "current_i_V_per_A_s": "K_IC", "speed_p_A_s_per_rad": "K_PS",
    "speed_i_A_per_rad": "K_IS", "position_p_rad_per_m_s": "K_PP: motor speed demand per metre of position error",
    "ecu_period_s": "period of the speed and current loops",
    "speed_max_rad_s": "|omega*| limit (rod speed limit / r)", "current_max_A": "|I*_q| limit",
    "voltage_max_V": "|V_q| limit (V_dc/sqrt(3))",
    "computation_delay": "1: a voltage computed at an ECU tick is applied from the next one (0: at once)",
    "d_axis": "1: a d-axis PI holds I_d = I_d* and the voltage limit is the circle |v_dq|; 0: |V_q| alone",
    "field_weakening": "1: I_d* from the voltage feedback (:func:`field_weakening_step`); 0: I_d* = 0",
    "field_weakening_gain_A_per_V_s": "k_fw: dI_d*/dt per volt of voltage margin",
    "field_weakening_voltage_V": "k_u·V_max: the voltage demand the field weakening holds |v_dq| to",
    "field_weakening_current_max_A": "the deepest field weakening, |I_d*| <= min(I_max, ψ_PM/L)",
    "field_weakening_pole_pairs": "P of the ECU's machine model (the torque limit at speed)",
    "field_weakening_flux_Wb": "ψ_PM of the ECU's machine model",
    "field_weakening_inductance_H": "L of the ECU's machine model",
}, integers=("computation_delay", "d_axis", "field_weakening"))
CASCADE_STATE = Record("cascade state", {
    "speed_demand_rad_s": "omega*, from the position loop", "current_demand_A": "I*_q, from the speed loop",
    "voltage_q_V": "V_q applied to the motor, held until the next ECU tick",
    "voltage_next_V": "V_q computed at this ECU tick, applied from the next (with the computation delay)",
    "speed_integral_rad": "int(e_s)", "current_integral_A_s": "int(e_c)",
    "voltage_d_V": "v_d applied to the motor", "voltage_d_next_V": "v_d computed at this ECU tick",
    "current_d_integral_A_s": "int(I_d* - I_d): the d-axis PI's integral",
    "current_d_demand_A": "I_d*: 0, or the field weakening's demand for the next ECU tick",
})


def cascade_parameters(*, gains: CascadeGains, ecu_period_s: float, speed_max_rad_s: float, current_max_A: float,
                       voltage_max_V: float, computation_delay_samples: int = 0, d_axis: bool = False,
                       field_weakening_gain_A_per_V_s: float = 0.0, field_weakening_voltage_V: float = 0.0,
                       field_weakening_current_max_A: float = 0.0, pole_pairs: int = 4, flux_Wb: float = 1.0,
                       inductance_H: float = 1.0) -> dict:
    """The fields of :data:`CASCADE_PARAMETERS`; a field-weakening gain above 0 turns the field weakening on."""
    fw = field_weakening_gain_A_per_V_s > 0.0
    if fw and not d_axis:
        raise ValueError("field weakening needs the d axis (d_axis)")
    return dict(computation_delay=int(computation_delay_samples), d_axis=int(d_axis), field_weakening=int(fw),
                field_weakening_gain_A_per_V_s=field_weakening_gain_A_per_V_s,
                field_weakening_voltage_V=field_weakening_voltage_V,
                field_weakening_current_max_A=field_weakening_current_max_A,
                field_weakening_pole_pairs=float(pole_pairs), field_weakening_flux_Wb=flux_Wb,
                field_weakening_inductance_H=inductance_H,
                current_p_V_per_A=gains.current_p_V_per_A, current_i_V_per_A_s=gains.current_i_V_per_A_s,
                speed_p_A_s_per_rad=gains.speed_p_A_s_per_rad, speed_i_A_per_rad=gains.speed_i_A_per_rad,
                position_p_rad_per_m_s=gains.position_p_rad_per_m_s, ecu_period_s=ecu_period_s,
                speed_max_rad_s=speed_max_rad_s, current_max_A=current_max_A, voltage_max_V=voltage_max_V)


@kernel
def position_tick(st, p, position_ref_m, position_meas_m):
    """P position loop (rig rate): the speed demand, limited to the rod speed limit.
    ``st``, ``p``: one row of :data:`CASCADE_STATE`, :data:`CASCADE_PARAMETERS`."""
    st.speed_demand_rad_s = clip(p.position_p_rad_per_m_s * (position_ref_m - position_meas_m), p.speed_max_rad_s)


@kernel
def ecu_tick(st, p, speed_meas_rad_s, current_meas_A, current_d_meas_A):
    """PI speed then PI current loops (ECU rate): the d,q voltages, held until the next tick."""
    i_max = p.current_max_A
    if p.field_weakening:  # the current circle: I_q* takes what I_d* leaves, within the torque the speed allows
        i_max = min(math.sqrt(max(i_max * i_max - st.current_d_demand_A * st.current_d_demand_A, 0.0)),
                    current_q_max_at_speed_A(p, speed_meas_rad_s))
    i_ref, st.speed_integral_rad = clamped_pi_step(st.speed_integral_rad, p.speed_p_A_s_per_rad, p.speed_i_A_per_rad,
                                                   st.speed_demand_rad_s - speed_meas_rad_s, p.ecu_period_s, i_max)
    st.current_demand_A = i_ref
    current_tick(st, p, i_ref, current_meas_A, current_d_meas_A)


@kernel
def current_tick(st, p, current_demand_A, current_meas_A, current_d_meas_A=0.0):
    """PI current loops (ECU rate): v_q from the q-current error and, with the d axis, v_d from
    I_d* − I_d, the d axis first within the voltage circle |v_dq| <= V_max and the q axis within
    what it leaves (sqrt(V_max² − v_d²)), each PI clamping at its own limit. With the field weakening the
    unlimited voltage demand then sets I_d* for the next tick (:func:`field_weakening_step`). With the
    computation delay the voltages computed now are applied from the next tick and those of the last tick
    from now."""
    vq_max = p.voltage_max_V
    vd = vd_free = vq_free = 0.0
    e_q = current_demand_A - current_meas_A
    if p.d_axis:
        e_d = st.current_d_demand_A - current_d_meas_A
        if p.field_weakening:  # the demand before the limit, from the integrals before this step
            vd_free = p.current_p_V_per_A * e_d + p.current_i_V_per_A_s * st.current_d_integral_A_s
            vq_free = p.current_p_V_per_A * e_q + p.current_i_V_per_A_s * st.current_integral_A_s
        vd, st.current_d_integral_A_s = clamped_pi_step(st.current_d_integral_A_s, p.current_p_V_per_A,
                                                        p.current_i_V_per_A_s, e_d, p.ecu_period_s, p.voltage_max_V)
        vq_max = math.sqrt(max(p.voltage_max_V * p.voltage_max_V - vd * vd, 0.0))
    v, st.current_integral_A_s = clamped_pi_step(st.current_integral_A_s, p.current_p_V_per_A, p.current_i_V_per_A_s,
                                                 e_q, p.ecu_period_s, vq_max)
    if p.field_weakening:
        st.current_d_demand_A = field_weakening_step(st.current_d_demand_A, p,
                                                     math.sqrt(vd_free * vd_free + vq_free * vq_free))
    if p.computation_delay:
        st.voltage_q_V, st.voltage_d_V = st.voltage_next_V, st.voltage_d_next_V
        st.voltage_next_V, st.voltage_d_next_V = v, vd
    else:
        st.voltage_q_V = st.voltage_next_V = v
        st.voltage_d_V = st.voltage_d_next_V = vd


@kernel
def field_weakening_step(current_d_demand_A, p, voltage_demand_V):
    """I_d* for the next ECU tick [A]: field weakening by voltage feedback (the law of Bedetti et al. 2020
    with an integral gain, as the drive simulator motulator's ``CurrentReference.update``):

        I_d*  +=  T · k_fw · (k_u·V_max − |v*_dq|),    limited to [−min(I_max, ψ_PM/L), 0]

    ``voltage_demand_V`` is |v*_dq| of the current loops before their voltage limit. Below base speed the
    margin is positive and I_d* stays at 0 (the paper's I_d = 0 control); above it I_d* < 0 takes flux off the
    magnet until the demand sits at k_u·V_max, inside the circle, so the current loops keep their headroom."""
    i_d = current_d_demand_A + p.ecu_period_s * p.field_weakening_gain_A_per_V_s * (
        p.field_weakening_voltage_V - voltage_demand_V)
    if i_d > 0.0:
        return 0.0
    if i_d < -p.field_weakening_current_max_A:
        return -p.field_weakening_current_max_A
    return i_d


@kernel
def current_q_max_at_speed_A(p, speed_rad_s):
    """The largest |I_q| [A] the machine can carry at a speed inside both circles, R neglected (L_d = L_q = L):
    the current circle |i| <= I_max and the voltage circle |ψ_s| = |ψ_PM + L·i| <= k_u·V_max/|ω_e| (centre
    −ψ_PM/L, radius ρ = k_u·V_max/(|ω_e|·L) in the i_d, i_q plane). Where they meet, i_d = (ρ² − I_max² −
    c²)/(2c), c = ψ_PM/L, and |I_q| = sqrt(I_max² − i_d²); I_max itself below base speed (i_d >= 0 there); ρ at
    the voltage circle's top (the MTPV point i_d = −c) where it lies inside the current circle. The speed
    loop's limit, as motulator limits its torque demand by the flux the voltage leaves."""
    w_e = abs(p.field_weakening_pole_pairs * speed_rad_s)
    i_lim = p.current_max_A
    if w_e == 0.0:
        return i_lim
    rho = p.field_weakening_voltage_V / (w_e * p.field_weakening_inductance_H)
    c = p.field_weakening_flux_Wb / p.field_weakening_inductance_H
    if c * c + rho * rho <= i_lim * i_lim:  # the MTPV point inside the current circle
        return rho
    i_d = (rho * rho - i_lim * i_lim - c * c) / (2.0 * c)
    if i_d >= 0.0:
        return i_lim
    return math.sqrt(max(i_lim * i_lim - i_d * i_d, 0.0))
