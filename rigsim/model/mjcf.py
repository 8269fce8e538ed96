"""Builds the MuJoCo model of the rig from the MJCF template and a parameter set.

The template ``models/aileron_rig.xml`` holds the structure, names and geometry; this module
writes every physical number of a :class:`~rigsim.model.params.RigParameters` (and the per-EMA
deviations of :class:`EmaBuild`) into it through ``mujoco.MjSpec``, so the MJCF and the linear
design models read the same values. :class:`RigIds` resolves every id the hot loop needs, once.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

from rigsim.model import names
from rigsim.model.params import RigParameters

MJCF_TEMPLATE = Path(str(resources.files("rigsim.models") / "aileron_rig.xml"))

# y positions of the horns on the shaft [m], spread evenly over +-0.3 m (the template's two EMAs); geometry
# only: the shaft is rigid, so where a horn sits changes nothing in the dynamics
EMA_SPAN_M = 0.3


NOSLIP_ITERATIONS = 10


def ema_y_positions_m(n_ema: int) -> dict[str, float]:
    ys = [0.0] if n_ema == 1 else [-EMA_SPAN_M + 2.0 * EMA_SPAN_M * i / (n_ema - 1) for i in range(n_ema)]
    return dict(zip(names.emas(n_ema), ys))


# the attributes that make a copy of an element (the template's EMA 1 is the prototype of EMA 3 and 4)
_BODY = ("pos", "quat", "mass", "inertia", "ipos", "iquat", "explicitinertial")
_JOINT = ("type", "axis", "pos", "range", "limited", "damping", "stiffness", "solref_limit", "solimp_limit",
          "armature", "frictionloss")
_GEOM = ("type", "fromto", "size", "pos", "quat", "rgba", "contype", "conaffinity")
_SITE = ("pos", "quat", "size")
_ACTUATOR = ("trntype", "gear", "dyntype", "dynprm", "gaintype", "gainprm", "biastype", "biasprm", "ctrllimited",
             "ctrlrange", "forcelimited", "forcerange")


def _copy(src, dst, attrs) -> None:
    for a in attrs:
        setattr(dst, a, getattr(src, a))


def _copy_body(spec, src, parent, old: str, new: str) -> None:
    """A copy of body ``src`` (its joints, geoms, sites and child bodies) under ``parent``, names old -> new."""
    body = parent.add_body(name=src.name.replace(old, new))
    _copy(src, body, _BODY)
    for j in src.joints:
        _copy(j, body.add_joint(name=j.name.replace(old, new)), _JOINT)
    for g in src.geoms:
        _copy(g, body.add_geom(name=g.name.replace(old, new)), _GEOM)
    for s in src.sites:
        _copy(s, body.add_site(name=s.name.replace(old, new)), _SITE)
    for child in src.bodies:
        _copy_body(spec, child, body, old, new)


def _add_ema(spec: mujoco.MjSpec, new: str, proto: str = "ema1") -> None:
    """EMA ``new``: a copy of the template's ``proto`` (bodies, horn, tendons, motor, sensors)."""
    surface = spec.body(names.SURFACE_BODY)
    _copy(spec.geom(f"{proto}_horn"), surface.add_geom(name=f"{new}_horn"), _GEOM)
    _copy(spec.site(names.horn_pin(proto)), surface.add_site(name=names.horn_pin(new)), _SITE)
    _copy_body(spec, spec.body(names.housing_body(proto)), spec.worldbody, proto, new)
    t = spec.add_tendon(name=names.structure_spring(new))
    t.wrap_joint(names.housing_slide(new), 1.0)
    t = spec.add_tendon(name=names.gearbox(new))  # coefficients written by build_spec
    t.wrap_joint(names.motor_joint(new), 1.0)
    t.wrap_joint(names.rod_slide(new), -1.0)
    old_link = spec.tendon(names.surface_link(proto))
    t = spec.add_tendon(name=names.surface_link(new))
    t.wrap_site(names.rod_end(new))
    t.wrap_site(names.horn_pin(new))
    t.rgba, t.width = list(old_link.rgba), old_link.width
    a = spec.add_actuator(name=names.motor_actuator(new), target=names.motor_joint(new))
    _copy(spec.actuator(names.motor_actuator(proto)), a, _ACTUATOR)
    for kind, suffix, target in ((mujoco.mjtSensor.mjSENS_JOINTPOS, "rod_position", names.rod_slide(new)),
                                 (mujoco.mjtSensor.mjSENS_JOINTPOS, "housing_position", names.housing_slide(new)),
                                 (mujoco.mjtSensor.mjSENS_JOINTVEL, "motor_speed", names.motor_joint(new))):
        spec.add_sensor(name=f"{new}_{suffix}", type=kind, objtype=mujoco.mjtObj.mjOBJ_JOINT, objname=target)
    spec.add_sensor(name=f"{new}_surface_link_length", type=mujoco.mjtSensor.mjSENS_TENDONPOS,
                    objtype=mujoco.mjtObj.mjOBJ_TENDON, objname=names.surface_link(new))


def _remove_ema(spec: mujoco.MjSpec, ema: str) -> None:
    for s in [s for s in spec.sensors if s.name.startswith(f"{ema}_")]:
        spec.delete(s)
    spec.delete(spec.actuator(names.motor_actuator(ema)))
    for t in (names.structure_spring(ema), names.gearbox(ema), names.surface_link(ema)):
        spec.delete(spec.tendon(t))
    spec.delete(spec.body(names.housing_body(ema)))
    spec.delete(spec.geom(f"{ema}_horn"))
    spec.delete(spec.site(names.horn_pin(ema)))


@dataclass(frozen=True)
class EmaBuild:
    """Per-EMA mechanical values as built into the model (nominal x mismatch, plus clearances).

    All stiffnesses in N/m, dampings in N*s/m, clearances [m] are the full width of the dead band.
    """

    structure_stiffness_N_per_m: float
    surface_stiffness_N_per_m: float
    gearbox_stiffness_N_per_m: float
    rotor_inertia_kg_m2: float
    structure_clearance_m: float = 0.0
    surface_clearance_m: float = 0.0
    lever_arm_m: float | None = None  # its horn's lever arm [m] (None: the rig's surface.lever_arm_m)

    @classmethod
    def nominal(cls, rig: RigParameters) -> "EmaBuild":
        return cls(
            structure_stiffness_N_per_m=rig.structure_attachment.stiffness,
            surface_stiffness_N_per_m=rig.surface_attachment.stiffness,
            gearbox_stiffness_N_per_m=rig.ema.drivetrain.stiffness_N_per_m,
            rotor_inertia_kg_m2=rig.ema.motor.rotor_inertia_kg_m2,
        )

    def lever_arm_on(self, rig: RigParameters) -> float:
        """Its horn's lever arm [m] on ``rig`` (the rig's ``surface.lever_arm_m`` when it has none of its own)."""
        return self.lever_arm_m or rig.surface.lever_arm_m

    @property
    def series_stiffness_N_per_m(self) -> float:
        ks, kh = self.surface_stiffness_N_per_m, self.structure_stiffness_N_per_m
        return ks * kh / (ks + kh)


def load_template() -> mujoco.MjSpec:
    return mujoco.MjSpec.from_file(str(MJCF_TEMPLATE))


def build_spec(rig: RigParameters, emas: dict[str, EmaBuild] | None = None,
               physics_step_s: float | None = None) -> mujoco.MjSpec:
    """The MjSpec of the rig with ``rig.ema_count`` EMAs and all physical values written from ``rig``
    and ``emas``. The template holds two EMAs; EMA 3 and 4 are copies of its EMA 1, a single EMA
    drops its EMA 2."""
    ema_names = names.emas(rig.ema_count)
    emas = emas or {e: EmaBuild.nominal(rig) for e in ema_names}
    if tuple(emas) != ema_names:
        raise ValueError(f"build_spec: EMA builds for {tuple(emas)}, the rig has {ema_names}")
    spec = load_template()
    for e in names.EMAS[len(ema_names):]:
        _remove_ema(spec, e)
    for e in ema_names[len(names.EMAS):]:
        _add_ema(spec, e)
    y_of = ema_y_positions_m(len(ema_names))
    spec.option.timestep = physics_step_s if physics_step_s is not None else rig.rates.physics_step_s
    # MuJoCo's friction loss is a soft constraint that creeps under a held load (visibly, at a load well
    # inside the level); its noslip post-solver holds it exactly (tests/test_friction.py)
    spec.option.noslip_iterations = NOSLIP_ITERATIONS if rig.ema.drivetrain.friction else 0
    surface = spec.body(names.SURFACE_BODY)
    js = rig.surface.inertia_kg_m2
    surface.mass = rig.surface.mass_kg
    surface.inertia = [js / 2.0, js, js / 2.0]  # thin disk about y: I_y = J_s, I_x = I_z = J_s/2
    spec.joint(names.SURFACE_HINGE).damping[0] = rig.surface.hinge_damping_N_m_s_per_rad
    for ema in ema_names:
        _write_ema_bodies(spec, rig, ema, emas[ema], y_of[ema])
        _write_ema_springs(spec, rig, ema, emas[ema])
    _write_loads(spec, rig)
    return spec


FRICTION_TIME_CONSTANT_STEPS = 2.0  # the motor joints' friction-loss time constant, in physics steps


def _write_ema_bodies(spec: mujoco.MjSpec, rig: RigParameters, ema: str, b: EmaBuild, y: float) -> None:
    """EMA ``ema``'s horn, housing, rotor and rod at lateral position ``y`` [m]: masses, inertias, stroke,
    the motor's viscous and dry friction."""
    l, link, ema_p = b.lever_arm_on(rig), rig.surface.link_length_m, rig.ema
    spec.site(names.horn_pin(ema)).pos = [0.0, y, l]
    spec.geom(f"{ema}_horn").fromto = [0.0, y, 0.0, 0.0, y, l]
    housing = spec.body(names.housing_body(ema))
    rod = spec.body(names.rod_body(ema))
    # rod end at x = -link at zero stroke; housing offset keeps the template's rod length
    housing.pos = [-link - rod.pos[0], y, l]
    housing.mass = ema_p.housing_mass_kg - ema_p.rotor_mass_kg
    rotor = spec.body(names.rotor_body(ema))
    rotor.mass = ema_p.rotor_mass_kg
    rotor.inertia = [b.rotor_inertia_kg_m2, b.rotor_inertia_kg_m2 / 2.0, b.rotor_inertia_kg_m2 / 2.0]
    rod.mass = ema_p.rod_mass_kg
    spec.joint(names.rod_slide(ema)).range = [-ema_p.stroke_limit_m, ema_p.stroke_limit_m]
    spec.joint(names.motor_joint(ema)).damping[0] = ema_p.motor.viscous_friction_N_m_s_per_rad
    # the drivetrain's dry friction at rest (the rig loop sets its level every step from the load)
    spec.joint(names.motor_joint(ema)).frictionloss = (ema_p.drivetrain.coulomb_torque_N_m
                                                       if ema_p.drivetrain.friction else 0.0)
    # MuJoCo's friction loss is a soft constraint: with its default time constant (0.02 s) the no-slip
    # pass brakes a sliding rotor at the reference deceleration -2ω/(d·τ) instead of stopping it, and
    # for some milliseconds after a reversal the torque pushes along the motion (it creates energy).
    # Two physics steps, the stiffest MuJoCo allows, make it Coulomb: the friction opposes the
    # motion on every step (tests/test_friction.py)
    spec.joint(names.motor_joint(ema)).solref_friction = [FRICTION_TIME_CONSTANT_STEPS * spec.option.timestep, 1.0]


def _write_ema_springs(spec: mujoco.MjSpec, rig: RigParameters, ema: str, b: EmaBuild) -> None:
    """EMA ``ema``'s three springs as tendons: the structure attachment, the gearbox (motor angle to rod
    through the ratio r) and the surface link, each with its stiffness, damping and clearance dead band."""
    link, ema_p = rig.surface.link_length_m, rig.ema
    t = spec.tendon(names.structure_spring(ema))
    t.stiffness[0] = b.structure_stiffness_N_per_m
    t.damping[0] = rig.structure_attachment.damping_N_s_per_m
    t.springlength = [-b.structure_clearance_m / 2.0, b.structure_clearance_m / 2.0]

    # MjsWrap.coef is read-only: the gearbox tendon is rebuilt with the ratio r as coefficient
    old = spec.tendon(names.gearbox(ema))
    rgba, width = list(old.rgba), old.width
    spec.delete(old)
    t = spec.add_tendon(name=names.gearbox(ema))
    t.wrap_joint(names.motor_joint(ema), ema_p.drivetrain.ratio_m_per_rad)
    t.wrap_joint(names.rod_slide(ema), -1.0)
    t.rgba, t.width = rgba, width
    t.stiffness[0] = b.gearbox_stiffness_N_per_m
    t.damping[0] = ema_p.drivetrain.damping_N_s_per_m
    t.springlength = [0.0, 0.0]

    t = spec.tendon(names.surface_link(ema))
    t.stiffness[0] = b.surface_stiffness_N_per_m
    t.damping[0] = rig.surface_attachment.damping_N_s_per_m
    t.springlength = [link - b.surface_clearance_m / 2.0, link + b.surface_clearance_m / 2.0]


def _write_loads(spec: mujoco.MjSpec, rig: RigParameters) -> None:
    """The two hydraulic load cylinders' crank levers and connecting rods."""
    ll = rig.load.lever_arm_m
    for load, y in zip(names.LOADS, (-0.1, 0.1)):
        spec.site(names.crank_pin(load)).pos = [0.0, y, -ll]
        spec.geom(f"{load}_lever").fromto = [0.0, y, 0.0, 0.0, y, -ll]
        spec.site(names.cylinder_base(load)).pos = [-rig.load.connecting_rod_m, y, -ll]
        spec.actuator(names.load_actuator(load)).cranklength = rig.load.connecting_rod_m


def build_model(rig: RigParameters, emas: dict[str, EmaBuild] | None = None,
                physics_step_s: float | None = None) -> mujoco.MjModel:
    return build_spec(rig, emas, physics_step_s).compile()


@dataclass(frozen=True)
class EmaIds:
    housing_qpos: int
    housing_dof: int
    motor_qpos: int
    motor_dof: int
    rod_qpos: int
    rod_dof: int
    structure_tendon: int
    gearbox_tendon: int
    link_tendon: int
    motor_ctrl: int


@dataclass(frozen=True)
class RigIds:
    """Every index the hot loop needs, resolved once from the names."""

    hinge_qpos: int
    hinge_dof: int
    emas: dict[str, EmaIds]
    load_ctrl: tuple[int, ...]
    load_actuators: tuple[int, ...]

    @classmethod
    def resolve(cls, model: mujoco.MjModel) -> "RigIds":
        def jnt(name):
            j = model.joint(name)
            return int(j.qposadr[0]), int(j.dofadr[0])

        hq, hd = jnt(names.SURFACE_HINGE)
        emas = {}
        n = sum(1 for j in range(model.njnt) if (model.joint(j).name or "").endswith("_rod_slide"))
        for ema in names.emas(n):
            xq, xd = jnt(names.housing_slide(ema))
            mq, md = jnt(names.motor_joint(ema))
            rq, rd = jnt(names.rod_slide(ema))
            act = model.actuator(names.motor_actuator(ema)).id
            emas[ema] = EmaIds(xq, xd, mq, md, rq, rd,
                               model.tendon(names.structure_spring(ema)).id,
                               model.tendon(names.gearbox(ema)).id,
                               model.tendon(names.surface_link(ema)).id,
                               int(model.actuator_ctrladr[act]))
        load_acts = tuple(model.actuator(names.load_actuator(load)).id for load in names.LOADS)
        return cls(hq, hd, emas,
                   load_ctrl=tuple(int(model.actuator_ctrladr[a]) for a in load_acts),
                   load_actuators=load_acts)


def moment_arms(model: mujoco.MjModel, data: mujoco.MjData, actuators: tuple[int, ...], dof: int) -> np.ndarray:
    """Current moment arm [m] of each actuator about ``dof`` (sparse actuator_moment)."""
    out = np.zeros(len(actuators))
    for k, a in enumerate(actuators):
        adr, nnz = data.moment_rowadr[a], data.moment_rownnz[a]
        for j in range(adr, adr + nnz):
            if data.moment_colind[j] == dof:
                out[k] = data.actuator_moment[j]
    return out
