"""PMSM electrical dynamics in the d,q rotor frame with I_d = 0 control (Eq. 2-3).

    L_q * dI_q/dt = V_q - R * I_q - k_t * omega          (Eq. 2, q axis)
    T            = 3/2 * k_t * I_q,   k_t = P * psi_PM   (Eq. 3)

Inputs: q-axis voltage V_q [V] (held over a physics step, as the inverter's PWM holds it),
rotor speed omega [rad/s] (held over the step). State: I_q [A]. Output: electromagnetic torque
[N*m], the exact mean over the step. For held inputs the step is the exact solution of the linear
ODE, stable for any step (the electrical time constant L/R = 3.75 ms of the default motor is 37
physics steps).

The speed is not constant over a step: MuJoCo integrates the torque after this. Holding the speed
at the step's start lags the back-EMF coupling by half a step (first order: the free rotor's speed
response 1.14 % off the exact coupled solution at the 100 µs step, 0.11 % at 10 µs). The loop holds
it at the step's mid-point instead, extrapolated from the last two speeds (:func:`back_emf_speed`):
second order, 0.020 % at 100 µs and 0.0002 % at 10 µs (``tests/test_powertrain.py``).
"""

from __future__ import annotations

import math

from .jit import kernel
from .records import Record


PMSM_PARAMETERS = Record("pmsm parameters", {
    "resistance_ohm": "R, stator winding resistance",
    "torque_constant_V_s_per_rad": "k_t = P * psi_PM (Eq. 3)",
    "decay": "exp(-step/tau), tau = L_q/R: the current's decay over one step",
    "mean_factor": "mean of exp(-t/tau) over a step (exact mean current)",
    "sq_factor": "mean of exp(-2t/tau) over a step (exact mean of I_q^2)",
    "torque_per_amp_N_m_per_A": "3/2 k_t",
})
PMSM_STATE = Record("pmsm state", {
    "current_q_A": "I_q at the end of the step",
    "mean_current_q_A": "mean of I_q over the step",
    "mean_current_sq_A2": "mean of I_q^2 over the step (copper loss)",
})


def pmsm_parameters(resistance_ohm: float, inductance_q_H: float, torque_constant_V_s_per_rad: float,
                    step_s: float) -> dict:
    """The fields of :data:`PMSM_PARAMETERS` for one motor and a physics step."""
    tau = inductance_q_H / resistance_ohm
    decay = math.exp(-step_s / tau)
    return dict(resistance_ohm=resistance_ohm, torque_constant_V_s_per_rad=torque_constant_V_s_per_rad, decay=decay,
                mean_factor=tau / step_s * (1.0 - decay), sq_factor=tau / (2.0 * step_s) * (1.0 - decay ** 2),
                torque_per_amp_N_m_per_A=1.5 * torque_constant_V_s_per_rad)


@kernel
def back_emf_speed(speed_rad_s, previous_speed_rad_s):
    """The speed to hold over a physics step [rad/s]: its mid-point, linearly extrapolated from the
    speeds at the start of this step and of the previous one (see the module docstring)."""
    return speed_rad_s + 0.5 * (speed_rad_s - previous_speed_rad_s)


@kernel
def pmsm_step(st, p, voltage_q_V, speed_rad_s):
    """Advance one step with V_q and omega held; returns the mean torque [N*m] over it.
    ``st``, ``p``: one row of :data:`PMSM_STATE`, :data:`PMSM_PARAMETERS`."""
    steady = (voltage_q_V - p.torque_constant_V_s_per_rad * speed_rad_s) / p.resistance_ohm
    c = st.current_q_A - steady
    mean = steady + c * p.mean_factor
    st.mean_current_q_A = mean
    st.mean_current_sq_A2 = steady * steady + 2.0 * steady * c * p.mean_factor + c * c * p.sq_factor
    st.current_q_A = steady + c * p.decay
    return p.torque_per_amp_N_m_per_A * mean


class PmsmElectrical:
    """q-axis current of one PMSM, stepped exactly over a fixed step ``step_s``.

    Parameters: resistance_ohm (R), inductance_q_H (L_q), torque_constant_V_s_per_rad (k_t),
    step_s. Attributes after :meth:`step`: ``current_q_A`` (end of step), ``mean_current_q_A``
    (mean over the step), ``mean_current_sq_A2`` (mean of I_q^2 over the step, for the copper loss).
    A Python face on :func:`pmsm_step`, which the compiled rig loop calls on the same records.
    """

    def __init__(self, resistance_ohm: float, inductance_q_H: float, torque_constant_V_s_per_rad: float,
                 step_s: float):
        self.params = PMSM_PARAMETERS.pack(**pmsm_parameters(resistance_ohm, inductance_q_H,
                                                             torque_constant_V_s_per_rad, step_s))
        self.state = PMSM_STATE.zeros()

    def step(self, voltage_q_V: float, speed_rad_s: float) -> float:
        """Advance one step; returns the mean torque [N*m] over it."""
        return pmsm_step(self.state[0], self.params[0], voltage_q_V, speed_rad_s)

    current_q_A = property(lambda self: float(self.state[0]["current_q_A"]))
    mean_current_q_A = property(lambda self: float(self.state[0]["mean_current_q_A"]))
    mean_current_sq_A2 = property(lambda self: float(self.state[0]["mean_current_sq_A2"]))
