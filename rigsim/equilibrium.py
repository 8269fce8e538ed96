"""The rig's static equilibrium at t = 0: where a run starts (``Scenario.start = "equilibrium"``).

A rig that starts with every spring unloaded and every loop at zero is not at rest under its first
references: within 10 ms its position loops pull the rods onto their (offset) measured positions
while the load cylinders build up the hinge moment, a force-fight transient (970 N on the learning
trajectory) that is an artefact of the start, not a property of the rig. Instead, the run starts at
the static state the closed loop holds under the references and the hinge moment of t = 0, with the
force-fight controllers' corrections at zero (they start from their own initial state):

- mechanics (MuJoCo): at zero velocity every generalised force balances, M·q̈ = 0 — the structure and
  surface attachments, the gearbox, the links' dead bands, the load cylinders' moment and the ball
  screws' lead error as the loop applies it (``qfrc_applied``) — with the motor torques τ_i unknown;
- position loops: each EMA's measured position equals its reference (its speed integrator removes any
  static error): LVDT ``(1 + g)·x_rod + o = x*`` or resolver ``r·φ = x*``, without noise or
  quantisation (their first samples then move the loop by at most half a resolution step);
- electrical and ECU state at rest: I_q = τ/(3/2·k_t), V_q = R·I_q, the speed and current integrators
  holding I_q and V_q with zero error; the load cells' filters, samples and latency ring at the link
  force (through their gain and offset); the load cylinders at their share of T_h over their arm.

That is 1 + 3N positions and N torques for 1 + 3N force balances and N position conditions, solved by
least squares on scaled residuals (:func:`solve`). With a clearance and no load the link may sit
anywhere in its dead band: the solution is one of the equivalent ones (the nearest to the nominal
kinematic guess). What remains physical at the start: a reference that moves at t = 0 (the rig starts
at rest, the trajectory does not), and the compensation engaging against the static mismatch the
imperfections make (Eq. 10) — the controllers' own transient.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.optimize import least_squares

from .drivetrain import lead_error_m, link_force_N
from .errors import ScenarioError


@dataclass(frozen=True)
class Equilibrium:
    """The solved static state (SI units): what :func:`solve` returns and :func:`apply` writes."""

    qpos: np.ndarray            # MuJoCo generalised positions [m, rad]
    motor_torque_N_m: np.ndarray  # per EMA
    link_force_N: np.ndarray    # per EMA, compression +
    load_force_N: np.ndarray    # per load cylinder
    residual_N: float           # largest force imbalance left [N or N·m]


def _load_forces(loads_p, hinge_moment_N_m: float, actuator_moment: np.ndarray) -> np.ndarray:
    """Each cylinder's static force: its share of T_h over its moment arm, within its limit (load_tick's law)."""
    f = np.array([p.share * hinge_moment_N_m / actuator_moment[p.moment_address] for p in loads_p])
    return np.clip(f, -loads_p.force_max_N, loads_p.force_max_N)


def solve(model: mujoco.MjModel, hinge_dof: int, emas, loads_p, position_refs_m: np.ndarray, hinge_moment_N_m: float,
          lead_error_on: bool, force_scale_N: float, stroke_m: float, lever_m: float) -> Equilibrium:
    """The static state under the references ``position_refs_m`` (per EMA) and ``hinge_moment_N_m``.
    ``emas``: the loop's per-EMA records (:data:`rigsim.core.Emas`); ``force_scale_N``, ``stroke_m`` and
    ``lever_m`` scale the residuals (the stall force, the stroke, the hinge lever)."""
    d = mujoco.MjData(model)
    ids, sens, drive = emas.ids, emas.sensors, emas.drivetrain
    n, nq = ids.shape[0], model.nq
    f = np.zeros(model.nv)

    def forces(z):
        d.qpos[:] = z[:nq]
        d.qvel[:] = 0.0
        mujoco.mj_fwdPosition(model, d)  # the moment arms at this pose
        d.ctrl[:] = 0.0
        d.ctrl[loads_p.ctrl] = _load_forces(loads_p, hinge_moment_N_m, d.actuator_moment)
        d.qfrc_applied[:] = 0.0
        for i in range(n):
            d.ctrl[ids[i].motor_ctrl] = z[nq + i]
            if lead_error_on:
                p = drive[i]
                g = p.gearbox_stiffness_N_per_m * lead_error_m(p.ratio_m_per_rad * z[ids[i].motor_qpos],
                                                               p.lead_error_per_m, p.lead_error_periodic_m,
                                                               p.lead_wavenumber_rad_per_m)
                d.qfrc_applied[ids[i].rod_dof] = g
                d.qfrc_applied[ids[i].motor_dof] = -p.ratio_m_per_rad * g
        mujoco.mj_forward(model, d)
        mujoco.mj_mulM(model, d, f, d.qacc)  # the net generalised force
        return f

    def residual(z):
        r = forces(z).copy()
        for i in range(n):
            r[ids[i].motor_dof] /= drive[i].ratio_m_per_rad  # N·m at the motor -> N at the rod
        r[hinge_dof] /= lever_m  # hinge moment -> a force at the horn
        meas = np.empty(n)
        for i in range(n):
            s = sens[i]
            meas[i] = (s.ratio_m_per_rad * z[ids[i].motor_qpos] if s.position_from_resolver
                       else s.lvdt_gain * z[ids[i].rod_qpos] + s.lvdt_offset_m)
        return np.concatenate([r / force_scale_N, (meas - position_refs_m) / stroke_m])

    # the kinematic guess: rods at their measured references, nuts on the nominal screw, unloaded springs
    z0 = np.zeros(nq + n)
    for i in range(n):
        s = sens[i]
        x = position_refs_m[i] if s.position_from_resolver else (position_refs_m[i] - s.lvdt_offset_m) / s.lvdt_gain
        z0[ids[i].rod_qpos] = x
        z0[ids[i].motor_qpos] = x / drive[i].ratio_m_per_rad
    sol = least_squares(residual, z0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000,
                        x_scale=np.concatenate([np.full(nq, stroke_m), np.full(n, force_scale_N * 1e-3)]))
    fr = forces(sol.x)
    worst = float(np.max(np.abs(fr))) if len(fr) else 0.0
    if not np.isfinite(worst) or worst > 1e-6 * force_scale_N:
        raise ScenarioError(f"start = \"equilibrium\": no static equilibrium under the references and hinge moment "
                            f"of t = 0 (force imbalance {worst:.3g} N left; {sol.message}); start = \"rest\" starts "
                            "from the unloaded rig")
    forces(sol.x)  # leaves d at the solution
    link = np.array([link_force_N(d.ten_length[ids[i].link_tendon], 0.0, drive[i].link_stiffness_N_per_m, 0.0,
                                  drive[i].link_low_m, drive[i].link_high_m) for i in range(n)])
    return Equilibrium(qpos=sol.x[:nq].copy(), motor_torque_N_m=sol.x[nq:].copy(), link_force_N=link,
                       load_force_N=d.ctrl[loads_p.ctrl].copy(), residual_N=worst)


def apply(eq: Equilibrium, data: mujoco.MjData, emas, loads) -> None:
    """Write the equilibrium into MuJoCo's state and every block's records (see the module docstring)."""
    data.qpos[:] = eq.qpos
    data.qvel[:] = 0.0
    ids = emas.ids
    for i in range(ids.shape[0]):
        mot, cp, cs = emas.pmsm[i], emas.cascade[i], emas.cascade_state[i]
        current = eq.motor_torque_N_m[i] / mot.torque_per_amp_N_m_per_A
        voltage = mot.resistance_ohm * current
        ms = emas.pmsm_state[i]
        ms.current_q_A = ms.mean_current_q_A = current
        ms.mean_current_sq_A2 = current * current
        cs.speed_demand_rad_s = 0.0
        cs.current_demand_A = current
        cs.voltage_q_V = cs.voltage_next_V = voltage
        cs.speed_integral_rad = current / cp.speed_i_A_per_rad
        cs.current_integral_A_s = voltage / cp.current_i_V_per_A_s
        pl = emas.plant[i]
        pl.torque_N_m = eq.motor_torque_N_m[i]
        pl.force_N = eq.link_force_N[i]
        sp, ss = emas.sensors[i], emas.sensor_state[i]
        ss.load_cell_filtered_N = eq.link_force_N[i]
        ss.load_cell_sampled_N = sp.load_cell_gain * eq.link_force_N[i] + sp.load_cell_offset_N
        emas.latency[i, :] = ss.load_cell_sampled_N
        data.ctrl[ids[i].motor_ctrl] = eq.motor_torque_N_m[i]
    loads.state.force_N[:] = eq.load_force_N
    data.ctrl[loads.params.ctrl] = eq.load_force_N
