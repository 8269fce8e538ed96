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

import numpy as np

from .jit import kernel


# state of one PMSM (a row of a float array, so the compiled rig loop carries it)
CURRENT_Q, MEAN_CURRENT_Q, MEAN_CURRENT_SQ = range(3)
N_STATE = 3
# parameters: R, k_t, exp(-step/tau), the two exact-mean factors, 3/2 k_t
RESISTANCE, TORQUE_CONSTANT, DECAY, MEAN_FACTOR, SQ_FACTOR, TORQUE_PER_AMP = range(6)


def pmsm_parameters(resistance_ohm: float, inductance_q_H: float, torque_constant_V_s_per_rad: float,
                    step_s: float) -> np.ndarray:
    """The parameter row :func:`pmsm_step` reads (index names above)."""
    tau = inductance_q_H / resistance_ohm
    decay = math.exp(-step_s / tau)
    # mean of exp(-t/tau) over [0, step] and of exp(-2t/tau), for the exact means
    return np.array([resistance_ohm, torque_constant_V_s_per_rad, decay, tau / step_s * (1.0 - decay),
                     tau / (2.0 * step_s) * (1.0 - decay ** 2), 1.5 * torque_constant_V_s_per_rad])


@kernel
def pmsm_step(st, p, voltage_q_V, speed_rad_s):
    """Advance one step with V_q and omega held; returns the mean torque [N*m] over it."""
    steady = (voltage_q_V - p[TORQUE_CONSTANT] * speed_rad_s) / p[RESISTANCE]
    c = st[CURRENT_Q] - steady
    mean = steady + c * p[MEAN_FACTOR]
    st[MEAN_CURRENT_Q] = mean
    st[MEAN_CURRENT_SQ] = steady * steady + 2.0 * steady * c * p[MEAN_FACTOR] + c * c * p[SQ_FACTOR]
    st[CURRENT_Q] = steady + c * p[DECAY]
    return p[TORQUE_PER_AMP] * mean


class PmsmElectrical:
    """q-axis current of one PMSM, stepped exactly over a fixed step ``step_s``.

    Parameters: resistance_ohm (R), inductance_q_H (L_q), torque_constant_V_s_per_rad (k_t),
    step_s. Attributes after :meth:`step`: ``current_q_A`` (end of step), ``mean_current_q_A``
    (mean over the step), ``mean_current_sq_A2`` (mean of I_q^2 over the step, for the copper loss).
    A Python face on :func:`pmsm_step`, which the compiled rig loop calls on ``state`` and ``params``.
    """

    def __init__(self, resistance_ohm: float, inductance_q_H: float, torque_constant_V_s_per_rad: float,
                 step_s: float):
        self.params = pmsm_parameters(resistance_ohm, inductance_q_H, torque_constant_V_s_per_rad, step_s)
        self.state = np.zeros(N_STATE)

    def step(self, voltage_q_V: float, speed_rad_s: float) -> float:
        """Advance one step; returns the mean torque [N*m] over it."""
        return pmsm_step(self.state, self.params, voltage_q_V, speed_rad_s)

    current_q_A = property(lambda self: float(self.state[CURRENT_Q]))
    mean_current_q_A = property(lambda self: float(self.state[MEAN_CURRENT_Q]))
    mean_current_sq_A2 = property(lambda self: float(self.state[MEAN_CURRENT_SQ]))
