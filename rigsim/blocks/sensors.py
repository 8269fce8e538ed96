"""The rig's sensors of one EMA: LVDT, motor resolver, load cell with its analogue filter and the bus latency.

- LVDT on the rod (relative to the housing), read by the rig computer every rig tick:
      x_LVDT = (1 + g) · x_rod + o + n,  n ~ N(0, σ_LVDT),  quantised to the resolution (0: off).
- Position the EMA's position loop measures (``position_from_resolver``): the LVDT, or the nut travel
  r·φ from the resolver angle φ quantised to its resolution.
- Load cell at the actuator output (compression +): a first-order analogue filter of bandwidth f_lc on
  the link force, stepped every physics step (:func:`load_cell_filter_step`),
      F_f += α·(F − F_f),  α = 1 − exp(−2π·f_lc·Δt),
  sampled every rig tick as (1 + g_lc)·F_f + o_lc + n and delivered to the rig computer through the bus
  latency (a ring of ticks, one column per tick of latency, :func:`sample_load_cell`).

Noise comes pre-drawn (``rigsim.simulation.simulator``: blocks in a seed-fixed order, shaped (tick, sensor, EMA)).
Parameters (:data:`SENSOR_PARAMETERS`) and state (:data:`SENSOR_STATE`) are one row per EMA.
"""

from __future__ import annotations

from rigsim.base.jit import kernel
from rigsim.base.records import Record

SENSOR_PARAMETERS = Record("sensor parameters", {
    "lvdt_gain": "1 + LVDT gain error",
    "lvdt_offset_m": "LVDT offset",
    "lvdt_resolution_m": "LVDT quantisation step (0: not quantised)",
    "position_from_resolver": "1: the position loop measures r x resolver angle; 0: the LVDT",
    "resolver_resolution_rad": "resolver angle quantisation step (0: not quantised)",
    "ratio_m_per_rad": "r: nut travel per motor radian (resolver position)",
    "load_cell_gain": "1 + load-cell gain error",
    "load_cell_offset_N": "load-cell offset",
    "load_cell_alpha": "1 - exp(-2 pi f_lc dt): the analogue filter's step at the physics rate",
}, integers=("position_from_resolver",))
SENSOR_STATE = Record("sensor state", {
    "load_cell_filtered_N": "the load cell's analogue filter output",
    "load_cell_sampled_N": "its last sample, before the bus latency",
})
# noise columns of the rig-tick and ECU-tick noise blocks (axis 1 of (tick, sensor, EMA))
RIG_NOISE = ("lvdt_m", "load_cell_N")
ECU_NOISE = ("resolver_speed_rad_s", "current_A", "current_d_A")
NOISE_LVDT, NOISE_LOAD_CELL = range(len(RIG_NOISE))
NOISE_SPEED, NOISE_CURRENT, NOISE_CURRENT_D = range(len(ECU_NOISE))


@kernel
def quantise(x, step):
    """x rounded to the nearest multiple of ``step`` (0: unchanged)."""
    return round(x / step) * step if step != 0.0 else x


@kernel
def lvdt_reading_m(p, rod_position_m, noise_m):
    """The LVDT as the rig computer reads it [m]."""
    return quantise(p.lvdt_gain * rod_position_m + p.lvdt_offset_m + noise_m, p.lvdt_resolution_m)


@kernel
def measured_position_m(p, lvdt_m, motor_angle_rad):
    """The position the EMA's loop measures [m]: the LVDT, or r x the quantised resolver angle."""
    if p.position_from_resolver:
        return p.ratio_m_per_rad * quantise(motor_angle_rad, p.resolver_resolution_rad)
    return lvdt_m


@kernel
def load_cell_filter_step(st, p, force_N):
    """One physics step of the load cell's analogue filter on the link force ``force_N``."""
    st.load_cell_filtered_N += p.load_cell_alpha * (force_N - st.load_cell_filtered_N)


@kernel
def load_cell_reading_N(p, force_N):
    """The load cell's calibration [N]: (1 + gain error)·F + offset, of a force ``force_N``."""
    return p.load_cell_gain * force_N + p.load_cell_offset_N


@kernel
def load_cell_sample_N(st, p, noise_N):
    """The load cell's reading at a rig tick [N], before the bus latency."""
    return load_cell_reading_N(p, st.load_cell_filtered_N) + noise_N
