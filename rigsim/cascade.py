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

Limits a real EMA has, applied here: speed demand |omega*| <= rod speed limit / r, current
demand |I*| <= I_max, voltage |V_q| <= V_dc/sqrt(3). Both integrators use conditional
integration (clamping anti-windup): an integrator holds while its output is saturated and its
error would drive it further into the limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .jit import kernel
from .params import RigParameters
from .pi import clamped_pi_step, clip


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
        return CascadeGains(*(factor * v for v in (self.current_p_V_per_A, self.current_i_V_per_A_s,
                                                   self.speed_p_A_s_per_rad, self.speed_i_A_per_rad,
                                                   self.position_p_rad_per_m_s)))


def reflected_inertia_kg_m2(rig: RigParameters) -> float:
    """J_eq at the motor: rotor + rod mass and half the surface inertia through r and l."""
    r = rig.ema.drivetrain.ratio_m_per_rad
    l = rig.surface.lever_arm_m
    return (rig.ema.motor.rotor_inertia_kg_m2
            + (rig.ema.rod_mass_kg + rig.surface.inertia_kg_m2 / (2.0 * l * l)) * r * r)


def design_gains(rig: RigParameters) -> CascadeGains:
    """The cascade gains for the nominal EMA of ``rig`` (see the module docstring)."""
    m, c = rig.ema.motor, rig.cascade
    w_c = 2.0 * math.pi * c.current_bandwidth_Hz
    w_s = 2.0 * math.pi * c.speed_bandwidth_Hz
    w_p = 2.0 * math.pi * c.position_bandwidth_Hz
    k_ps = w_s * reflected_inertia_kg_m2(rig) / m.torque_per_amp_N_m_per_A
    return CascadeGains(
        current_p_V_per_A=m.inductance_q_H * w_c,
        current_i_V_per_A_s=m.resistance_ohm * w_c,
        speed_p_A_s_per_rad=k_ps,
        speed_i_A_per_rad=k_ps * w_s / c.speed_integral_ratio,
        position_p_rad_per_m_s=w_p / rig.ema.drivetrain.ratio_m_per_rad,
    )


# state of one EMA's cascade (a row of a float array, so the compiled rig loop carries it)
SPEED_DEMAND, CURRENT_DEMAND, VOLTAGE, SPEED_INTEGRAL, CURRENT_INTEGRAL = range(5)
N_STATE = 5
# parameters of one EMA's cascade
K_PC, K_IC, K_PS, K_IS, K_PP, ECU_PERIOD, SPEED_MAX, CURRENT_MAX, VOLTAGE_MAX = range(9)


def cascade_parameters(gains: CascadeGains, ecu_period_s: float, speed_max_rad_s: float, current_max_A: float,
                       voltage_max_V: float) -> np.ndarray:
    """The parameter row the kernels read (index names above)."""
    return np.array([gains.current_p_V_per_A, gains.current_i_V_per_A_s, gains.speed_p_A_s_per_rad,
                     gains.speed_i_A_per_rad, gains.position_p_rad_per_m_s, ecu_period_s, speed_max_rad_s,
                     current_max_A, voltage_max_V])


@kernel
def position_tick(st, p, position_ref_m, position_meas_m):
    """P position loop (rig rate): the speed demand, limited to the rod speed limit."""
    st[SPEED_DEMAND] = clip(p[K_PP] * (position_ref_m - position_meas_m), p[SPEED_MAX])


@kernel
def ecu_tick(st, p, speed_meas_rad_s, current_meas_A):
    """PI speed then PI current loop (ECU rate): the q-axis voltage, held until the next tick."""
    i_ref = clamped_pi_step(st, SPEED_INTEGRAL, p[K_PS], p[K_IS], st[SPEED_DEMAND] - speed_meas_rad_s,
                            p[ECU_PERIOD], p[CURRENT_MAX])
    st[CURRENT_DEMAND] = i_ref
    st[VOLTAGE] = clamped_pi_step(st, CURRENT_INTEGRAL, p[K_PC], p[K_IC], i_ref - current_meas_A,
                                  p[ECU_PERIOD], p[VOLTAGE_MAX])


class CascadeController:
    """Discrete cascade of one EMA. Position loop at the rig rate, speed and current at the ECU rate.

    Inputs: position reference and LVDT reading [m] (:meth:`position_tick`), measured speed
    [rad/s] and current [A] (:meth:`ecu_tick`). Output: ``voltage_q_V``, held until the next
    ECU tick. State: the two integrators, exposed for logging. A Python face on the kernels above,
    which the compiled rig loop calls directly on ``state`` and ``params``.
    """

    def __init__(self, gains: CascadeGains, ecu_period_s: float, speed_max_rad_s: float,
                 current_max_A: float, voltage_max_V: float):
        self.params = cascade_parameters(gains, ecu_period_s, speed_max_rad_s, current_max_A, voltage_max_V)
        self.state = np.zeros(N_STATE)

    def position_tick(self, position_ref_m: float, position_meas_m: float) -> None:
        position_tick(self.state, self.params, position_ref_m, position_meas_m)

    def ecu_tick(self, speed_meas_rad_s: float, current_meas_A: float) -> None:
        ecu_tick(self.state, self.params, speed_meas_rad_s, current_meas_A)

    speed_demand_rad_s = property(lambda self: float(self.state[SPEED_DEMAND]))
    current_demand_A = property(lambda self: float(self.state[CURRENT_DEMAND]))
    voltage_q_V = property(lambda self: float(self.state[VOLTAGE]))
    speed_integral = property(lambda self: float(self.state[SPEED_INTEGRAL]))  # int(e_s) [rad]
    current_integral = property(lambda self: float(self.state[CURRENT_INTEGRAL]))  # int(e_c) [A*s]
