"""The clamped PI step shared by the ECU's speed and current loops and the rig computer's force-fight PI,
and the symmetric limit they and the other loops use."""

from __future__ import annotations

from rigsim.base.jit import kernel


@kernel
def clamped_pi_step(integral, kp, ki, error, period_s, limit):
    """One PI step with clamping (conditional integration) anti-windup; returns (output, new integral).

    u = kp*e + ki*integral, limited to +-limit; the integral takes in e*period unless the output is
    saturated and e would drive it further into the limit.
    """
    u = kp * error + ki * integral
    if u > limit:
        u = limit
        if error < 0.0:
            integral += error * period_s
    elif u < -limit:
        u = -limit
        if error > 0.0:
            integral += error * period_s
    else:
        integral += error * period_s
    return u, integral


@kernel
def clip(x, limit):
    """x limited to +-limit."""
    return limit if x > limit else (-limit if x < -limit else x)
