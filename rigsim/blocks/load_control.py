"""The rig's hydraulic load actuators: force control of each cylinder so that the shaft sees the demanded T_h.

Each cylinder acts on a lever of the aileron shaft through a slider-crank, so its moment arm a_j
changes with deflection; the load control divides its share of the demanded hinge moment by the
moment arm MuJoCo reports (``data.actuator_moment``), as the real rig's load control does, and the
servo-valve force loop follows with a first-order lag of bandwidth f_load, limited to F_max:

    F_j += β·(s_j·T_h*/a_j − F_j),  β = 1 − exp(−2π·f_load·T_rig),  |F_j| ≤ F_max     (every rig tick)

Parameters (:data:`LOAD_PARAMETERS`) and state (:data:`LOAD_STATE`) are one row per cylinder.
"""

from __future__ import annotations

from rigsim.base.jit import kernel
from rigsim.blocks.pi import clip
from rigsim.base.records import Record

LOAD_PARAMETERS = Record("load actuator parameters", {
    "ctrl": "index of the cylinder's force in MuJoCo's ctrl",
    "moment_address": "index of its moment arm about the hinge in data.actuator_moment",
    "share": "s_j: the cylinder's share of the demanded hinge moment",
    "alpha": "beta = 1 - exp(-2 pi f_load T_rig): the force loop's step at the rig rate",
    "force_max_N": "F_max: the cylinder's force limit",
}, integers=("ctrl", "moment_address"))
LOAD_STATE = Record("load actuator state", {"force_N": "F_j: the cylinder force"})


@kernel
def load_tick(loads_p, loads_st, hinge_moment_ref_N_m, actuator_moment, ctrl):
    """One rig tick of every cylinder's force loop; writes the forces into MuJoCo's ``ctrl``."""
    for j in range(loads_p.shape[0]):
        p, st = loads_p[j], loads_st[j]
        f = st.force_N + p.alpha * (p.share * hinge_moment_ref_N_m / actuator_moment[p.moment_address] - st.force_N)
        st.force_N = clip(f, p.force_max_N)
        ctrl[p.ctrl] = st.force_N


@kernel
def applied_hinge_moment_N_m(loads_p, loads_st, actuator_moment):
    """Σ F_j·a_j: the hinge moment the cylinders apply [N·m]."""
    total = 0.0
    for j in range(loads_p.shape[0]):
        total += loads_st[j].force_N * actuator_moment[loads_p[j].moment_address]
    return total
