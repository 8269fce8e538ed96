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
from typing import Any

import mujoco
import numpy as np
from mujoco import minimize

from rigsim.blocks.drivetrain import lead_error_m, link_force_N
from rigsim.blocks.sensors import load_cell_reading_N
from rigsim.blocks.motor import current_for_torque_A
from rigsim.base.errors import ScenarioError


@dataclass(frozen=True)
class Equilibrium:
    """The solved static state (SI units): what :func:`solve` returns and :func:`apply` writes."""

    qpos: np.ndarray            # MuJoCo generalised positions [m, rad]
    motor_torque_N_m: np.ndarray  # per EMA
    link_force_N: np.ndarray    # per EMA, compression +
    load_force_N: np.ndarray    # per load cylinder
    correction_m: np.ndarray    # the controllers' correction u held (force-fight coordinates) [m]


@dataclass(frozen=True)
class StaticProblem:
    """What the static state is solved for (SI units): the rig's model and its loop's records, the
    references of t = 0, and the scales of the residuals."""

    model: mujoco.MjModel
    hinge_dof: int
    emas: Any                   # the loop's per-EMA records (rigsim.engine.core.Emas)
    loads: Any                  # the load cylinders' parameter records
    position_refs_m: np.ndarray  # per EMA
    hinge_moment_N_m: float
    lead_error_on: bool         # the ball screws' lead error applied (as the loop applies it)
    force_scale_N: float        # residual scales: the stall force,
    stroke_m: float             # the stroke,
    lever_m: float              # the hinge lever
    D: np.ndarray               # the distribution of the correction u to the EMAs (N × N−1)
    S: np.ndarray               # the force-fight coordinates z = S·F (N−1 × N)
    force_fight_ref_N: float = 0.0


def solve(problem: StaticProblem, correction_m: np.ndarray | None = None) -> Equilibrium:
    """The static state of ``problem``; ``correction_m``: the controllers' correction u held (force-fight
    coordinates), None: solved for, so that the load cells' force fight is on its reference."""
    model = problem.model
    d = mujoco.MjData(model)
    friction = model.dof_frictionloss.copy()
    model.dof_frictionloss[:] = 0.0  # solved without dry friction (any held state inside it is one too)
    try:
        return _solve(problem, d, correction_m)
    finally:
        model.dof_frictionloss[:] = friction


class _Residual:
    """The scaled residuals of the static state z = (qpos, motor torques[, u]): the force balances, the
    position loops' conditions and, with u free, the force fight on its reference."""

    def __init__(self, pb: StaticProblem, d: mujoco.MjData, correction_m: np.ndarray | None):
        ids, drive, loads_p = pb.emas.ids, pb.emas.drivetrain, pb.loads
        self.pb, self.d, self.sens = pb, d, pb.emas.sensors
        self.n, self.nq, self.n_c = ids.shape[0], pb.model.nq, pb.S.shape[0]
        self.free_u = correction_m is None
        self.fixed_u = None if self.free_u else np.asarray(correction_m, float)
        self.f = np.zeros(pb.model.nv)
        self.z_ref = np.zeros(self.n_c)
        if self.n_c:
            self.z_ref[0] = pb.force_fight_ref_N
        # plain arrays of the records' fields (the residual runs thousands of times)
        col = lambda rec, name: np.array(rec[name])  # noqa: E731
        self.rod_q, self.mot_q = col(ids, "rod_qpos"), col(ids, "motor_qpos")
        self.rod_v, self.mot_v = col(ids, "rod_dof"), col(ids, "motor_dof")
        self.mot_ctrl, self.link_t = col(ids, "motor_ctrl"), col(ids, "link_tendon")
        self.r_m = col(drive, "ratio_m_per_rad")
        self.k_gb, self.eps, self.amp, self.wave = (col(drive, k) for k in (
            "gearbox_stiffness_N_per_m", "lead_error_per_m", "lead_error_periodic_m", "lead_wavenumber_rad_per_m"))
        self.k_link, self.low, self.high = (col(drive, k) for k in ("link_stiffness_N_per_m", "link_low_m", "link_high_m"))
        self.resolver = col(self.sens, "position_from_resolver").astype(bool)
        self.lvdt_g, self.lvdt_o = col(self.sens, "lvdt_gain"), col(self.sens, "lvdt_offset_m")
        self.load_ctrl, self.load_adr = col(loads_p, "ctrl"), col(loads_p, "moment_address")
        self.load_share, self.load_max = col(loads_p, "share"), col(loads_p, "force_max_N")
        self.scale = np.ones(pb.model.nv) / pb.force_scale_N
        self.scale[self.mot_v] /= self.r_m  # N·m at the motor -> N at the rod
        self.scale[pb.hinge_dof] /= pb.lever_m  # hinge moment -> a force at the horn

    def correction(self, z):
        return z[self.nq + self.n:] if self.free_u else self.fixed_u

    def forces(self, z):
        pb, d, nq, n = self.pb, self.d, self.nq, self.n
        d.qpos[:] = z[:nq]
        d.qvel[:] = 0.0
        mujoco.mj_fwdPosition(pb.model, d)  # the moment arms at this pose
        d.ctrl[:] = 0.0
        d.ctrl[self.load_ctrl] = np.clip(self.load_share * pb.hinge_moment_N_m / d.actuator_moment[self.load_adr],
                                         -self.load_max, self.load_max)
        d.ctrl[self.mot_ctrl] = z[nq:nq + n]
        d.qfrc_applied[:] = 0.0
        if pb.lead_error_on:
            g = self.k_gb * lead_error_m(self.r_m * z[self.mot_q], self.eps, self.amp, self.wave)
            d.qfrc_applied[self.rod_v] = g
            d.qfrc_applied[self.mot_v] = -self.r_m * g
        mujoco.mj_forward(pb.model, d)
        mujoco.mj_mulM(pb.model, d, self.f, d.qacc)  # the net generalised force
        return self.f

    def link_forces(self):  # at rest: the dead-band spring of each link, the loop's own law
        length = self.d.ten_length[self.link_t]
        return np.array([_link_force(length[i], 0.0, self.k_link[i], 0.0, self.low[i], self.high[i])
                         for i in range(self.n)])

    def __call__(self, z):
        pb = self.pb
        r = self.forces(z) * self.scale
        meas = np.where(self.resolver, self.r_m * z[self.mot_q], self.lvdt_g * z[self.rod_q] + self.lvdt_o)
        out = [r, (meas - pb.position_refs_m - pb.D @ self.correction(z)) / pb.stroke_m]
        if self.free_u:
            out.append((pb.S @ _load_cells(self.sens, self.link_forces()) - self.z_ref) / pb.force_scale_N)
        return np.concatenate(out)


def _kinematic_guess(pb: StaticProblem, n_free_u: int) -> np.ndarray:
    """Rods at their measured references, nuts on the nominal screw, springs unloaded, u = 0."""
    ids, sens, drive = pb.emas.ids, pb.emas.sensors, pb.emas.drivetrain
    n, nq = ids.shape[0], pb.model.nq
    z0 = np.zeros(nq + n + n_free_u)
    for i in range(n):
        s = sens[i]
        x = pb.position_refs_m[i] if s.position_from_resolver else (pb.position_refs_m[i] - s.lvdt_offset_m) / s.lvdt_gain
        z0[ids[i].rod_qpos] = x
        z0[ids[i].motor_qpos] = x / drive[i].ratio_m_per_rad
    return z0


def _solve(pb: StaticProblem, d: mujoco.MjData, correction_m: np.ndarray | None) -> Equilibrium:
    residual = _Residual(pb, d, correction_m)
    n, nq, n_u = residual.n, residual.nq, (residual.n_c if residual.free_u else 0)
    # MuJoCo's own Levenberg-Marquardt (mujoco.minimize, finite-difference Jacobian), not scipy's MINPACK
    # one: importing scipy.optimize is a large share of a short run's fixed cost (tests/test_equilibrium.py
    # checks the solution against the static closed forms). Its residual takes columns.
    x, trace = minimize.least_squares(
        _kinematic_guess(pb, n_u), lambda zs: np.stack([residual(zs[:, k]) for k in range(zs.shape[1])], axis=1),
        x_scale=np.concatenate([np.full(nq, pb.stroke_m), np.full(n, pb.force_scale_N * 1e-3),
                                np.full(n_u, pb.stroke_m * 1e-3)]),
        xtol=1e-15, gtol=1e-15, max_iter=200, verbose=minimize.Verbosity.SILENT)
    left = residual(x)  # scaled: 1e-6 is 0.045 N of a 45 kN stall force, 52 nm of a 52 mm stroke; leaves d there
    if not np.all(np.isfinite(left)) or np.max(np.abs(left)) > 1e-6:
        raise ScenarioError(f"start = \"equilibrium\": no static equilibrium under the references and hinge moment "
                            f"of t = 0 (scaled residual {np.max(np.abs(left)):.3g} left after {len(trace)} "
                            "Levenberg-Marquardt iterations); start = \"rest\" starts from the unloaded rig")
    return Equilibrium(qpos=x[:nq].copy(), motor_torque_N_m=x[nq:nq + n].copy(), link_force_N=residual.link_forces(),
                       load_force_N=d.ctrl[pb.loads.ctrl].copy(), correction_m=np.array(residual.correction(x), float))


# the blocks' laws run as Python here (a few EMAs per residual; no compile for the solver's arguments)
_link_force = getattr(link_force_N, "py_func", link_force_N)
_load_cell = getattr(load_cell_reading_N, "py_func", load_cell_reading_N)


def _load_cells(sens, force_N) -> np.ndarray:
    return np.array([_load_cell(sens[i], force_N[i]) for i in range(len(force_N))], float)


def load_cells_N(eq: Equilibrium, emas) -> np.ndarray:
    """Each load cell's reading at the equilibrium [N]: its calibration of the link force, without noise
    (:func:`rigsim.blocks.sensors.load_cell_reading_N`)."""
    return _load_cells(emas.sensors, eq.link_force_N)


def measured_force_fight_N(eq: Equilibrium, emas, S: np.ndarray) -> np.ndarray:
    """z = S·(load cells) at the equilibrium [N]: the force-fight coordinates as the rig computer sees them."""
    return S @ load_cells_N(eq, emas)


def solve_holding(solve_fixed, measured, z_ref: np.ndarray, span_m: float, tol_N: float = 1e-3,
                  sweeps: int = 20) -> Equilibrium:
    """The equilibrium whose measured force fight ``measured(eq)`` is ``z_ref``, over the correction u of
    ``solve_fixed(u)`` (the rig solved with u held), one coordinate at a time by bracketing and Brent's
    method (Gauss-Seidel over the coordinates). For when the joint solve stalls: with a clearance and no
    load the links carry nothing over a band of u and the force fight does not move there, so a
    gradient sees nothing; z_j is monotone in u_j, which bracketing needs and no more. ``span_m``: the
    first bracket's half width."""
    from scipy.optimize import brentq  # here: only this fallback needs it (its import is slow)

    u = np.zeros(len(z_ref))
    for _ in range(sweeps):
        for j in range(len(u)):
            def g(x, j=j):
                v = u.copy()
                v[j] = x
                return float(measured(solve_fixed(v))[j] - z_ref[j])
            a, ga = u[j], g(u[j])
            if abs(ga) <= tol_N:
                continue
            step = span_m
            for _ in range(40):  # expand until the sign changes (z_j falls or rises with u_j: try both)
                lo, hi = a - step, a + step
                glo, ghi = g(lo), g(hi)
                if glo * ga <= 0.0:
                    u[j] = brentq(g, lo, a, xtol=1e-13, rtol=1e-12)
                    break
                if ghi * ga <= 0.0:
                    u[j] = brentq(g, a, hi, xtol=1e-13, rtol=1e-12)
                    break
                step *= 2.0
            else:
                raise ScenarioError("start = \"equilibrium\": no correction puts the force fight on its reference "
                                    f"(coordinate {j + 1}); start = \"rest\" starts from the unloaded rig")
        eq = solve_fixed(u)
        if np.max(np.abs(measured(eq) - z_ref)) <= tol_N:
            return eq
    raise ScenarioError("start = \"equilibrium\": the force-fight coordinates did not settle on their references; "
                        "start = \"rest\" starts from the unloaded rig")


def inputs_into(eq: Equilibrium, emas, position_refs_m: np.ndarray, hinge_moment_N_m: float, force_fight_ref_N: float,
                rig_inputs, ema_inputs) -> None:
    """The rig computer's inputs at the equilibrium, without noise or quantisation (for the controllers'
    :meth:`~rigsim.simulation.controller.Controller.static_correction`)."""
    ids, sens = emas.ids, emas.sensors
    cells = load_cells_N(eq, emas)
    r = rig_inputs[0]
    r.tick, r.time_s, r.force_fight_ref_N, r.hinge_moment_ref_N_m = 0, 0.0, force_fight_ref_N, hinge_moment_N_m
    r.compensation_on = 1
    for i in range(ids.shape[0]):
        s, m = sens[i], ema_inputs[i]
        m.position_ref_m = position_refs_m[i]
        m.lvdt_position_m = s.lvdt_gain * eq.qpos[ids[i].rod_qpos] + s.lvdt_offset_m
        m.position_meas_m = (s.ratio_m_per_rad * eq.qpos[ids[i].motor_qpos] if s.position_from_resolver
                             else m.lvdt_position_m)
        m.load_cell_force_N = cells[i]
        m.motor_speed_rad_s = 0.0
        m.motor_current_q_A = current_for_torque_A(emas.pmsm[i], eq.motor_torque_N_m[i])


def apply(eq: Equilibrium, data: mujoco.MjData, emas, loads) -> None:
    """Write the equilibrium into MuJoCo's state and every block's records (see the module docstring)."""
    data.qpos[:] = eq.qpos
    data.qvel[:] = 0.0
    ids = emas.ids
    cells = load_cells_N(eq, emas)
    for i in range(ids.shape[0]):
        mot, cp, cs = emas.pmsm[i], emas.cascade[i], emas.cascade_state[i]
        current = current_for_torque_A(mot, eq.motor_torque_N_m[i])  # saturated k_t where it applies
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
        ss = emas.sensor_state[i]
        ss.load_cell_filtered_N = eq.link_force_N[i]
        ss.load_cell_sampled_N = cells[i]
        emas.latency[i, :] = ss.load_cell_sampled_N
        data.ctrl[ids[i].motor_ctrl] = eq.motor_torque_N_m[i]
    loads.state.force_N[:] = eq.load_force_N
    data.ctrl[loads.params.ctrl] = eq.load_force_N
