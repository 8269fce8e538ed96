"""The clamped PI step shared by the ECU's speed and current loops and the rig computer's force-fight PI,
and the symmetric limit they and the other loops use."""

from __future__ import annotations

from .jit import kernel


@kernel
def clamped_pi_step(state, k, kp, ki, error, period_s, limit):
    """One PI step with clamping (conditional integration) anti-windup; returns the output.

    u = kp*e + ki*state[k], limited to +-limit; the integral ``state[k]`` takes in e*period unless the
    output is saturated and e would drive it further into the limit.
    """
    u = kp * error + ki * state[k]
    if u > limit:
        u = limit
        if error < 0.0:
            state[k] += error * period_s
    elif u < -limit:
        u = -limit
        if error > 0.0:
            state[k] += error * period_s
    else:
        state[k] += error * period_s
    return u


@kernel
def clip(x, limit):
    """x limited to +-limit."""
    return limit if x > limit else (-limit if x < -limit else x)
