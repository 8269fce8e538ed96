"""The rig's 3D scene, from its MJCF: each body's geometry, and each body's pose from logged signals.

One source for every 3D view of a run: the Rerun viewer (:mod:`rigsim.outputs.viewer`) and the Foxglove
schemas in the MCAP log (:mod:`rigsim.outputs.mcaplog`: ``foxglove.SceneUpdate`` + ``foxglove.FrameTransforms``)
draw the same bodies at the same poses.

Poses come from MuJoCo's own kinematics (``mj_kinematics``) at logged joint positions: the surface's
hinge angle, each EMA's rod position (and the motor angle it implies through the screw), and each
housing's displacement on its attachment spring multiplied by ``exaggeration`` (micrometres would not
be visible at the rig's scale). The load in each surface link is an arrow at the rod end along the
actuator axis, ``ARROW_M_PER_N`` long per newton, red in compression, blue in tension.

A run with faults or monitors also marks each EMA's health (:data:`STATUS_COLORS`): a sphere above its
rod end, green while healthy, amber while a fault acts on it (the simulator's ground truth), grey once
the rig computer has passivated it.

Each EMA's housing and its horn on the surface are drawn in the EMA's colour
(:data:`rigsim.outputs.palette.EMA_RGB`, the plots' and figures' colour of that EMA), whatever the MJCF's
``rgba``; the rest keeps the MJCF's colours.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from rigsim.model import names
from rigsim.outputs.palette import ema_rgb

HOUSING_EXAGGERATION = 1000.0
FRAME_RATE_HZ = 30.0  # 3D poses per simulated second (video rate: the motion, not every sample)
ARROW_M_PER_N = 1.0e-5  # 0.1 m per 10 kN
WORLD_FRAME = "world"
# an EMA's health marker: healthy, a fault acting (ground truth), passivated by the rig computer (0..1 RGB)
STATUS_HEALTHY, STATUS_FAULTY, STATUS_PASSIVATED = range(3)
STATUS_COLORS = {STATUS_HEALTHY: (0.16, 0.63, 0.35), STATUS_FAULTY: (0.95, 0.65, 0.0),
                 STATUS_PASSIVATED: (0.5, 0.5, 0.5)}
STATUS_RADIUS_M = 0.02
STATUS_LIFT_M = 0.08  # the marker sits this far above the rod end (z up)

_KINDS = {mujoco.mjtGeom.mjGEOM_BOX: "box", mujoco.mjtGeom.mjGEOM_CYLINDER: "cylinder",
          mujoco.mjtGeom.mjGEOM_CAPSULE: "capsule", mujoco.mjtGeom.mjGEOM_SPHERE: "sphere"}


@dataclass(frozen=True)
class Geom:
    """One drawable geom, in its body's frame. ``size`` is MuJoCo's: box half sizes; cylinder and
    capsule (radius, half length along z); sphere (radius,)."""

    body: str
    name: str
    kind: str  # box | cylinder | capsule | sphere
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]
    rgba: tuple[float, float, float, float]  # 0..1


def model_emas(m: mujoco.MjModel) -> list[str]:
    """The EMAs of a rig model (their rod slides, ``names.rod_slide``), in order."""
    suffix = names.rod_slide("")
    found = [m.joint(j).name[: -len(suffix)] for j in range(m.njnt) if m.joint(j).name.endswith(suffix)]
    return sorted(found, key=names.ema_number)


class RigScene:
    """Bodies, geometry and poses of a rig model (the MJCF a run simulated)."""

    def __init__(self, model_xml: str, exaggeration: float = HOUSING_EXAGGERATION):
        self.model = m = mujoco.MjModel.from_xml_string(model_xml)
        self.data = mujoco.MjData(m)
        self.exaggeration = exaggeration
        self.bodies = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}" for b in range(m.nbody)]
        self.bodies[0] = WORLD_FRAME  # MuJoCo's world body is the scene's fixed frame

        def qadr(name):
            return int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)])

        self.emas = model_emas(m)
        self._hinge = qadr(names.SURFACE_HINGE)
        self._q = {e: (qadr(names.housing_slide(e)), qadr(names.motor_joint(e)), qadr(names.rod_slide(e)))
                   for e in self.emas}
        self._rod_end = {e: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, names.rod_end(e)) for e in self.emas}
        self._rod_body = {e: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, names.rod_body(e)) for e in self.emas}
        # rod metres per motor radian (the gearbox tendon's coefficient), to turn the rotors with the rods
        self._ratio = 1.0
        t = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, names.gearbox(self.emas[0])) if self.emas else -1
        if t >= 0:
            self._ratio = abs(float(m.wrap_prm[int(m.tendon_adr[t])]))

    def ema_colour_geoms(self) -> dict[str, str]:
        """{geom name: EMA} of the geoms drawn in their EMA's colour: its housing's own and its horn."""
        m, out = self.model, {}
        for e in self.emas:
            housing = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, names.housing_body(e))
            for g in range(m.ngeom):
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
                if name and (int(m.geom_bodyid[g]) == housing or name == f"{e}_horn"):
                    out[name] = e
        return out

    def geoms(self) -> list[Geom]:
        m = self.model
        ema_of = self.ema_colour_geoms()
        out = []
        for g in range(m.ngeom):
            kind = _KINDS.get(int(m.geom_type[g]))
            if kind is None:  # planes, meshes: not in this rig
                continue
            n = {"box": 3, "cylinder": 2, "capsule": 2, "sphere": 1}[kind]
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
            rgba = tuple(float(v) for v in m.geom_rgba[g])
            if name in ema_of:  # the EMA's colour, opaque
                rgba = tuple(c / 255.0 for c in ema_rgb(names.ema_number(ema_of[name]))) + (1.0,)
            out.append(Geom(body=self.bodies[int(m.geom_bodyid[g])], name=name, kind=kind,
                            size=tuple(float(v) for v in m.geom_size[g][:n]),
                            pos=tuple(float(v) for v in m.geom_pos[g]),
                            quat_wxyz=tuple(float(v) for v in m.geom_quat[g]), rgba=rgba))
        return out

    @staticmethod
    def frame_rows(t: np.ndarray, last_frame_t: float) -> tuple[list[int], float]:
        """The rows of ``t`` at which a frame is due (``FRAME_RATE_HZ``) after ``last_frame_t``; and the new last."""
        frames, t = [], np.asarray(t)
        j = int(np.searchsorted(t, last_frame_t + 1.0 / FRAME_RATE_HZ - 1e-9))  # a search per frame, not per row
        while j < len(t):
            frames.append(j)
            last_frame_t = float(t[j])
            j = int(np.searchsorted(t, last_frame_t + 1.0 / FRAME_RATE_HZ - 1e-9, side="left"))
        return frames, last_frame_t

    def poses(self, signals: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Poses at each sample of ``signals`` (name -> 1D array of equal length): ``pos`` (n, bodies, 3)
        and ``quat_wxyz`` (n, bodies, 4) in the world frame, and per EMA ``arrow_origin/EMA``,
        ``arrow_vector/EMA`` (n, 3) [m] and ``arrow_compression/EMA`` (n,) bool; with the health signals
        (``EMA/fault/active``, ``EMA/monitor/passivated``) ``status/EMA`` (n,) STATUS_* and
        ``status_pos/EMA`` (n, 3) [m]."""
        m, d = self.model, self.data
        n = len(signals["surface/deflection_rad"])
        out = {"pos": np.zeros((n, m.nbody, 3)), "quat_wxyz": np.zeros((n, m.nbody, 4))}
        for e in self.emas:
            out[f"arrow_origin/{e}"], out[f"arrow_vector/{e}"] = np.zeros((n, 3)), np.zeros((n, 3))
            out[f"arrow_compression/{e}"] = np.asarray(signals[f"{e}/force_N"]) > 0
        for j in range(n):
            d.qpos[:] = 0.0
            d.qpos[self._hinge] = signals["surface/deflection_rad"][j]
            for e in self.emas:
                qh, qm, qr = self._q[e]
                x_rod = signals[f"{e}/rod/position_m"][j]
                d.qpos[qh] = self.exaggeration * signals[f"{e}/housing/position_m"][j]
                d.qpos[qr] = x_rod
                d.qpos[qm] = x_rod / self._ratio
            mujoco.mj_kinematics(m, d)
            out["pos"][j], out["quat_wxyz"][j] = d.xpos, d.xquat
            for e in self.emas:
                axis = d.xmat[self._rod_body[e]].reshape(3, 3)[:, 0]
                out[f"arrow_origin/{e}"][j] = d.site_xpos[self._rod_end[e]]
                # compression pushes the rod back into its housing
                out[f"arrow_vector/{e}"][j] = -axis * signals[f"{e}/force_N"][j] * ARROW_M_PER_N
        if self.has_status(signals):
            for e in self.emas:
                passive = np.asarray(signals[f"{e}/monitor/passivated"]) > 0
                faulty = np.asarray(signals[f"{e}/fault/active"]) > 0
                out[f"status/{e}"] = np.where(passive, STATUS_PASSIVATED, np.where(faulty, STATUS_FAULTY, STATUS_HEALTHY))
                out[f"status_pos/{e}"] = out[f"arrow_origin/{e}"] + np.array([0.0, 0.0, STATUS_LIFT_M])
        return out

    def has_status(self, signals) -> bool:
        """Whether the signals hold the EMAs' health (a run with faults or monitors)."""
        return all(f"{e}/monitor/passivated" in signals and f"{e}/fault/active" in signals for e in self.emas)
