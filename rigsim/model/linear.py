"""Linear models of the rig, from the same parameter values as the simulation (python-control StateSpace).

Per EMA, 9 states (Eq. 2-5, 7 with the lumped gearbox of Eq. 4 and the rod inertia):

    x = [∫e_s, ∫e_c, I_q, φ, φ', x_rod, x_rod', x_h, x_h']

- cascade (Eq. 5): e_s = K_PP*(x*_rod - x_rod) - φ' (x_rod -> r*φ with the resolver as position
  feedback), I* = K_PS*e_s + K_IS*∫e_s, e_c = I* - I_q,
  V_q = K_PC*e_c + K_IC*∫e_c (continuous time, limits inactive);
- PMSM (Eq. 2): L*I_q' = V_q - R*I_q - k_t*φ';  rotor: J*φ'' = 1.5*k_t*I_q - b*φ' - r*F_GB;
- gearbox (Eq. 4, lumped, rod side): F_GB = k_GB*(r*φ - x_rod) + d_GB*(r*φ' - x_rod');
- housing and rod (Eq. 7 with the rod riding on the housing):
  [m_h+m_r, m_r; m_r, m_r]*[x_h''; x_rod''] = [-k_h*x_h - d_h*x_h' - F; F_GB - F];
- actuator force (compression +, linearised link): F = k_s*(x_h + x_rod - l*δ) + d_s*(x_h' + x_rod' - l*δ').

:func:`ema_model` has inputs (x*_rod, δ) and output F (δ' enters only through the link damping, taken
as zero: the surface moves slowly against the actuator modes). :func:`difference_model` is the 9-state
model of Eq. 9 with Δδ = 0: by linearity and identical EMAs, ΔF/Δx*_rod is the single-EMA model with the
surface held. :func:`rig_model` couples the N EMAs and the surface (J_s*δ'' = l*Σ F_i - b_s*δ' + T_h)
for the common-mode responses.
"""

from __future__ import annotations

import control
import numpy as np

from rigsim.model import names
from rigsim.blocks.cascade import CascadeGains
from rigsim.blocks.drivetrain import friction_losses
from rigsim.model.tuning import design_gains
from rigsim.model.mjcf import EmaBuild
from rigsim.model.params import RigParameters

EMA_STATES = ("int_speed_error_rad", "int_current_error_A_s", "current_q_A", "motor_angle_rad",
              "motor_speed_rad_s", "rod_position_m", "rod_speed_m_s", "housing_position_m", "housing_speed_m_s")
ROD_POSITION = EMA_STATES.index("rod_position_m")
EMA_LINEAR_INPUTS = ("position_ref_m", "surface_deflection_rad", "surface_rate_rad_s")  # x*_rod, δ, δ'


def friction_viscous_equivalent_N_m_s_per_rad(rig: RigParameters, speed_amplitude_rad_s, load_N: float):
    """b_eq [N·m·s/rad]: the describing function of the drivetrain's dry friction at a sinusoidal rotor
    speed of amplitude A_ω about a steady rod load F_0 (0 with the friction off). The friction opposes the
    motion at T_d = T_c + (1/η_d - 1)·r·|F_0| while the motor drives the load and T_b = T_c + (1 - η_b)·r·|F_0|
    while the load drives it, a half cycle each; the first harmonic of that square wave is a torque
    2·(T_d + T_b)/π in phase with the speed, so b_eq = 2·(T_d + T_b)/(π·A_ω) (for T_d = T_b the Coulomb
    describing function 4·T/(π·A_ω)). The rest (its mean (T_d - T_b)/2, its harmonics, the stiction
    above the sliding level) is left out: the speed loop's integrator takes the mean."""
    dr = rig.ema.drivetrain
    if not dr.friction:
        return np.zeros_like(np.asarray(speed_amplitude_rad_s, float))
    coulomb, drive_loss, back_loss = friction_losses(dr)
    rF = dr.ratio_m_per_rad * abs(load_N)
    t_d, t_b = coulomb + drive_loss * rF, coulomb + back_loss * rF
    return 2.0 * (t_d + t_b) / (np.pi * np.maximum(np.asarray(speed_amplitude_rad_s, float), 1e-9))


def _ema_matrices(rig: RigParameters, gains: CascadeGains, build: EmaBuild, extra_viscous_N_m_s_per_rad: float = 0.0):
    """A (9x9), B for the inputs [x*_rod, δ, δ'], and C, D of the force F; ``extra_viscous_N_m_s_per_rad``
    adds to the motor's viscous friction (a describing function of the dry friction)."""
    mot, dr, e = rig.ema.motor, rig.ema.drivetrain, rig.ema
    R, L, kt = mot.resistance_ohm, mot.inductance_q_H, mot.torque_constant_V_s_per_rad
    J, b = build.rotor_inertia_kg_m2, mot.viscous_friction_N_m_s_per_rad + extra_viscous_N_m_s_per_rad
    r, kgb, dgb = dr.ratio_m_per_rad, build.gearbox_stiffness_N_per_m, dr.damping_N_s_per_m
    kh, dh = build.structure_stiffness_N_per_m, rig.structure_attachment.damping_N_s_per_m
    ks, ds = build.surface_stiffness_N_per_m, rig.surface_attachment.damping_N_s_per_m
    l = rig.surface.lever_arm_m
    mh, mr = e.housing_mass_kg, e.rod_mass_kg
    kpc, kic, kps, kis, kpp = (gains.current_p_V_per_A, gains.current_i_V_per_A_s, gains.speed_p_A_s_per_rad,
                               gains.speed_i_A_per_rad, gains.position_p_rad_per_m_s)
    n, nu = len(EMA_STATES), len(EMA_LINEAR_INPUTS)
    state, inp = {s: k for k, s in enumerate(EMA_STATES)}, {u: k for k, u in enumerate(EMA_LINEAR_INPUTS)}
    iS, iC, iI = state["int_speed_error_rad"], state["int_current_error_A_s"], state["current_q_A"]
    iP, iW, iX, iV = state["motor_angle_rad"], state["motor_speed_rad_s"], state["rod_position_m"], state["rod_speed_m_s"]
    iH, iHV = state["housing_position_m"], state["housing_speed_m_s"]
    uX, uD, uDV = inp["position_ref_m"], inp["surface_deflection_rad"], inp["surface_rate_rad_s"]
    # linear forms as (row over states, row over inputs)
    def z():
        return np.zeros(n), np.zeros(nu)

    e_s = z(); e_s[0][iW] = -1.0; e_s[1][uX] = kpp
    if rig.sensors.position_feedback == "resolver":
        e_s[0][iP] = -kpp * r  # the loop sees the nut travel r*phi, not the rod
    else:
        e_s[0][iX] = -kpp
    i_ref = (kps * e_s[0] + kis * np.eye(n)[iS], kps * e_s[1])
    e_c = (i_ref[0] - np.eye(n)[iI], i_ref[1])
    v = (kpc * e_c[0] + kic * np.eye(n)[iC], kpc * e_c[1])
    f_gb = z(); f_gb[0][iP] = kgb * r; f_gb[0][iX] = -kgb; f_gb[0][iW] = dgb * r; f_gb[0][iV] = -dgb
    f = z(); f[0][iH] = ks; f[0][iX] = ks; f[0][iHV] = ds; f[0][iV] = ds; f[1][uD] = -ks * l; f[1][uDV] = -ds * l

    A, B = np.zeros((n, n)), np.zeros((n, nu))
    A[iS], B[iS] = e_s
    A[iC], B[iC] = e_c
    # L*I' = V - R*I - k_t*φ'
    A[iI] = v[0] / L; A[iI, iI] -= R / L; A[iI, iW] -= kt / L; B[iI] = v[1] / L
    A[iP, iW] = 1.0
    A[iW] = (-r * f_gb[0]) / J; A[iW, iI] += 1.5 * kt / J; A[iW, iW] -= b / J; B[iW] = -r * f_gb[1] / J
    # mass-coupled housing and rod
    M = np.array([[mh + mr, mr], [mr, mr]])
    Minv = np.linalg.inv(M)
    gh = (-f[0] - np.eye(n)[iH] * kh - np.eye(n)[iHV] * dh, -f[1])
    gr = (f_gb[0] - f[0], f_gb[1] - f[1])
    A[iH, iHV] = 1.0
    A[iX, iV] = 1.0
    A[iHV] = Minv[0, 0] * gh[0] + Minv[0, 1] * gr[0]
    B[iHV] = Minv[0, 0] * gh[1] + Minv[0, 1] * gr[1]
    A[iV] = Minv[1, 0] * gh[0] + Minv[1, 1] * gr[0]
    B[iV] = Minv[1, 0] * gh[1] + Minv[1, 1] * gr[1]
    C = f[0][None, :]
    D = f[1][None, :]
    return A, B, C, D


def ema_model(rig: RigParameters, build: EmaBuild | None = None, gains: CascadeGains | None = None) -> control.StateSpace:
    """Single EMA with its cascade: inputs (x*_rod [m], δ [rad]), outputs (F [N], x_rod [m])."""
    build = build or EmaBuild.nominal(rig)
    A, B, C, D = _ema_matrices(rig, gains or design_gains(rig), build)
    Cx = np.zeros((1, len(EMA_STATES))); Cx[0, ROD_POSITION] = 1.0
    cols = [EMA_LINEAR_INPUTS.index("position_ref_m"), EMA_LINEAR_INPUTS.index("surface_deflection_rad")]
    return control.ss(A, B[:, cols], np.vstack([C, Cx]), np.vstack([D[:, cols], np.zeros((1, 2))]),
                      inputs=["position_ref_m", "deflection_rad"], outputs=["force_N", "rod_position_m"],
                      states=list(EMA_STATES), name="ema")


def difference_model(rig: RigParameters, gains: CascadeGains | None = None,
                     extra_viscous_N_m_s_per_rad: float = 0.0, speed_output: bool = False) -> control.StateSpace:
    """The 9-state difference model of Eq. 9 with Δδ = 0: input Δx*_rod [m], output ΔF [N] (with
    ``speed_output`` also the rotors' speed difference Δω [rad/s]); ``extra_viscous_N_m_s_per_rad``: a
    viscous term on each motor (:func:`friction_viscous_equivalent_N_m_s_per_rad`)."""
    A, B, C, D = _ema_matrices(rig, gains or design_gains(rig), EmaBuild.nominal(rig), extra_viscous_N_m_s_per_rad)
    cols = [EMA_LINEAR_INPUTS.index("position_ref_m")]
    D, outputs = D[:, cols], ["force_fight_N"]
    if speed_output:
        Cw = np.zeros((1, len(EMA_STATES))); Cw[0, EMA_STATES.index("motor_speed_rad_s")] = 1.0
        C, D, outputs = np.vstack([C, Cw]), np.vstack([D, [[0.0]]]), outputs + ["speed_difference_rad_s"]
    return control.ss(A, B[:, cols], C, D, inputs=["position_difference_m"], outputs=outputs,
                      states=[f"d_{s}" for s in EMA_STATES], name="difference")


def rig_model(rig: RigParameters, builds: dict[str, EmaBuild] | None = None,
              gains: CascadeGains | None = None) -> control.StateSpace:
    """N EMAs on the surface (``rig.ema_count``): inputs (x*_1 .. x*_N [m], T_h [N*m]); outputs F_1 .. F_N [N],
    x_rod1 .. x_rodN [m], δ [rad]. J_s*δ'' = l*Σ F_i - b_s*δ' + T_h."""
    gains = gains or design_gains(rig)
    emas = names.emas(rig.ema_count)
    builds = builds or {e: EmaBuild.nominal(rig) for e in emas}
    l, Js, bs = rig.surface.lever_arm_m, rig.surface.inertia_kg_m2, rig.surface.hinge_damping_N_m_s_per_rad
    mats = [_ema_matrices(rig, gains, builds[e]) for e in emas]
    N, ne = len(emas), len(EMA_STATES)
    uX, uD, uDV = (EMA_LINEAR_INPUTS.index(u) for u in ("position_ref_m", "surface_deflection_rad", "surface_rate_rad_s"))
    n = ne * N + 2
    A, B = np.zeros((n, n)), np.zeros((n, N + 1))
    iD, iDV = ne * N, ne * N + 1
    Cf = np.zeros((N, n)); Df = np.zeros((N, N + 1))
    for k, (Ae, Be, Ce, De) in enumerate(mats):
        s = slice(ne * k, ne * (k + 1))
        A[s, s] = Ae
        A[s, iD] = Be[:, uD]
        A[s, iDV] = Be[:, uDV]
        B[s, k] = Be[:, uX]
        Cf[k, s] = Ce[0]
        Cf[k, iD] = De[0, uD]
        Cf[k, iDV] = De[0, uDV]
    A[iD, iDV] = 1.0
    A[iDV] = l * Cf.sum(axis=0) / Js
    A[iDV, iDV] -= bs / Js
    B[iDV, N] = 1.0 / Js
    Cx = np.zeros((N, n))
    for k in range(N):
        Cx[k, ne * k + ROD_POSITION] = 1.0
    Cd = np.zeros((1, n)); Cd[0, iD] = 1.0
    C = np.vstack([Cf, Cx, Cd])
    D = np.vstack([Df, np.zeros((N + 1, N + 1))])
    return control.ss(A, B, C, D, inputs=[f"{e}_position_ref_m" for e in emas] + ["hinge_moment_N_m"],
                      outputs=[f"{e}_force_N" for e in emas] + [f"{e}_rod_position_m" for e in emas]
                      + ["deflection_rad"], name="rig")


def _pbh_min_singular(A: np.ndarray, M: np.ndarray, right: bool) -> float:
    """Smallest relative singular value of [A - λI, B] (or [A - λI; C]) over the eigenvalues λ of A.

    The Popov-Belevitch-Hautus test; robust where the Kalman rank test fails on badly scaled states
    (amperes, radians and micrometres in one model). A balanced realisation is used.
    """
    from scipy.linalg import matrix_balance  # scipy: loaded only where needed

    Ab, T = matrix_balance(A, permute=False)
    Tinv = np.linalg.inv(T)
    Mb = Tinv @ M if right else M @ T
    worst = np.inf
    for lam in np.linalg.eigvals(Ab):
        X = Ab - lam * np.eye(Ab.shape[0])
        X = np.hstack([X, Mb]) if right else np.vstack([X, Mb])
        sv = np.linalg.svd(X, compute_uv=False)
        worst = min(worst, sv[-1] / sv[0])
    return float(worst)


def is_controllable(sys: control.StateSpace, tol: float = 1e-10) -> bool:
    return _pbh_min_singular(np.asarray(sys.A), np.asarray(sys.B), right=True) > tol


def is_observable(sys: control.StateSpace, tol: float = 1e-10) -> bool:
    return _pbh_min_singular(np.asarray(sys.A), np.asarray(sys.C), right=False) > tol
