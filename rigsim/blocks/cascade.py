"""Cascade position control of one EMA (Eq. 5): P position -> PI speed -> PI current.

    e_s   = K_PP * (x*_rod - x_rod) - omega            speed error [rad/s]
    I*_q  = K_PS * e_s + K_IS * int(e_s)               current demand [A]
    e_c   = I*_q - I_q                                 current error [A]
    V_q   = K_PC * e_c + K_IC * int(e_c)               voltage [V]

The paper leaves the gains out of scope; here they follow from the parameter set, so that a changed
motor gets consistent gains (:func:`design_gains`):

- current loop, pole-zero cancellation: the PI zero K_IC/K_PC cancels the electrical pole R/L, the
  loop becomes an integrator K_PC/(L*s) crossing at omega_c: K_PC = L*omega_c, K_IC = R*omega_c;
- speed loop on the torque-to-speed integrator 1.5*k_t/(J_eq*s), with J_eq the rotor plus the rod
  and half the surface inertia reflected through the drivetrain: K_PS = omega_s*J_eq/(1.5*k_t),
  its PI zero a factor ``speed_integral_ratio`` below the crossover (about 76 deg phase margin
  for ratio 4 with an ideal current loop);
- position loop P: closed-loop bandwidth omega_p with the speed loop ideal: K_PP = omega_p / r,
  r the rod travel per motor radian.

The ECU's computation delay (``cascade.computation_delay_samples``, 0 or 1, default 0): a digital drive samples
the currents at tick k, computes, and updates the PWM at tick k+1, so the voltage lags its computation by
one ECU period (100 µs at 10 kHz: 36 deg of phase at the 1 kHz current crossover). The gains are designed
for the ideal loop (hence the default 0), as the paper's tuning is; with the delay a 10 A current step overshoots to 14.76 A
instead of 10.004 A (a test against the loop's z-domain step response, python-control).

Limits a real EMA has, applied here: speed demand |omega*| <= rod speed limit / r, current
demand |I*| <= I_max, voltage |V_q| <= V_dc/sqrt(3). Both integrators use conditional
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
    "d_axis": "1: a d-axis PI holds I_d = 0 and the voltage limit is the circle |v_dq|; 0: |V_q| alone",
}, integers=("computation_delay", "d_axis"))
CASCADE_STATE = Record("cascade state", {
    "speed_demand_rad_s": "omega*, from the position loop", "current_demand_A": "I*_q, from the speed loop",
    "voltage_q_V": "V_q applied to the motor, held until the next ECU tick",
    "voltage_next_V": "V_q computed at this ECU tick, applied from the next (with the computation delay)",
    "speed_integral_rad": "int(e_s)", "current_integral_A_s": "int(e_c)",
    "voltage_d_V": "v_d applied to the motor", "voltage_d_next_V": "v_d computed at this ECU tick",
    "current_d_integral_A_s": "int(0 - I_d): the d-axis PI's integral",
})


def cascade_parameters(*, gains: CascadeGains, ecu_period_s: float, speed_max_rad_s: float, current_max_A: float,
                       voltage_max_V: float, computation_delay_samples: int = 0, d_axis: bool = False) -> dict:
    """The fields of :data:`CASCADE_PARAMETERS`."""
    return dict(computation_delay=int(computation_delay_samples), d_axis=int(d_axis),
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
    i_ref, st.speed_integral_rad = clamped_pi_step(st.speed_integral_rad, p.speed_p_A_s_per_rad, p.speed_i_A_per_rad,
                                                   st.speed_demand_rad_s - speed_meas_rad_s, p.ecu_period_s,
                                                   p.current_max_A)
    st.current_demand_A = i_ref
    current_tick(st, p, i_ref, current_meas_A, current_d_meas_A)


@kernel
def current_tick(st, p, current_demand_A, current_meas_A, current_d_meas_A=0.0):
    """PI current loops (ECU rate): v_q from the q-current error and, with the d axis, v_d from
    I_d* = 0 − I_d, the d axis first within the voltage circle |v_dq| <= V_max and the q axis within
    what it leaves (sqrt(V_max² − v_d²)), each PI clamping at its own limit. With the computation delay
    the voltages computed now are applied from the next tick and those of the last tick from now."""
    vq_max = p.voltage_max_V
    vd = 0.0
    if p.d_axis:
        vd, st.current_d_integral_A_s = clamped_pi_step(st.current_d_integral_A_s, p.current_p_V_per_A,
                                                        p.current_i_V_per_A_s, -current_d_meas_A, p.ecu_period_s,
                                                        p.voltage_max_V)
        vq_max = math.sqrt(max(p.voltage_max_V * p.voltage_max_V - vd * vd, 0.0))
    v, st.current_integral_A_s = clamped_pi_step(st.current_integral_A_s, p.current_p_V_per_A, p.current_i_V_per_A_s,
                                                 current_demand_A - current_meas_A, p.ecu_period_s, vq_max)
    if p.computation_delay:
        st.voltage_q_V, st.voltage_d_V = st.voltage_next_V, st.voltage_d_next_V
        st.voltage_next_V, st.voltage_d_next_V = v, vd
    else:
        st.voltage_q_V = st.voltage_next_V = v
        st.voltage_d_V = st.voltage_d_next_V = vd
