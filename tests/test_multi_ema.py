"""N EMAs on one surface: the model built for N, the static force distribution against its closed form,
the force-fight coordinates' loops against the two-EMA difference model, compensation for N."""

import control
import mujoco
import numpy as np
import pytest

from rigsim.controllers.design.feedback import design
from rigsim import Simulator, load_rig, load_scenario, run
from rigsim.model import linear, truth
from rigsim.base.errors import ScenarioError
from rigsim.model.mjcf import EmaBuild, RigIds, build_model
from rigsim.blocks.rig_computer import force_fight_coordinates
from rigsim.simulation.scenario import EmaImperfections

QUIET = ["sensors.noise=false", "sensors.quantization=false"]
LINEAR = QUIET + ["rig.ema.drivetrain.friction=false"]  # against the linear models, which have no dry friction


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_the_model_is_built_for_n_emas_with_every_element_named(n):
    rig = load_rig({"ema_count": n})
    m = build_model(rig)
    assert m.njnt == 1 + 3 * n and m.ntendon == 3 * n and m.nu == n + 2 and m.nsensor == 4 + 4 * n
    for kind, count in ((mujoco.mjtObj.mjOBJ_BODY, m.nbody), (mujoco.mjtObj.mjOBJ_JOINT, m.njnt),
                        (mujoco.mjtObj.mjOBJ_TENDON, m.ntendon), (mujoco.mjtObj.mjOBJ_ACTUATOR, m.nu),
                        (mujoco.mjtObj.mjOBJ_SENSOR, m.nsensor), (mujoco.mjtObj.mjOBJ_GEOM, m.ngeom)):
        names = [mujoco.mj_id2name(m, kind, i) for i in range(count)]
        assert all(names[1 if kind == mujoco.mjtObj.mjOBJ_BODY else 0:]), (kind, names)  # body 0 is the world
        assert len(set(names)) == len(names)
    ids = RigIds.resolve(m)
    assert list(ids.emas) == [f"ema{i + 1}" for i in range(n)]
    # every EMA is the same EMA: equal masses, inertias and attachment stiffnesses
    for e in ids.emas:
        assert m.tendon_stiffness[ids.emas[e].link_tendon] == rig.surface_attachment.stiffness
        assert m.body(f"{e}_rod").mass[0] == rig.ema.rod_mass_kg


def test_the_closed_form_static_distribution_is_eq10_for_two_equal_emas():
    rig = load_rig()
    builds = {e: EmaBuild.nominal(rig) for e in ("ema1", "ema2")}
    imps = {"ema1": EmaImperfections(lvdt_offset_m=20e-6), "ema2": EmaImperfections()}
    f = truth.static_forces_N(0.0, 0.0, imps, builds, rig)
    assert f[0] - f[1] == pytest.approx(-rig.series_stiffness_N_per_m * 20e-6, rel=1e-12)  # Eq. 10
    # no load: the links' moments balance, Σ F_i = 0 but for the hinge geometry's second order in the
    # deflection the mismatch makes (10 µm over the lever arm)
    assert abs(f.sum()) < 1e-6 * abs(f[0])


def test_the_static_force_distribution_of_three_emas_matches_the_closed_form():
    """Three EMAs, unequal offsets and stiffnesses, a clearance and a hinge moment: every EMA's force
    at rest within 0.5 % of F_i = k_i (q_i - s) (module docstring of rigsim.model.truth)."""
    sets = QUIET + ["rig.ema_count=3", "duration_s=1.0", "imperfections.ema1.lvdt_offset_m=20e-6",
                    "imperfections.ema2.structure_stiffness_scale=1.2", "imperfections.ema3.lvdt_offset_m=-15e-6",
                    "imperfections.ema3.surface_stiffness_scale=0.8", "imperfections.ema2.surface_clearance_m=40e-6",
                    "imperfections.ema2.lvdt_offset_m=0.0"]
    sc = load_scenario("uncompensated", sets)
    sc = sc.model_copy(update={"position": _const(0.0), "hinge_moment": _const(900.0)})
    res = run(sc)
    late = res.time_s > 0.8
    sim_f = np.array([np.mean(res.signals[f"ema{i}/force_N"][late]) for i in (1, 2, 3)])
    sim = Simulator(sc)
    f = truth.static_forces_N(0.0, 900.0, sim.imperfections, sim.builds, sim.rig)
    np.testing.assert_allclose(sim_f, f, rtol=5e-3)
    # the force fight (each against the mean of the others) within 0.5 % of its largest value
    z = lambda F: F - (F.sum() - F) / 2  # noqa: E731
    assert np.max(np.abs(z(sim_f) - z(f))) < 5e-3 * np.max(np.abs(z(f)))
    assert f.sum() == pytest.approx(-900.0 / sim.rig.surface.lever_arm_m, rel=1e-6)  # T_h/l at a small deflection


ARMS = {1: [0.13], 2: [0.12, 0.11], 3: [0.125, 0.12, 0.113], 4: [0.12, 0.13, 0.11, 0.125]}


@pytest.mark.parametrize("arms", [False, True], ids=["equal-arms", "unequal-arms"])
@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_the_static_distribution_holds_over_the_whole_stroke_with_the_hinge_geometry(n, arms):
    """N EMAs with unequal LVDT offsets and stiffnesses under a hinge moment, held at strokes across the
    whole range: every EMA's force at rest equals the closed form with the hinge's geometry (the lever
    arm l·cos δ and the links' tilt, rigsim.model.truth.static_forces_N) to 1e-6, where a constant lever
    arm is off by percents at ±40 mm. Each EMA on its own lever arm too (rig.surface.ema_lever_arms_m:
    the rig computer maps the stroke reference through the hinge's kinematics). Without dry friction,
    which leaves the rest anywhere in its band."""
    offsets = (20e-6, -10e-6, 15e-6, -25e-6)
    sets = LINEAR + [f"rig.ema_count={n}", "duration_s=1.0"] + [
        f"imperfections.ema{i + 1}.lvdt_offset_m={offsets[i]}" for i in range(n)]
    sets += [f"rig.surface.ema_lever_arms_m={ARMS[n]}"] if arms else []
    sets += ["imperfections.ema2.structure_stiffness_scale=1.2"] if n >= 2 else []
    sets += ["imperfections.ema3.surface_clearance_m=40e-6"] if n >= 3 else []
    for stroke in (-0.04, 0.02, 0.04):
        sc = load_scenario("uncompensated", sets)
        sc = sc.model_copy(update={"position": _const(stroke), "hinge_moment": _const(1000.0)})
        res = run(sc)
        late = res.time_s > 0.8
        sim_f = np.array([np.mean(res.signals[f"ema{i + 1}/force_N"][late]) for i in range(n)])
        sim = Simulator(sc)
        f = truth.static_forces_N(stroke, 1000.0, sim.imperfections, sim.builds, sim.rig)
        np.testing.assert_allclose(sim_f, f, rtol=1e-6, err_msg=f"stroke {stroke} m")
        flat = -1000.0 / sim.rig.surface.lever_arm_m  # what a constant lever arm gives for the sum
        if abs(stroke) == 0.04 and not arms:
            assert abs(sim_f.sum() - flat) > 0.02 * abs(flat)


def _const(v):
    from rigsim.model.trajectory import Constant

    return Constant(value=v)


def test_each_force_fight_coordinate_of_three_emas_is_the_two_ema_difference_model():
    """A 10 µm correction in coordinate 1 of a triplex (applied per EMA with D through the stepping API):
    z_1 follows the 9-state model of Eq. 9 as ΔF does for two EMAs (same bound as tests/test_linear.py),
    and coordinate 2 stays decoupled."""
    sc = load_scenario("uncompensated", LINEAR + ["rig.ema_count=3", "duration_s=0.6", "imperfections.ema1.lvdt_offset_m=0.0"])
    sc = sc.model_copy(update={"hinge_moment": _const(0.0), "position": _const(0.0)})
    S, D = force_fight_coordinates(3)
    sim = Simulator(sc)
    sim.reset()
    t0, du = 0.05, 10e-6
    n0 = int(round(t0 / sim.context.rig_period_s))
    sim.advance(n0)
    while not sim.done:
        sim.advance(100, correction_m=D[:, 0] * du)
    res = sim.finish()
    t = res.time_s
    F = np.stack([res.signals[f"ema{i}/force_N"] for i in (1, 2, 3)])
    z = S @ F
    G = linear.difference_model(sim.rig)
    model = np.asarray(control.forced_response(G, T=t, U=np.where(t >= t0 + 1e-9, du, 0.0)).outputs).ravel()
    final = control.dcgain(G) * du
    assert np.sqrt(np.mean((z[0] - model) ** 2)) / abs(final) < 0.03
    assert np.max(np.abs(z[1])) < 0.01 * abs(final)
    np.testing.assert_array_equal(res.signals["force_fight/true_N"], z[0])


def test_the_feedback_design_does_not_depend_on_the_number_of_emas():
    """Every force-fight coordinate sees the same plant: the design for two EMAs is the design for N."""
    sc = load_scenario("imperfections", ["controllers.feedback.enabled=true"])
    d2 = design(load_rig(), sc.controllers.feedback)
    for n in (3, 4):
        dn = design(load_rig({"ema_count": n}), sc.controllers.feedback)
        assert (dn.kp_m_per_N, dn.ki_m_per_N_s) == (d2.kp_m_per_N, d2.ki_m_per_N_s)


def test_the_triplex_feedback_compensates_every_ema_and_leaves_the_surface_alone():
    """The shipped triplex, shortened: the PI in both coordinates lowers every EMA's force fight by
    over 90 %, and the corrections sum to zero over the EMAs (the mean commanded position is the
    reference)."""
    results = {}
    for on in (False, True):
        sc = load_scenario("triplex", ["stages=[]", "duration_s=2.0", f"controllers.feedback.enabled={str(on).lower()}"])
        results[on] = run(sc)
    off, on = results[False], results[True]
    for e in ("ema1", "ema2", "ema3"):
        assert on.metrics[f"{e}_force_fight_rms_N"] < 0.1 * off.metrics[f"{e}_force_fight_rms_N"], e
    # the uncompensated run commands the bare reference, the same for every EMA
    mean_cmd = sum(on.signals[f"ema{i}/position_ref_m"] for i in (1, 2, 3)) / 3
    assert np.max(np.abs(mean_cmd - off.signals["ema1/position_ref_m"])) < 1e-12
    assert np.max(np.abs(on.signals["ema1/position_ref_m"] - off.signals["ema1/position_ref_m"])) > 1e-6


def test_one_ema_runs_and_compensation_needs_two():
    r = run(load_scenario("uncompensated", ["rig.ema_count=1", "duration_s=0.1"]))
    assert r.metrics["ema_count"] == 1 and r.metrics["force_fight_rms_N"] == 0.0
    with pytest.raises(ScenarioError, match="at least two EMAs"):
        load_scenario("uncompensated", ["rig.ema_count=1", "controllers.feedback.enabled=true"])
    with pytest.raises(ScenarioError, match="imperfections.ema3.*2 EMAs"):
        load_scenario("uncompensated", ["imperfections.ema3.lvdt_offset_m=1e-5"])


def test_the_static_distribution_on_the_resolver_loop_includes_the_gearbox_and_the_lead_error():
    """The position loop on the resolver: the gearbox's give and the screw's lead error reach the output;
    the closed form with the hinge geometry holds at 40 mm, a structure clearance included."""
    sets = LINEAR + ["duration_s=1.0", "rig.sensors.position_feedback=resolver",
                     "imperfections.ema1.lead_error_per_m=2e-4", "imperfections.ema2.structure_clearance_m=30e-6"]
    sc = load_scenario("uncompensated", sets)
    sc = sc.model_copy(update={"position": _const(0.04), "hinge_moment": _const(-1500.0)})
    res = run(sc)
    late = res.time_s > 0.8
    sim_f = np.array([np.mean(res.signals[f"ema{i}/force_N"][late]) for i in (1, 2)])
    sim = Simulator(sc)
    f = truth.static_forces_N(0.04, -1500.0, sim.imperfections, sim.builds, sim.rig)
    assert abs(f[0] - f[1]) > 100.0
    np.testing.assert_allclose(sim_f, f, rtol=1e-6)


def test_unequal_lever_arms_hold_the_deflection_without_a_force_fight_and_the_truth_follows():
    """Two EMAs on lever arms 12 and 11 cm: the rig computer gives each the stroke of the same deflection
    (rigsim.model.kinematics), so a nominal rig at 40 mm makes no force fight; an LVDT offset's force
    fight is the truth's linearised closed form (the moments Σ g_i·F_i balance, g_i = ds_i/dδ) to 0.2 %,
    where the equal-arm formula is off by percents."""
    from rigsim.model import kinematics

    base = LINEAR + ["duration_s=1.0", "rig.surface.ema_lever_arms_m=[0.12, 0.11]"]
    sc = load_scenario("uncompensated", base + ["imperfections.ema1.lvdt_offset_m=0.0"])
    r = run(sc.model_copy(update={"position": _const(0.04), "hinge_moment": _const(0.0)}))
    rig = r.rig
    d = kinematics.deflection_rad(0.04, rig.surface.lever_arm_m, rig.surface.link_length_m)
    assert _last(r, "ema2/position_ref_m") == pytest.approx(kinematics.stroke_m(d, 0.11, rig.surface.link_length_m),
                                                            rel=1e-12)
    assert _last(r, "ema2/position_ref_m") != pytest.approx(0.04 * 0.11 / 0.12, rel=1e-4)  # not a linear map
    assert abs(_last(r, "force_fight/true_N")) < 1.0
    sc = load_scenario("uncompensated", base + ["imperfections.ema1.lvdt_offset_m=2e-5",
                                                "imperfections.ema2.structure_stiffness_scale=1.3"])
    for stroke in (0.0, -0.04, 0.04):
        r = run(sc.model_copy(update={"position": _const(stroke), "hinge_moment": _const(0.0)}))
        real = _last(r, "force_fight/true_N")
        assert _last(r, "truth/static_force_fight_N") == pytest.approx(real, rel=2e-3)
        k1, k2 = (truth.loop_stiffness_N_per_m(b, r.rig) for b in r.builds.values())
        assert abs(-2e-5 * 2.0 / (1.0 / k1 + 1.0 / k2) - real) > 0.015 * abs(real)


def _last(r, name: str) -> float:
    return float(r.signals[name][-1])


def test_lever_arms_that_do_not_fit_the_rig_are_refused_naming_the_field(tmp_path):
    from conftest import run_cli_in_process

    for arms, says in (("[0.12]", "lists 1 lever arms for 2 EMAs"), ("[0.12, 0.5]", "ema_lever_arms_m[1]")):
        res = run_cli_in_process("run", "uncompensated", "--set", f"rig.surface.ema_lever_arms_m={arms}",
                                 "--out", str(tmp_path / "run"))
        assert res.returncode == 2 and "rig.surface.ema_lever_arms_m" in res.stderr and says in res.stderr, res.stderr
        assert not (tmp_path / "run").exists()
