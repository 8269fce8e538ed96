"""Builds the MuJoCo model of the rig from the MJCF template and a parameter set.

The template ``models/aileron_rig.xml`` holds the structure, names and geometry; this module
writes every physical number of a :class:`~rigsim.params.RigParameters` (and the per-EMA
deviations of :class:`EmaBuild`) into it through ``mujoco.MjSpec``, so the MJCF and the linear
design models read the same values. :class:`RigIds` resolves every id the hot loop needs, once.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from . import names
from .params import RigParameters

REPO_ROOT = Path(__file__).resolve().parent.parent
MJCF_TEMPLATE = REPO_ROOT / "models" / "aileron_rig.xml"

# y positions of the horns and the load levers on the shaft [m] (geometry only: the shaft is rigid)
_EMA_Y_M = {"ema1": -0.3, "ema2": 0.3}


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

    @classmethod
    def nominal(cls, rig: RigParameters) -> "EmaBuild":
        return cls(
            structure_stiffness_N_per_m=rig.structure_attachment.stiffness,
            surface_stiffness_N_per_m=rig.surface_attachment.stiffness,
            gearbox_stiffness_N_per_m=rig.ema.drivetrain.stiffness_N_per_m,
            rotor_inertia_kg_m2=rig.ema.motor.rotor_inertia_kg_m2,
        )

    @property
    def series_stiffness_N_per_m(self) -> float:
        ks, kh = self.surface_stiffness_N_per_m, self.structure_stiffness_N_per_m
        return ks * kh / (ks + kh)


def load_template() -> mujoco.MjSpec:
    return mujoco.MjSpec.from_file(str(MJCF_TEMPLATE))


def build_spec(rig: RigParameters, emas: dict[str, EmaBuild] | None = None,
               physics_step_s: float | None = None) -> mujoco.MjSpec:
    """The MjSpec of the rig with all physical values written from ``rig`` and ``emas``."""
    emas = emas or {e: EmaBuild.nominal(rig) for e in names.EMAS}
    spec = load_template()
    spec.option.timestep = physics_step_s if physics_step_s is not None else rig.rates.physics_step_s
    l = rig.surface.lever_arm_m
    link = rig.surface.link_length_m
    ema_p = rig.ema

    surface = spec.body(names.SURFACE_BODY)
    js = rig.surface.inertia_kg_m2
    surface.mass = rig.surface.mass_kg
    surface.inertia = [js / 2.0, js, js / 2.0]  # thin disk about y: I_y = J_s, I_x = I_z = J_s/2
    spec.joint(names.SURFACE_HINGE).damping[0] = rig.surface.hinge_damping_N_m_s_per_rad

    for ema in names.EMAS:
        b = emas[ema]
        y = _EMA_Y_M[ema]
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


    ll = rig.load.lever_arm_m
    for load, y in zip(names.LOADS, (-0.1, 0.1)):
        spec.site(names.crank_pin(load)).pos = [0.0, y, -ll]
        spec.geom(f"{load}_lever").fromto = [0.0, y, 0.0, 0.0, y, -ll]
        spec.site(names.cylinder_base(load)).pos = [-rig.load.connecting_rod_m, y, -ll]
        spec.actuator(names.load_actuator(load)).cranklength = rig.load.connecting_rod_m
    return spec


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
        for ema in names.EMAS:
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
