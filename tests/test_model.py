"""The MJCF model against independent truth: Eq. 10, MuJoCo's own linearisation, tendon laws."""

import math

import mujoco
import numpy as np
import pytest

from rigsim.model import names
from rigsim.blocks.drivetrain import link_force_N
from rigsim.model.mjcf import MJCF_TEMPLATE, EmaBuild, RigIds, build_model
from rigsim.model.params import load_rig

pytestmark = pytest.mark.blocks  # the block tier: kernels and models against closed forms, no simulation


def _by_name(model, objtype, count):
    return {mujoco.mj_id2name(model, objtype, i): i for i in range(count)}


def test_every_mjcf_element_is_named():
    m = build_model(load_rig())
    unnamed = []
    for objtype, count in [(mujoco.mjtObj.mjOBJ_BODY, m.nbody), (mujoco.mjtObj.mjOBJ_JOINT, m.njnt),
                           (mujoco.mjtObj.mjOBJ_GEOM, m.ngeom), (mujoco.mjtObj.mjOBJ_SITE, m.nsite),
                           (mujoco.mjtObj.mjOBJ_TENDON, m.ntendon), (mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu),
                           (mujoco.mjtObj.mjOBJ_SENSOR, m.nsensor), (mujoco.mjtObj.mjOBJ_LIGHT, m.nlight)]:
        start = 1 if objtype == mujoco.mjtObj.mjOBJ_BODY else 0  # body 0 is the world
        unnamed += [(objtype.name, i) for i in range(start, count) if not mujoco.mj_id2name(m, objtype, i)]
    assert unnamed == []
    assert m.njnt == 7 and m.ntendon == 6 and m.nu == 4


def test_template_numbers_equal_default_parameter_set():
    """The MJCF file loads on its own with the default rig's numbers: no drift from the TOML."""
    built = build_model(load_rig())
    raw = mujoco.MjModel.from_xml_path(str(MJCF_TEMPLATE))
    for objtype, count, fields in [
        (mujoco.mjtObj.mjOBJ_BODY, built.nbody, ("body_mass", "body_inertia", "body_pos")),
        (mujoco.mjtObj.mjOBJ_JOINT, built.njnt, ("jnt_range",)),
        (mujoco.mjtObj.mjOBJ_TENDON, built.ntendon, ("tendon_stiffness", "tendon_damping", "tendon_lengthspring")),
        (mujoco.mjtObj.mjOBJ_SITE, built.nsite, ("site_pos",)),
        (mujoco.mjtObj.mjOBJ_ACTUATOR, built.nu, ("actuator_cranklength",)),
    ]:
        ib, ir = _by_name(built, objtype, count), _by_name(raw, objtype, count)
        for field in fields:
            for name, i in ib.items():
                np.testing.assert_allclose(getattr(built, field)[i], getattr(raw, field)[ir[name]], rtol=1e-9,
                                           atol=1e-12, err_msg=f"{field} of {name}")
    for i in range(built.njnt):
        name = built.joint(i).name
        assert built.dof_damping[built.jnt_dofadr[i]] == pytest.approx(raw.dof_damping[raw.joint(name).dofadr[0]])
    ratio = load_rig().ema.drivetrain.ratio_m_per_rad
    for ema in names.EMAS:
        for m in (built, raw):
            t = m.tendon(names.gearbox(ema))
            adr, num = m.tendon_adr[t.id], m.tendon_num[t.id]
            coefs = m.wrap_prm[adr:adr + num]
            assert sorted(coefs) == pytest.approx(sorted([ratio, -1.0]), rel=1e-9)


def _link_force(m, d, ema):
    t = m.tendon(names.surface_link(ema)).id
    lo, hi = m.tendon_lengthspring[t]
    return link_force_N(d.ten_length[t], d.ten_velocity[t], m.tendon_stiffness[t], m.tendon_damping[t], lo, hi)


def test_static_force_fight_equals_series_stiffness_eq10():
    """Imposed rod-position mismatch, surface free: ΔF = k_s*k_h/(k_s+k_h)*Δx within 0.5 %.

    The rods (and motors, gearbox unloaded) are held at x ± Δx/2; the free DOFs (deflection and both
    housings) are brought to MuJoCo's own static equilibrium (zero passive force) by Newton iteration.
    """
    rig = load_rig()
    m = build_model(rig)
    d = mujoco.MjData(m)
    ids = RigIds.resolve(m)
    dx = 40e-6
    r = rig.ema.drivetrain.ratio_m_per_rad
    for ema, x in (("ema1", 0.01 + dx / 2), ("ema2", 0.01 - dx / 2)):
        e = ids.emas[ema]
        d.qpos[e.rod_qpos] = x
        d.qpos[e.motor_qpos] = x / r
    free_q = [ids.hinge_qpos] + [ids.emas[e].housing_qpos for e in names.EMAS]
    free_v = [ids.hinge_dof] + [ids.emas[e].housing_dof for e in names.EMAS]

    def residual(q):
        d.qpos[free_q] = q
        mujoco.mj_forward(m, d)
        return d.qfrc_passive[free_v].copy()

    q = d.qpos[free_q].copy()
    for _ in range(10):
        f0 = residual(q)
        J = np.column_stack([(residual(q + h) - f0) / 1e-9 for h in np.eye(3) * 1e-9])
        q = q - np.linalg.solve(J, f0)
    assert np.max(np.abs(residual(q))) < 1e-3  # N, N*m: at equilibrium
    f1, f2 = _link_force(m, d, "ema1"), _link_force(m, d, "ema2")
    assert f1 - f2 == pytest.approx(rig.series_stiffness_N_per_m * dx, rel=5e-3)
    assert f1 + f2 == pytest.approx(0.0, abs=1e-3 * abs(f1 - f2))  # no external load: pure force fight


def analytic_mechanics(rig, builds=None):
    """M, D, K of the rig's 7 DOFs (delta, then per EMA x_h, phi, x_rod), linearised at rest (Eq. 4, 6-7).

    Kinetic energy: J_s*δ'^2/2 + Σ [m_h*x_h'^2 + J_rot*φ'^2 + m_rod*(x_h' + x_rod')^2]/2 (the rod rides on
    the housing). Springs: k_h*x_h^2/2, k_GB*(r*φ - x_rod)^2/2, k_s*(x_h + x_rod - l*δ)^2/2.
    """
    builds = builds or {e: EmaBuild.nominal(rig) for e in names.EMAS}
    n = 7
    M, D, K = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    l, r = rig.surface.lever_arm_m, rig.ema.drivetrain.ratio_m_per_rad
    M[0, 0] = rig.surface.inertia_kg_m2
    D[0, 0] = rig.surface.hinge_damping_N_m_s_per_rad
    for k, ema in enumerate(names.EMAS):
        b = builds[ema]
        h, p, x = 1 + 3 * k, 2 + 3 * k, 3 + 3 * k
        mh, mr = rig.ema.housing_mass_kg, rig.ema.rod_mass_kg
        M[h, h] += mh + mr
        M[h, x] += mr
        M[x, h] += mr
        M[x, x] += mr
        M[p, p] += b.rotor_inertia_kg_m2
        D[p, p] += rig.ema.motor.viscous_friction_N_m_s_per_rad
        for vec, kk, dd in (
            ({h: 1.0}, b.structure_stiffness_N_per_m, rig.structure_attachment.damping_N_s_per_m),
            ({p: r, x: -1.0}, b.gearbox_stiffness_N_per_m, rig.ema.drivetrain.damping_N_s_per_m),
            ({h: 1.0, x: 1.0, 0: -l}, b.surface_stiffness_N_per_m, rig.surface_attachment.damping_N_s_per_m),
        ):
            g = np.zeros(n)
            for i, v in vec.items():
                g[i] = v
            K += kk * np.outer(g, g)
            D += dd * np.outer(g, g)
    return M, D, K


def test_mujoco_linearisation_matches_analytic_mechanics():
    """mjd_transitionFD of the MJCF against Eq. 4 + 6-7 (with rod mass): eigenvalues within 1 %
    (without the drivetrain's dry friction, which the analytic mechanics leave out)."""
    rig = load_rig({"ema": {"drivetrain": {"friction": False}}})
    dt = 1e-6  # a tiny step so that the discrete map's eigenvalues are exp(λ·dt) to < 1e-4
    m = build_model(rig, physics_step_s=dt)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    nx = 2 * m.nv + m.na
    A = np.zeros((nx, nx))
    mujoco.mjd_transitionFD(m, d, 1e-8, True, A, None, None, None)
    lam_mj = np.log(np.linalg.eigvals(A).astype(complex)) / dt

    M, D, K = analytic_mechanics(rig)
    # MuJoCo's dof order is delta, x_h1, phi1, x_rod1, x_h2, ...: check it is the one assumed above
    assert [m.joint(i).name for i in range(m.njnt)] == [
        names.SURFACE_HINGE, "ema1_housing_slide", "ema1_motor", "ema1_rod_slide",
        "ema2_housing_slide", "ema2_motor", "ema2_rod_slide"]
    Minv = np.linalg.inv(M)
    Ac = np.block([[np.zeros((7, 7)), np.eye(7)], [-Minv @ K, -Minv @ D]])
    lam_an = np.linalg.eigvals(Ac)

    def oscillatory(lam):
        lam = lam[lam.imag > 1.0]  # one of each conjugate pair, skip the rigid-body (position) mode
        return np.sort(np.abs(lam))

    w_mj, w_an = oscillatory(lam_mj), oscillatory(lam_an)
    assert len(w_an) == 6  # 7 DOFs, one rigid-body mode (surface + rods + motors move together)
    np.testing.assert_allclose(w_mj, w_an, rtol=1e-2)
    # the highest mode is the one the physics step must resolve: document it stays near 1.4 kHz
    assert 1000 < w_an.max() / (2 * math.pi) < 2000


def test_clearance_joint_is_a_dead_band_with_slope_k_s():
    rig = load_rig()
    c = 100e-6
    builds = {e: EmaBuild.nominal(rig) for e in names.EMAS}
    builds["ema1"] = EmaBuild(**{**builds["ema1"].__dict__, "surface_clearance_m": c})
    m = build_model(rig, builds)
    d = mujoco.MjData(m)
    ids = RigIds.resolve(m).emas["ema1"]
    k_s = rig.surface_attachment.stiffness
    xs = np.linspace(-2 * c, 2 * c, 81)
    forces, passive = [], []
    for x in xs:
        d.qpos[:] = 0
        d.qvel[:] = 0
        d.qpos[ids.rod_qpos] = x
        d.qpos[ids.motor_qpos] = x / rig.ema.drivetrain.ratio_m_per_rad  # gearbox unloaded
        mujoco.mj_forward(m, d)
        forces.append(_link_force(m, d, "ema1"))
        # MuJoCo's own passive force on the rod: -(compression force) along the rod axis
        passive.append(-d.qfrc_passive[ids.rod_dof])
    forces, passive = np.array(forces), np.array(passive)
    np.testing.assert_allclose(forces, passive, atol=1e-6 * k_s * c)  # load cell == MuJoCo's passive force
    inside = np.abs(xs) < c / 2 - 1e-9
    assert np.all(forces[inside] == 0.0)
    outside = xs > c / 2 + 1e-9
    slope = np.polyfit(xs[outside], forces[outside], 1)[0]
    assert slope == pytest.approx(k_s, rel=1e-3)
    outside = xs < -c / 2 - 1e-9
    assert np.polyfit(xs[outside], forces[outside], 1)[0] == pytest.approx(k_s, rel=1e-3)


def test_load_actuators_apply_the_demanded_hinge_moment_at_any_deflection():
    """Slider-crank moment arm varies; dividing by data.actuator_moment gives the demanded moment."""
    rig = load_rig()
    m = build_model(rig)
    d = mujoco.MjData(m)
    ids = RigIds.resolve(m)
    arms = []
    for deg in (-25, 0, 25):
        d.qpos[:] = 0
        d.qpos[ids.hinge_qpos] = math.radians(deg)
        mujoco.mj_forward(m, d)
        from rigsim.model.mjcf import moment_arms

        arm = moment_arms(m, d, ids.load_actuators, ids.hinge_dof)
        arms.append(arm[0])
        d.ctrl[list(ids.load_ctrl)] = 0.5 * 1000.0 / arm
        mujoco.mj_forward(m, d)
        assert d.qfrc_actuator[ids.hinge_dof] == pytest.approx(1000.0, rel=1e-9)
    assert abs(arms[0]) < abs(arms[1]) and abs(arms[2]) < abs(arms[1])  # shorter away from neutral
