"""The log's 3D rig for Foxglove: ``foxglove.SceneUpdate`` of the rig's bodies and
``foxglove.FrameTransforms`` of their poses over the run, with Foxglove's published schemas."""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
from google.protobuf import descriptor_pb2


def file_descriptor_set(message_class) -> bytes:
    """The FileDescriptorSet of a protobuf message with every file it imports (dependencies first): an
    MCAP protobuf schema's data, which lets any reader decode the message without its .proto files."""
    fds, seen = descriptor_pb2.FileDescriptorSet(), set()

    def add(fd):
        for dep in fd.dependencies:
            add(dep)
        if fd.name not in seen:
            seen.add(fd.name)
            fd.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()


def _quat_x_to(v) -> tuple[float, float, float, float]:
    """The (x, y, z, w) rotation taking +x to the direction of ``v`` (Foxglove's arrows point along +x)."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    n = math.sqrt(x * x + y * y + z * z)
    if n == 0.0:
        return 0.0, 0.0, 0.0, 1.0
    if x / n < -1.0 + 1e-12:  # opposite: half a turn about z
        return 0.0, 0.0, 1.0, 0.0
    # axis x × u, angle from the half-way vector: (0, -u_z, u_y, 1 + u_x), normalised
    qy, qz, qw = -z / n, y / n, 1.0 + x / n
    k = 1.0 / math.sqrt(qy * qy + qz * qz + qw * qw)
    return 0.0, qy * k, qz * k, qw * k


class FoxgloveScene:
    """The rig in 3D with Foxglove's well-known schemas, so that Foxglove's 3D panel (and Rerun's MCAP
    importer, which maps ``foxglove.FrameTransforms`` to transforms) shows the rig with no custom work:

    - ``/rig/scene`` (``foxglove.SceneUpdate``, once at t = 0): an entity per body in the body's own
      frame (``frame_locked``: it moves with the frame), its geoms as cubes, cylinders and spheres (a
      capsule is a cylinder with two spheres);
    - ``/rig/tf`` (``foxglove.FrameTransforms``, at ``FRAME_RATE_HZ`` of simulated time): every body's
      pose in the ``world`` frame from MuJoCo's kinematics (housing motion × the exaggeration, as in
      the Rerun viewer);
    - ``/rig/forces`` (``foxglove.SceneUpdate``, same rate): the load in each surface link as an arrow
      (red compression, blue tension; ``ARROW_M_PER_N``);
    - ``/rig/status`` (``foxglove.SceneUpdate``, same rate, a run with faults or monitors): each EMA's
      health as a sphere above its rod end (``scene.STATUS_COLORS``: healthy, a fault acting, passivated).
    """

    def __init__(self, writer, model_xml: str, signal_names: list[str], emit: Callable[[int, int, bytes], None]):
        """``writer`` registers the channels; ``emit(channel, log time [ns], data)`` takes each message (the
        log's queue, merged by log time with its signals: :class:`rigsim.outputs.mcaplog.McapLog`)."""
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms  # the Foxglove schemas: loaded only where needed
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate  # the Foxglove schemas: loaded only where needed

        from rigsim.outputs.scene import STATUS_COLORS, STATUS_RADIUS_M, RigScene  # MuJoCo: loaded only where needed

        self.status_colors, self.status_radius_m = STATUS_COLORS, STATUS_RADIUS_M

        self.writer, self.scene = writer, RigScene(model_xml)
        self.col = {n: k for k, n in enumerate(signal_names)}
        self.emit = emit
        self.last_frame_t = -float("inf")
        sid_tf = writer.register_schema("foxglove.FrameTransforms", "protobuf", file_descriptor_set(FrameTransforms))
        sid_sc = writer.register_schema("foxglove.SceneUpdate", "protobuf", file_descriptor_set(SceneUpdate))
        self.ch_scene = writer.register_channel("/rig/scene", "protobuf", sid_sc)
        self.ch_tf = writer.register_channel("/rig/tf", "protobuf", sid_tf)
        self.ch_forces = writer.register_channel("/rig/forces", "protobuf", sid_sc)
        self.ch_status = (writer.register_channel("/rig/status", "protobuf", sid_sc)
                          if self.scene.has_status(self.col) else None)
        self._add(self.ch_scene, 0, self._bodies_message())
        self._tf, self._forces = self._templates()
        self._status = SceneUpdate()
        for e in self.scene.emas:
            self._status.entities.add(frame_id=self.scene.bodies[0], id=f"status/{e}").spheres.add()

    def _add(self, channel: int, t_ns: int, message) -> None:
        self.emit(channel, t_ns, message.SerializeToString())

    def _bodies_message(self):
        import mujoco  # MuJoCo: loaded only where needed
        from foxglove_schemas_protobuf.Color_pb2 import Color  # the Foxglove schemas: loaded only where needed
        from foxglove_schemas_protobuf.Pose_pb2 import Pose  # the Foxglove schemas: loaded only where needed
        from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion  # the Foxglove schemas: loaded only where needed
        from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity  # the Foxglove schemas: loaded only where needed
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate  # the Foxglove schemas: loaded only where needed
        from foxglove_schemas_protobuf.Vector3_pb2 import Vector3  # the Foxglove schemas: loaded only where needed

        entities = {}
        for g in self.scene.geoms():
            e = entities.setdefault(g.body, SceneEntity(frame_id=g.body, id=g.body, frame_locked=True))
            w, x, y, z = g.quat_wxyz
            pose = Pose(position=Vector3(x=g.pos[0], y=g.pos[1], z=g.pos[2]), orientation=Quaternion(x=x, y=y, z=z, w=w))
            color = Color(r=g.rgba[0], g=g.rgba[1], b=g.rgba[2], a=g.rgba[3])
            if g.kind == "box":
                e.cubes.add(pose=pose, size=Vector3(x=2 * g.size[0], y=2 * g.size[1], z=2 * g.size[2]), color=color)
            elif g.kind == "sphere":
                e.spheres.add(pose=pose, size=Vector3(x=2 * g.size[0], y=2 * g.size[0], z=2 * g.size[0]), color=color)
            else:  # cylinder or capsule: along the geom's z axis, as MuJoCo's
                r, h = g.size
                e.cylinders.add(pose=pose, size=Vector3(x=2 * r, y=2 * r, z=2 * h), bottom_scale=1.0, top_scale=1.0,
                                color=color)
                if g.kind == "capsule":
                    axis = np.zeros(3)
                    mujoco.mju_rotVecQuat(axis, np.array([0.0, 0.0, h]), np.asarray(g.quat_wxyz, float))
                    for sgn in (1.0, -1.0):
                        c = [g.pos[i] + sgn * axis[i] for i in range(3)]
                        e.spheres.add(pose=Pose(position=Vector3(x=c[0], y=c[1], z=c[2]), orientation=pose.orientation),
                                      size=Vector3(x=2 * r, y=2 * r, z=2 * r), color=color)
        return SceneUpdate(entities=list(entities.values()))

    def _templates(self):
        """One FrameTransforms and one SceneUpdate message, built once and refilled every frame: setting
        a field of an existing protobuf message costs far less than building the message."""
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms  # the Foxglove schemas: loaded only where needed
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate  # the Foxglove schemas: loaded only where needed

        sc = self.scene
        tf = FrameTransforms()
        for b in sc.bodies[1:]:
            tf.transforms.add(parent_frame_id=sc.bodies[0], child_frame_id=b)
        forces = SceneUpdate()
        for e in sc.emas:
            forces.entities.add(frame_id=sc.bodies[0], id=f"force/{e}").arrows.add(shaft_diameter=0.004,
                                                                                  head_diameter=0.01)
        return tf, forces

    def write_block(self, t_ns: np.ndarray, rows: np.ndarray) -> None:
        frames, self.last_frame_t = self.scene.frame_rows(t_ns * 1e-9, self.last_frame_t)
        if not frames:
            return
        sc, tf_msg, forces = self.scene, self._tf, self._forces
        P = sc.poses({n: rows[frames, k] for n, k in self.col.items()})
        pos, quat = P["pos"].tolist(), P["quat_wxyz"].tolist()
        for j, row in enumerate(frames):
            tn = int(t_ns[row])
            sec, nanos = divmod(tn, 1_000_000_000)
            for b, tf in enumerate(tf_msg.transforms, start=1):
                (px, py, pz), (qw, qx, qy, qz) = pos[j][b], quat[j][b]
                tf.timestamp.seconds, tf.timestamp.nanos = sec, nanos
                tr, rot = tf.translation, tf.rotation
                tr.x, tr.y, tr.z = px, py, pz
                rot.x, rot.y, rot.z, rot.w = qx, qy, qz, qw
            self._add(self.ch_tf, tn, tf_msg)
            for e, ent in zip(sc.emas, forces.entities):
                o, v = P[f"arrow_origin/{e}"][j], P[f"arrow_vector/{e}"][j]
                n = float(np.sqrt(v @ v))
                red = bool(P[f"arrow_compression/{e}"][j])
                ent.timestamp.seconds, ent.timestamp.nanos = sec, nanos
                a = ent.arrows[0]
                a.pose.position.x, a.pose.position.y, a.pose.position.z = float(o[0]), float(o[1]), float(o[2])
                q = a.pose.orientation
                q.x, q.y, q.z, q.w = _quat_x_to(v)
                a.shaft_length, a.head_length = 0.8 * n, 0.2 * n
                a.color.r, a.color.g, a.color.b, a.color.a = (0.86, 0.2, 0.16, 1.0) if red else (0.16, 0.35, 0.86, 1.0)
            self._add(self.ch_forces, tn, forces)
            if self.ch_status is not None:
                for e, ent in zip(sc.emas, self._status.entities):
                    ent.timestamp.seconds, ent.timestamp.nanos = sec, nanos
                    sp = ent.spheres[0]
                    p = P[f"status_pos/{e}"][j]
                    sp.pose.position.x, sp.pose.position.y, sp.pose.position.z = float(p[0]), float(p[1]), float(p[2])
                    sp.pose.orientation.w = 1.0
                    sp.size.x = sp.size.y = sp.size.z = 2.0 * self.status_radius_m
                    r, g, b = self.status_colors[int(P[f"status/{e}"][j])]
                    sp.color.r, sp.color.g, sp.color.b, sp.color.a = r, g, b, 1.0
                self._add(self.ch_status, tn, self._status)
