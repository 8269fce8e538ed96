"""PMSM electrical dynamics in the d,q rotor frame with I_d = 0 control (Eq. 2-3).

    L_q * dI_q/dt = V_q - R * I_q - k_t * omega          (Eq. 2, q axis)
    T            = 3/2 * k_t * I_q,   k_t = P * psi_PM   (Eq. 3)

Inputs: q-axis voltage V_q [V] (held over a physics step, as the inverter's PWM holds it),
rotor speed omega [rad/s] (held over the step). State: I_q [A]. Output: electromagnetic torque
[N*m], the exact mean over the step. The step is the exact solution of the linear ODE for held
inputs, so it is stable and accurate for any step (the electrical time constant L/R = 3.75 ms
of the default motor is 37 physics steps).
"""

from __future__ import annotations

import math


class PmsmElectrical:
    """q-axis current of one PMSM, stepped exactly over a fixed step ``step_s``.

    Parameters: resistance_ohm (R), inductance_q_H (L_q), torque_constant_V_s_per_rad (k_t),
    step_s. Attributes after :meth:`step`: ``current_q_A`` (end of step), ``mean_current_q_A``
    (mean over the step), ``mean_current_sq_A2`` (mean of I_q^2 over the step, for the copper loss).
    """

    __slots__ = ("resistance_ohm", "inductance_q_H", "torque_constant_V_s_per_rad", "step_s",
                 "_decay", "_mean_factor", "_sq_factor", "current_q_A", "mean_current_q_A",
                 "mean_current_sq_A2", "torque_per_amp")

    def __init__(self, resistance_ohm: float, inductance_q_H: float, torque_constant_V_s_per_rad: float,
                 step_s: float):
        self.resistance_ohm = resistance_ohm
        self.inductance_q_H = inductance_q_H
        self.torque_constant_V_s_per_rad = torque_constant_V_s_per_rad
        self.step_s = step_s
        tau = inductance_q_H / resistance_ohm
        self._decay = math.exp(-step_s / tau)
        # mean of exp(-t/tau) over [0, step] and of exp(-2t/tau), for the exact means
        self._mean_factor = tau / step_s * (1.0 - self._decay)
        self._sq_factor = tau / (2.0 * step_s) * (1.0 - self._decay**2)
        self.torque_per_amp = 1.5 * torque_constant_V_s_per_rad
        self.current_q_A = 0.0
        self.mean_current_q_A = 0.0
        self.mean_current_sq_A2 = 0.0

    def step(self, voltage_q_V: float, speed_rad_s: float) -> float:
        """Advance one step; returns the mean torque [N*m] over it."""
        steady = (voltage_q_V - self.torque_constant_V_s_per_rad * speed_rad_s) / self.resistance_ohm
        c = self.current_q_A - steady
        mean = steady + c * self._mean_factor
        self.mean_current_q_A = mean
        self.mean_current_sq_A2 = steady * steady + 2.0 * steady * c * self._mean_factor + c * c * self._sq_factor
        self.current_q_A = steady + c * self._decay
        return self.torque_per_amp * mean
