"""Ground truth the simulator knows and the physical rig does not: the position mismatch it injected.

The output position of EMA i (where its load path holds the horn pin), for a position reference
x*_rod, carrying the force F (compression +), at steady state under its own position loop:

- position loop on the LVDT (default):
      p_i(x*, F) = (x* - o_i) / (1 + g_i)  -  F / k_i  -  (c_i / 2) * sign(F)
  the loop drives the *measured* position to x* (LVDT offset o_i, gain error g_i); the gearbox
  compliance and the ball-screw lead error are inside the loop and cause no static mismatch;
- position loop on the motor resolver (``rig.sensors.position_feedback = "resolver"``):
      p_i(x*, F) = x* + e_i(x*)  -  F / k_GB,i  -  F / k_i  -  (c_i / 2) * sign(F)
  the loop drives the nut travel r*φ to x*; the lead error e_i(s) = ε_i*s + A_i*sin(2π s/lead) and
  the gearbox compliance reach the output, the LVDT errors do not;

with k_i = k_s,i*k_h,i/(k_s,i + k_h,i) the series attachment stiffness of this EMA (Eq. 10) and
c_i = surface + structure clearance, taken up in the direction of the force. Only differences between
the two EMAs make a mismatch.

The true mismatch between the actuator outputs is Δx(x*, F) = p_1(x*, F) - p_2(x*, F), evaluated at
the mean force F = (F_1 + F_2)/2; without compensation the static force fight is ΔF ≈ k·Δx (Eq. 10,
equal stiffness k), and a compensation that adds -Δx/2 to EMA 1's reference and +Δx/2 to EMA 2's
removes it. For N EMAs the mismatch is taken in the rig computer's force-fight coordinate 1
(:mod:`rigsim.blocks.rig_computer`): Δx = p_1 - mean of the others' p.

What a sensor fault alone makes (:func:`fault_signals`), from its applied onset on, while every EMA is
driven:

- an LVDT ``bias`` or ``drift`` is an offset o_f(t) on the reading the position loop closes on: the
  output moves by -o_f/(1 + g_i), and the uncompensated rig settles to the static force fight of those
  shifts (:func:`static_force_fight_N`: Eq. 10, its N form). With the resolver as position feedback the
  LVDT is outside the loop and makes none. A stuck LVDT opens the position loop (its EMA runs until a
  monitor passivates it or its current limit holds it) and a noise burst has zero mean: no static
  closed form, they add nothing;
- a load cell's ``bias`` b or ``gain`` G (``zero``: G = 0) changes the reading the force-fight feedback
  nulls: m_i = G_i·((1 + γ_i)·F_i + β_i) + b_i. An integrating feedback settles where every measured
  coordinate is zero, S·m = 0, with the EMAs' forces summing to the load they carry (Σ F_i, logged), an
  N×N linear system per sample; the fault's force fight is its coordinate 1 less that of the same
  system without the fault. For two EMAs and a bias: -b. A stuck load cell has no static closed form.

Static force distribution of N spring-attached EMAs (:func:`static_forces_N`), with the hinge's
geometry: EMA i's position loop holds its rod's stroke at q_i (p_i(x*, 0) without the compliance term);
its rod end sits on the EMA's line at the lever arm's height, x_e = -L + q_i + u_i, u_i the give of what
lies outside the loop (the structure attachment and its clearance; with the resolver loop the gearbox
too) under the link's axial pull; the horn pin on the surface turned by δ at (l·sin δ, l·cos δ); the link
a spring of rest length L, stiffness k_s,i and clearance between them. The surface rests at the δ where
the links' moments balance T_h. Each EMA's state at a given δ is a monotone scalar root, δ one more:
exact at any stroke (tested against MuJoCo to 1e-6 over ±40 mm, N = 1-4). Small deflections give the
linear form F_i = k_i·(q_i - s), s = (Σ k_i·q_i + T_h/l) / Σ k_i from Σ F_i = -T_h/l, and for N = 2,
equal stiffness and T_h = 0, F_1 - F_2 = k·(q_1 - q_2): Eq. 10 (:func:`static_force_fight_N`).
"""

from __future__ import annotations

import numpy as np

from rigsim.blocks import drivetrain
from rigsim.model import kinematics
from rigsim.model.mjcf import EmaBuild
from rigsim.model.params import RigParameters
from rigsim.blocks.rig_computer import force_fight_coordinates
from rigsim.model.imperfections import EmaImperfections


def lead_error_m(s_m, imp: EmaImperfections, screw_lead_m: float):
    """e(s): the rod's deviation from the nominal screw for a nut travel s [m] (the loop's own law,
    :func:`rigsim.blocks.drivetrain.lead_error_m`)."""
    return drivetrain.lead_error_m(np.asarray(s_m, dtype=float), imp.lead_error_per_m, imp.lead_error_periodic_m,
                                   2.0 * np.pi / screw_lead_m)


def output_position_m(x_ref_m, force_N, imp: EmaImperfections, build: EmaBuild, rig: RigParameters | None = None):
    """p_i(x*, F) of the module docstring, vectorised (``rig`` chooses the position feedback; default LVDT)."""
    x_ref_m = np.asarray(x_ref_m, dtype=float)
    force_N = np.asarray(force_N, dtype=float)
    clearance = build.surface_clearance_m + build.structure_clearance_m
    common = -force_N / build.series_stiffness_N_per_m - 0.5 * clearance * np.sign(force_N)
    if rig is not None and rig.sensors.position_feedback == "resolver":
        return (x_ref_m + lead_error_m(x_ref_m, imp, rig.ema.drivetrain.screw_lead_m)
                - force_N / build.gearbox_stiffness_N_per_m + common)
    return (x_ref_m - imp.lvdt_offset_m) / (1.0 + imp.lvdt_gain_error) + common


def _stack(values) -> np.ndarray:
    return np.stack([np.asarray(v, float) for v in values])


def mismatch_m(x_ref_m, force_N, imps: dict[str, EmaImperfections], builds: dict[str, EmaBuild],
               rig: RigParameters | None = None):
    """Δx(x*, F) [m]: the true position mismatch in force-fight coordinate 1 (p_1 - p_2 for two EMAs)."""
    S, _ = force_fight_coordinates(len(builds))
    if not len(S):
        return np.zeros_like(np.asarray(x_ref_m, float) + np.asarray(force_N, float))
    out = 0.0
    for i, e in enumerate(builds):
        out = out + S[0, i] * output_position_m(x_ref_m, force_N, imps[e], builds[e], rig)
    return out


def loop_stiffness_N_per_m(build: EmaBuild, rig: RigParameters | None = None) -> float:
    """The stiffness through which EMA i's output mismatch loads the other: the attachments in series
    (Eq. 10), and with the resolver as position feedback the gearbox too (the LVDT loop holds the rod
    against the gearbox's compliance, the resolver loop does not)."""
    k = build.series_stiffness_N_per_m
    if rig is not None and rig.sensors.position_feedback == "resolver":
        k = 1.0 / (1.0 / k + 1.0 / build.gearbox_stiffness_N_per_m)
    return k


def _dead_band(stretch_m: float, clearance_m: float) -> float:
    """A spring's deflection beyond its dead band of width ``clearance_m`` (centred on zero)."""
    half = 0.5 * clearance_m
    return stretch_m - half if stretch_m > half else stretch_m + half if stretch_m < -half else 0.0


def _link_at(deflection_rad: float, stroke_m: float, build: EmaBuild, rig: RigParameters,
             outside_compliance_m_per_N: float) -> tuple[float, float]:
    """One EMA at rest against the surface held at ``deflection_rad``: (the link's tension [N], its
    moment on the surface about the hinge [N*m]). The rod end sits at x_e = -L + stroke + u on the EMA's
    line (z = l), u the housing's give (structure spring and its clearance; the gearbox too when it is
    outside the position loop) under the link's axial pull; the horn pin at (l·sin δ, l·cos δ); the link
    a spring of rest length L with its clearance. x_e solves x_e = -L + stroke + u(T·û_x) (monotone)."""
    from scipy.optimize import brentq  # heavy to import: only the static closed form needs it

    l, L = build.lever_arm_on(rig), rig.surface.link_length_m
    pin_x, pin_z = l * np.sin(deflection_rad), l * np.cos(deflection_rad)

    def pull(x_e):
        dx, dz = pin_x - x_e, pin_z - l
        length = np.hypot(dx, dz)
        tension = build.surface_stiffness_N_per_m * _dead_band(length - L, build.surface_clearance_m)
        return tension, dx / length, dz / length

    def gap(x_e):
        tension, ux, _ = pull(x_e)
        axial = tension * ux  # pulls the rod out and the housing along +x
        give = axial * outside_compliance_m_per_N + 0.5 * build.structure_clearance_m * np.sign(axial)
        return x_e - (-L + stroke_m + give)

    x0 = -L + stroke_m
    x_e = brentq(gap, x0 - 0.05, x0 + 0.05, xtol=1e-15, rtol=1e-15)
    tension, ux, uz = pull(x_e)
    return tension, -tension * (pin_z * ux - pin_x * uz)


def static_forces_N(x_ref_m: float, hinge_moment_N_m: float, imps: dict[str, EmaImperfections],
                    builds: dict[str, EmaBuild], rig: RigParameters) -> np.ndarray:
    """F_i [N] (the link force, compression +) of every EMA at rest under the reference x* and the hinge
    moment T_h, with the hinge's geometry: each EMA holds its rod's stroke at its loop's target (p_i(x*, 0)
    of the module docstring without the compliance term), the surface turns to the deflection δ at which
    the links' moments balance T_h (:func:`_link_at` per EMA, a root in δ). Small deflections and equal
    lever arms give F_i = k_i·(q_i - s) with Σ F_i = -T_h/l (module docstring)."""
    from scipy.optimize import brentq  # heavy to import: only the static closed form needs it

    l = rig.surface.lever_arm_m
    resolver = rig.sensors.position_feedback == "resolver"
    strokes, compliance, arms = [], [], []
    for e, b in builds.items():
        arms.append(b.lever_arm_on(rig))
        # the rig computer's reference for this EMA at its lever arm, its loop's stroke at zero force
        x_i = float(kinematics.stroke_at_arm(x_ref_m, l, arms[-1], rig.surface.link_length_m))
        strokes.append(float(output_position_m(x_i, 0.0, imps[e], b, rig)))
        compliance.append(1.0 / b.structure_stiffness_N_per_m + (1.0 / b.gearbox_stiffness_N_per_m if resolver else 0.0))

    def balance(delta):
        return sum(_link_at(delta, s, b, rig, c)[1] for s, b, c in zip(strokes, builds.values(), compliance)) \
            + hinge_moment_N_m

    d0 = float(np.arcsin(np.clip(np.mean(np.array(strokes) / np.array(arms)), -0.99, 0.99)))
    delta = brentq(balance, d0 - 0.05, d0 + 0.05, xtol=1e-15, rtol=1e-15)
    return np.array([-_link_at(delta, s, b, rig, c)[0] for s, b, c in zip(strokes, builds.values(), compliance)])


def _equal_arms(builds, rig: RigParameters | None) -> bool:
    """Whether every EMA sits at the rig's lever arm."""
    return rig is None or all(b.lever_arm_on(rig) == rig.surface.lever_arm_m for b in builds.values())


def static_force_fight_N(positions_m, builds: dict[str, EmaBuild], rig: RigParameters | None = None,
                         reference_m=None):
    """z_1 [N]: the force fight in coordinate 1 that outputs held at ``positions_m`` (one row per EMA)
    make through the loop stiffnesses, the surface turning to where their moments balance
    (2·Δx/(1/k_1 + 1/k_2) for two EMAs: Eq. 10 with equal k). With unequal lever arms, linearised at the
    deflection δ_0 of ``reference_m`` (the stroke at the rig's lever arm): EMA i's pin holds its rod end
    at s_i(δ_0) + g_i·ε (g_i = ds_i/dδ, :mod:`rigsim.model.kinematics`), F_i = k_i·(p_i - s_i(δ_0) - g_i·ε),
    and the moments Σ g_i·F_i balance at ε = Σ k_i·g_i·(p_i - s_i(δ_0)) / Σ k_i·g_i²."""
    S, _ = force_fight_coordinates(len(builds))
    p = _stack(positions_m)
    if not len(S):
        return np.zeros(p.shape[1:])
    shape = (-1,) + (1,) * (p.ndim - 1)
    k = np.array([loop_stiffness_N_per_m(builds[e], rig) for e in builds]).reshape(shape)
    if _equal_arms(builds, rig):
        s = np.sum(k * p, axis=0) / np.sum(k)
        return np.tensordot(S[0], k * (p - s), axes=1)
    l, L = rig.surface.lever_arm_m, rig.surface.link_length_m
    d0 = kinematics.deflection_rad(np.zeros(p.shape[1:]) if reference_m is None else reference_m, l, L)
    arms = [b.lever_arm_on(rig) for b in builds.values()]
    held = _stack([kinematics.stroke_m(d0, a, L) for a in arms])
    g = _stack([kinematics.stroke_slope_m_per_rad(d0, a, L) * np.ones(p.shape[1:]) for a in arms])
    eps = np.sum(k * g * (p - held), axis=0) / np.sum(k * g * g, axis=0)
    return np.tensordot(S[0], k * (p - held - g * eps), axes=1)


def mismatch_signals(signals: dict[str, np.ndarray], imps, builds, rig: RigParameters | None = None) -> dict[str, np.ndarray]:
    """Ground-truth signals along a run, from its logged references and forces (with unequal lever
    arms the references and outputs taken at the rig's lever arm: :mod:`rigsim.model.kinematics`)."""
    n = len(builds)
    f_mean = sum(signals[f"{e}/force_N"] for e in builds) / n
    if _equal_arms(builds, rig):
        x_ref = sum(signals[f"{e}/position_ref_m"] for e in builds) / n
        positions = [output_position_m(x_ref, f_mean, imps[e], builds[e], rig) for e in builds]
        return {"truth/mismatch_m": mismatch_m(x_ref, f_mean, imps, builds, rig),
                "truth/static_force_fight_N": static_force_fight_N(positions, builds, rig)}
    l, L = rig.surface.lever_arm_m, rig.surface.link_length_m
    arm = {e: b.lever_arm_on(rig) for e, b in builds.items()}
    x_ref = sum(kinematics.stroke_at_arm(signals[f"{e}/position_ref_m"], arm[e], l, L) for e in builds) / n
    positions = [output_position_m(kinematics.stroke_at_arm(x_ref, l, arm[e], L), f_mean, imps[e], builds[e], rig)
                 for e in builds]
    S, _ = force_fight_coordinates(n)
    at_rig_arm = [kinematics.stroke_at_arm(p, arm[e], l, L) for p, e in zip(positions, builds)]
    mismatch = np.tensordot(S[0], _stack(at_rig_arm), axes=1) if len(S) else np.zeros_like(x_ref)
    return {"truth/mismatch_m": mismatch,
            "truth/static_force_fight_N": static_force_fight_N(positions, builds, rig, reference_m=x_ref)}


def sensor_fault_on_along(f, fired_s: float, time_s: np.ndarray) -> np.ndarray:
    """Where a sensor fault applied at ``fired_s`` acts along ``time_s``: the loop's law
    (:func:`rigsim.blocks.faults.sensor_fault_on`) on arrays."""
    since = time_s - fired_s
    on = since >= -1e-12
    if f.duration_s > 0.0:
        on &= since < f.duration_s - 1e-12
    if f.period_s > 0.0:
        on &= np.mod(since, f.period_s) < f.on_s - 1e-12
    return on


def lvdt_fault_offset_m(f, fired_s: float, time_s: np.ndarray) -> np.ndarray:
    """o_f(t) [m]: what an LVDT bias or drift applied at ``fired_s`` adds to the reading (0 for the other modes)."""
    if f.mode not in ("bias", "drift"):
        return np.zeros_like(time_s)
    if f.mode == "bias":
        value = np.full_like(time_s, f.size_m)
    else:
        value = f.rate_m_per_s * (time_s - fired_s)
        if f.size_m != 0.0:
            value = np.clip(value, -abs(f.size_m), abs(f.size_m))
    return np.where(sensor_fault_on_along(f, fired_s, time_s), value, 0.0)


def _compensated_coordinate_N(gain, offset_N, total_N):
    """z_1 [N] where S·(gain∘F + offset) = 0 and Σ F = total, per sample (gain, offset: (N, n); total: (n,))."""
    n_ema, n = gain.shape
    S, _ = force_fight_coordinates(n_ema)
    A = np.empty((n, n_ema, n_ema))
    A[:, :-1, :] = S[None, :, :] * gain.T[:, None, :]
    A[:, -1, :] = 1.0
    rhs = np.concatenate([-(S @ offset_N).T, total_N[:, None]], axis=1)
    forces = np.linalg.solve(A, rhs[:, :, None])[:, :, 0]
    return forces @ S[0]


def fault_signals(time_s, signals: dict[str, np.ndarray], faults, fired, imps, builds,
                  rig: RigParameters | None = None) -> dict[str, np.ndarray]:
    """The force fight the sensor faults alone make, along a run (module docstring): ``faults`` the
    scenario's, ``fired`` (applied, when [s]) for each."""
    time_s = np.asarray(time_s, float)
    names = list(builds)
    n_ema = len(names)
    shift = np.zeros((n_ema, len(time_s)))
    lc_gain, lc_offset = np.ones((n_ema, len(time_s))), np.zeros((n_ema, len(time_s)))
    lvdt_loop = rig is None or rig.sensors.position_feedback != "resolver"
    for f, (applied, t0) in zip(faults, fired):
        if not applied:
            continue
        i = f.ema - 1
        if f.kind == "lvdt" and lvdt_loop:
            shift[i] -= lvdt_fault_offset_m(f, t0, time_s) / (1.0 + imps[names[i]].lvdt_gain_error)
        elif f.kind == "load_cell" and f.mode != "stuck":
            on = sensor_fault_on_along(f, t0, time_s)
            g = {"bias": 1.0, "gain": f.gain, "zero": 0.0}[f.mode]
            lc_gain[i] = np.where(on, g, 1.0)
            lc_offset[i] = np.where(on, f.size_N if f.mode == "bias" else 0.0, 0.0)
    out = {"truth/fault/static_force_fight_N": static_force_fight_N(shift, builds, rig)}
    if n_ema >= 2 and np.any((lc_gain != 1.0) | (lc_offset != 0.0)):
        imp_gain = np.array([1.0 + imps[e].load_cell_gain_error for e in names])[:, None]
        imp_offset = np.array([imps[e].load_cell_offset_N for e in names])[:, None]
        total = sum(signals[f"{e}/force_N"] for e in names)
        healthy = _compensated_coordinate_N(np.broadcast_to(imp_gain, lc_gain.shape), np.broadcast_to(imp_offset, lc_gain.shape), total)
        out["truth/fault/compensated_force_fight_N"] = _compensated_coordinate_N(
            lc_gain * imp_gain, lc_gain * imp_offset + lc_offset, total) - healthy
    else:
        out["truth/fault/compensated_force_fight_N"] = np.zeros(len(time_s))
    return out
