"""The MCAP record of a run (``log.mcap``): every signal, the GRNN weights, metadata, the MJCF.

Encoding: **protobuf**. Rerun's MCAP importer and Foxglove both decode protobuf into structured
fields (Rerun has no JSON decoder: JSON channels arrive there as opaque blobs), the files are smaller,
and it is faster to write. The schemas are built at run time (no protoc step) and stored in the file
as a FileDescriptorSet, so any reader decodes them without rigsim.

Channels: **one name per signal**: a signal ``a/b/c_unit`` is field ``c_unit`` of topic ``/a/b``
(``ema1/rod/position_m`` -> ``/ema1/rod`` field ``position_m``; ``force_fight/true_N`` ->
``/force_fight`` field ``true_N``), so that a plot path in Foxglove (``/ema1/rod.position_m``), the
Rerun entity (``/series/ema1/rod/position_m``), the npz and CSV column and the Python key are the same
name; channels of the same shape share a schema (``/ema1/motor`` and ``/ema2/motor``: ``rigsim.EmaMotor``);
a controller that is off has no channel; one message per log sample. A controller's series is a
channel of one repeated double by the same rule, at its own rate (the GRNN's ``grnn/weights_m`` on
``/grnn`` field ``weights_m``). Log time: simulated
time in ns. The hot path writes the protobuf wire format of all-double messages directly (a tag of
one byte up to field 15 and two beyond, and 8 little-endian bytes per field, packed for a whole block
with numpy; the EMA channel has 17 fields since the d axis, a 2-byte tag was a corrupt message before
it was mended, found by the official reader's test); a test decodes it
with the protobuf library from the file's own schema.

Metadata records ``rigsim`` (version, git revision, seed, resolved scenario and parameters as TOML),
``ground_truth`` (the injected imperfections) and, last, ``run_status`` (completed / interrupted /
diverged, the metrics). Attachment ``model.xml``: the MJCF simulated.

Crash safety: the writer flushes (closes a chunk and flushes the stream) after every block of
samples the simulator sends, ``rigsim.simulation.simulator.FLUSH_EVERY_S`` (0.25 s) of simulated time; a run killed with SIGKILL loses at most the last
block. :func:`read_log` reads finished and unfinished files alike (``rigsim inspect``).
"""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

from rigsim.engine.signals import channel_of

PACKAGE = "rigsim"
_F = descriptor_pb2.FieldDescriptorProto


def _message_name(topic: str) -> str:
    """The schema of a topic: ``/ema1/motor`` and ``/ema2/motor`` share ``EmaMotor``."""
    parts = [p.rstrip("0123456789") for p in topic.strip("/").split("/")]
    return "".join(w.capitalize() for p in parts for w in p.split("_"))


def git_revision() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class Sequences(dict):
    """The next message sequence number of each channel of one writer (from 0: a reader sees a lost
    message as a gap), shared by every path that writes messages (bulk, fallback, series, 3D scene)."""

    def take(self, channel: int, n: int = 1) -> int:
        """The first of ``n`` numbers for ``channel``'s next ``n`` messages."""
        first = self.get(channel, 0)
        self[channel] = first + n
        return first


class _PackedMessageIndex(MessageIndex):
    """A chunk's message index whose (time, offset) pairs come as arrays, one per block, written at
    once (the writer's own ``write`` packs them one integer at a time, two per message)."""

    def write(self, stream) -> None:
        pairs = np.concatenate(self.records) if self.records else np.zeros((0, 2), "<u8")
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(pairs.size * 8)
        stream.write(np.ascontiguousarray(pairs, dtype="<u8").tobytes())
        stream.finish_record()


# a message record: opcode u8, length u64, channel u16, sequence u32, log time u64, publish time u64, data
_HEADER_BYTES = 1 + 8 + 2 + 4 + 8 + 8
_SEQUENCE_AT, _LOG_TIME_AT, _PUBLISH_TIME_AT = 11, 15, 23


def message_template(n_fields: int) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
    """The protobuf wire bytes of an all-double message with fields 1..n (tags, values zero) and where its
    values go: runs (first field, end field, byte offset of the first value, stride) of equal tag length
    — a tag is the varint of (field << 3 | 1): one byte up to field 15, two from 16."""
    parts, groups, off = [], [], 0
    for i in range(n_fields):
        key = ((i + 1) << 3) | 1
        tag = bytes([key]) if key < 0x80 else bytes([(key & 0x7F) | 0x80, key >> 7])
        if not groups or groups[-1][3] != len(tag) + 8:
            groups.append([i, i, off + len(tag), len(tag) + 8])
        groups[-1][1] = i + 1
        parts.append(tag + bytes(8))
        off += len(tag) + 8
    return np.frombuffer(b"".join(parts), np.uint8).copy(), [tuple(g) for g in groups]


def encode_doubles(values: np.ndarray, body: np.ndarray, groups) -> bytes:
    """One all-double message from :func:`message_template`'s ``body`` and ``groups``."""
    out = body.copy()
    for c0, c1, off, stride in groups:
        np.ndarray((c1 - c0,), "<f8", buffer=out, offset=off, strides=(stride,))[:] = values[c0:c1]
    return out.tobytes()


class BulkMessages:
    """The message records of a block of samples on every channel, appended to the writer's open chunk
    as one buffer, channel after channel (what ``add_message`` writes called in that order).

    Uses the ``mcap`` (1.x) writer's chunk builder and statistics (private attributes): the record
    layout is the MCAP specification's (opcode 0x05, u64 length, u16 channel, u32 sequence, u64 log
    time, u64 publish time, data), the message index and statistics are updated as ``add_message``
    updates them. :meth:`attach` returns None when those attributes are not there.

    Each channel's message is all-double protobuf (a tag — one byte up to field 15, two beyond — and 8
    little-endian bytes per field), so a record is a fixed template (opcode, length, channel, tags) with
    the sequence numbers (per channel, from 0), times and values written into it through strided views, one per run of equal tag
    length: a handful of numpy operations per channel and block.
    """

    def __init__(self, chunk_builder, statistics, channels, sequences: Sequences):
        self.cb, self.stats = chunk_builder, statistics
        self.sequences = sequences
        self.layout = []  # (channel id, signal columns, record size, template record, value groups)
        for cid, idx in channels:
            body, groups = message_template(len(idx))
            size = _HEADER_BYTES + len(body)
            tpl = np.zeros(size, np.uint8)
            tpl[0] = int(Opcode.MESSAGE)
            tpl[1:9] = np.frombuffer(np.uint64(size - 9).astype("<u8").tobytes(), np.uint8)
            tpl[9:11] = np.frombuffer(np.uint16(cid).astype("<u2").tobytes(), np.uint8)
            tpl[_HEADER_BYTES:] = body
            self.layout.append((cid, np.asarray(idx), size, tpl,
                                [(c0, c1, _HEADER_BYTES + off, stride) for c0, c1, off, stride in groups]))

    @classmethod
    def attach(cls, writer, channels, sequences: Sequences) -> "BulkMessages | None":
        cb = getattr(writer, "_Writer__chunk_builder", None)
        stats = getattr(writer, "_Writer__statistics", None)
        needed = (hasattr(cb, "record_writer") and hasattr(cb, "message_indices") and hasattr(cb, "num_messages")
                  and hasattr(stats, "channel_message_counts") and hasattr(stats, "message_count"))
        return cls(cb, stats, channels, sequences) if needed else None

    def add_block(self, t_ns: np.ndarray, rows: np.ndarray) -> None:
        """Rows (n x signals) at log times t_ns [ns] on every channel."""
        n = len(t_ns)
        t_bytes = np.ascontiguousarray(t_ns, "<u8").view(np.uint8).reshape(n, 8)
        buf = np.empty(sum(lay[2] for lay in self.layout) * n, np.uint8)
        cb, stats = self.cb, self.stats
        base, at = cb.record_writer.count, 0
        for cid, idx, size, tpl, groups in self.layout:
            recs = buf[at:at + n * size].reshape(n, size)
            recs[:] = tpl
            recs[:, _LOG_TIME_AT:_LOG_TIME_AT + 8] = t_bytes
            recs[:, _PUBLISH_TIME_AT:_PUBLISH_TIME_AT + 8] = t_bytes
            seq0 = self.sequences.take(cid, n)
            recs[:, _SEQUENCE_AT:_SEQUENCE_AT + 4] = np.arange(seq0, seq0 + n, dtype="<u4").view(np.uint8).reshape(n, 4)
            for c0, c1, off, stride in groups:  # fields with 1-byte tags, then 2-byte ones (field 16 on)
                values = np.ndarray((n, c1 - c0), "<f8", buffer=buf, offset=at + off, strides=(size, stride))
                values[:] = rows[:, idx[c0:c1]]
            pairs = np.empty((n, 2), "<u8")
            pairs[:, 0] = t_ns
            pairs[:, 1] = base + at + size * np.arange(n, dtype=np.uint64)
            if not cb.message_indices.get(cid):
                cb.message_indices[cid] = _PackedMessageIndex(channel_id=cid, records=[])
            cb.message_indices[cid].records.append(pairs)
            stats.channel_message_counts[cid] += n
            at += n * size
        t0, t1 = int(t_ns.min()), int(t_ns.max())
        n_all = n * len(self.layout)
        cb.message_start_time = t0 if cb.num_messages == 0 else min(cb.message_start_time, t0)
        cb.message_end_time = max(cb.message_end_time, t1)
        cb.num_messages += n_all
        cb.record_writer.write(buf.tobytes())
        stats.message_start_time = t0 if stats.message_count == 0 else min(stats.message_start_time, t0)
        stats.message_end_time = max(stats.message_end_time, t1)
        stats.message_count += n_all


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
      (red compression, blue tension; ``ARROW_M_PER_N``).
    """

    def __init__(self, writer, model_xml: str, signal_names: list[str], sequences: Sequences):
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        from rigsim.outputs.scene import RigScene

        self.writer, self.scene = writer, RigScene(model_xml)
        self.col = {n: k for k, n in enumerate(signal_names)}
        self.sequences = sequences
        self.last_frame_t = -float("inf")
        sid_tf = writer.register_schema("foxglove.FrameTransforms", "protobuf", file_descriptor_set(FrameTransforms))
        sid_sc = writer.register_schema("foxglove.SceneUpdate", "protobuf", file_descriptor_set(SceneUpdate))
        self.ch_scene = writer.register_channel("/rig/scene", "protobuf", sid_sc)
        self.ch_tf = writer.register_channel("/rig/tf", "protobuf", sid_tf)
        self.ch_forces = writer.register_channel("/rig/forces", "protobuf", sid_sc)
        self._add(self.ch_scene, 0, self._bodies_message())
        self._tf, self._forces = self._templates()

    def _add(self, channel: int, t_ns: int, message) -> None:
        self.writer.add_message(channel, t_ns, message.SerializeToString(), t_ns, sequence=self.sequences.take(channel))

    def _bodies_message(self):
        import mujoco
        from foxglove_schemas_protobuf.Color_pb2 import Color
        from foxglove_schemas_protobuf.Pose_pb2 import Pose
        from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
        from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
        from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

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
        a field of an existing protobuf message costs a tenth of building the message (130 µs a frame)."""
        from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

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


class McapLog:
    """Writes one run's log. :meth:`write_block` (rows of the signal table), :meth:`write_series`,
    :meth:`close` (status)."""

    def __init__(self, path: Path, signal_names: list[str], metadata: dict[str, dict[str, str]],
                 attachments: dict[str, str] | None = None, series: tuple[str, ...] = (), scene: bool = True):
        """``scene``: the rig's 3D scene with Foxglove's schemas (:class:`FoxgloveScene`), from the
        ``model.xml`` attachment (when there is one and the signals hold the rig's joint positions)."""
        self.path = Path(path)
        self._f = open(self.path, "wb")
        self.writer = Writer(self._f, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        from rigsim import __version__

        self.writer.start(profile="", library=f"rigsim {__version__}")
        groups: dict[str, list[tuple[int, str]]] = {}
        for k, name in enumerate(signal_names):
            if name == "time_s":
                continue
            topic, field = channel_of(name)
            groups.setdefault(topic, []).append((k, field))
        fdp = descriptor_pb2.FileDescriptorProto(name="rigsim_log.proto", package=PACKAGE, syntax="proto3")
        seen: dict[str, list[str]] = {}
        for topic, cols in groups.items():
            mname = _message_name(topic)
            fields = [f for _, f in cols]
            if mname in seen:
                if seen[mname] != fields:
                    raise RuntimeError(f"channels sharing schema {mname} differ in fields")
                continue
            seen[mname] = fields
            msg = fdp.message_type.add(name=mname)
            for i, f in enumerate(fields):
                msg.field.add(name=f, number=i + 1, type=_F.TYPE_DOUBLE, label=_F.LABEL_OPTIONAL)
        for name in series:  # one message of one repeated double a sample
            topic, field = channel_of(name)
            if topic in groups or _message_name(topic) in seen:
                raise ValueError(f"series {name!r}: its channel {topic} is a signal channel already; name the "
                                 "series apart from the controller's signals (e.g. grnn/weights_m beside feedforward/...)")
            msg = fdp.message_type.add(name=_message_name(topic))
            msg.field.add(name=field, number=1, type=_F.TYPE_DOUBLE, label=_F.LABEL_REPEATED)
        fds = descriptor_pb2.FileDescriptorSet(file=[fdp]).SerializeToString()
        schema_ids = {m: self.writer.register_schema(f"{PACKAGE}.{m}", "protobuf", fds) for m in seen}
        self._channels = []  # (channel id, the signal columns of its fields)
        for topic, cols in groups.items():
            cid = self.writer.register_channel(topic, "protobuf", schema_ids[_message_name(topic)])
            self._channels.append((cid, np.array([k for k, _ in cols])))
        self._series = {}  # name -> (channel id, message class, field)
        if series:
            pool = descriptor_pool.DescriptorPool()
            pool.Add(fdp)
        for name in series:
            topic, field = channel_of(name)
            mname = f"{PACKAGE}.{_message_name(topic)}"
            cid = self.writer.register_channel(topic, "protobuf", self.writer.register_schema(mname, "protobuf", fds))
            self._series[name] = (cid, message_factory.GetMessageClass(pool.FindMessageTypeByName(mname)), field)
        for name, data in metadata.items():
            self.writer.add_metadata(name, data)
        for name, text in (attachments or {}).items():
            self.writer.add_attachment(0, 0, name, "application/xml" if name.endswith(".xml") else "text/plain",
                                       text.encode())
        self.messages = 0
        self._sequences = Sequences()
        self._bulk = BulkMessages.attach(self.writer, self._channels, self._sequences)
        self._scene = (FoxgloveScene(self.writer, attachments["model.xml"], signal_names, self._sequences)
                       if scene and attachments and "model.xml" in attachments
                       and "surface/deflection_rad" in signal_names else None)
        self.writer.flush()

    def write_block(self, time_s: np.ndarray, rows: np.ndarray) -> None:
        """Rows of the signal table (n x n_signals, the order given at construction), then flush.

        The ``mcap`` writer costs ~10 µs a message in Python (a record object and five struct packs
        each), as much as the compiled simulation of a physics step. :class:`BulkMessages` writes
        the same records for a whole block at once; the file is byte for byte what ``add_message``
        writes (tested), and when the writer's internals are not the ones it knows, this falls back to
        ``add_message``."""
        if not len(rows):
            return
        t_ns = np.round(np.asarray(time_s) * 1e9).astype(np.int64)
        if self._bulk is not None:
            self._bulk.add_block(t_ns, rows)
        else:
            add = self.writer.add_message
            for cid, idx in self._channels:
                body, groups = message_template(len(idx))
                seq = self._sequences.take(cid, len(rows))
                for k, (t, row) in enumerate(zip(t_ns.tolist(), rows[:, idx])):
                    add(cid, t, encode_doubles(row, body, groups), t, sequence=seq + k)
        self.messages += len(rows) * len(self._channels)
        if self._scene is not None:
            self._scene.write_block(t_ns, rows)
        self.writer.flush()

    def write_series(self, name: str, time_s: np.ndarray, values: np.ndarray) -> None:
        """Samples of a series named at construction (a few a second: the writer's own path)."""
        if name not in self._series or not len(values):
            return
        cid, message, field = self._series[name]
        for t, v in zip(np.asarray(time_s), np.asarray(values)):
            tn = int(round(float(t) * 1e9))
            self.writer.add_message(cid, tn, message(**{field: v.tolist()}).SerializeToString(), tn,
                                    sequence=self._sequences.take(cid))
        self.messages += len(values)

    def close(self, status: str, extra: dict | None = None) -> None:
        data = {"status": status}
        if extra:
            data["metrics"] = json.dumps(extra, sort_keys=True, default=str)
        self.writer.add_metadata("run_status", data)
        self.writer.finish()
        self._f.close()

    def abort(self) -> None:
        """Close the file without a summary (it stays readable up to the last flush)."""
        try:
            self._f.close()
        except OSError:
            pass


def _truncation_errors() -> tuple:
    import struct

    from mcap.exceptions import McapError
    errs = [McapError, EOFError, struct.error]
    try:
        import zstandard

        errs.append(zstandard.ZstdError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errs)


_TRUNCATION_ERRORS = _truncation_errors()
MCAP_MAGIC = b"\x89MCAP0\r\n"  # the MCAP specification's leading (and trailing) magic


def read_log(path: str | Path) -> dict:
    """Everything in a log, decoded with the file's own protobuf schemas; works on unfinished files.

    Returns {"topics": {topic: {"log_time_ns": array, field: array, ...}} (rigsim's own channels),
    "other_topics": {topic: {"schema", "log_time_ns", "sequence", "messages"}} (the Foxglove scene:
    decoded messages), "metadata": {...}, "attachments": {name: bytes}, "complete": bool}.
    """
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import CRCValidationError, StreamReader

    from rigsim.base.errors import ScenarioError

    path = Path(path)
    if path.is_dir():
        raise ScenarioError(f"{path}: a folder, not a log (a run folder's log is {path / 'log.mcap'})")
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if head != MCAP_MAGIC:  # it said "INCOMPLETE ... the run did not finish" of any file, exit 0
        raise ScenarioError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes"
                            f"{'; it is empty' if not head else ''})")
    schemas, channels, classes = {}, {}, {}
    data: dict[str, dict[str, list]] = {}
    other: dict[str, dict] = {}
    metadata, attachments = {}, {}
    complete, corrupted = False, None
    with open(path, "rb") as f:
        reader = StreamReader(f, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    ch = channels[record.channel_id]
                    if ch.id not in classes:
                        sch = schemas[ch.schema_id]
                        fds = descriptor_pb2.FileDescriptorSet.FromString(sch.data)
                        pool = descriptor_pool.DescriptorPool()
                        for fd in fds.file:
                            pool.Add(fd)
                        classes[ch.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(sch.name))
                    msg = classes[ch.id].FromString(record.data)
                    if not schemas[ch.schema_id].name.startswith(PACKAGE + "."):  # foxglove.*: whole messages
                        o = other.setdefault(ch.topic, {"schema": schemas[ch.schema_id].name, "log_time_ns": [],
                                                        "sequence": [], "messages": []})
                        o["log_time_ns"].append(record.log_time)
                        o["sequence"].append(record.sequence)
                        o["messages"].append(msg)
                        continue
                    cols = data.setdefault(ch.topic, {"log_time_ns": []})
                    cols["log_time_ns"].append(record.log_time)
                    for fd in msg.DESCRIPTOR.fields:
                        v = getattr(msg, fd.name)
                        cols.setdefault(fd.name, []).append(list(v) if fd.is_repeated else v)
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    attachments[record.name] = bytes(record.data)
            complete = True
        except _TRUNCATION_ERRORS:  # a killed writer: keep every complete record before the cut
            pass
        except CRCValidationError as exc:  # a damaged file: what came before the bad chunk, said
            corrupted = str(exc)
    topics = {t: {k: np.asarray(v) for k, v in cols.items()} for t, cols in data.items()}
    return {"topics": topics, "metadata": metadata, "attachments": attachments, "other_topics": other,
            "complete": complete and "run_status" in metadata and corrupted is None, "corrupted": corrupted}


def open_run_log(path: Path, sim) -> McapLog:
    """The log of a :class:`rigsim.simulation.simulator.Simulator`'s run, with its metadata and MJCF attached."""

    from rigsim import __version__
    from rigsim.outputs.runfolder import to_toml

    sc = sim.scenario
    meta = {
        "rigsim": {"version": __version__, "git_revision": git_revision(), "seed": str(sc.seed),
                   "scenario_toml": to_toml(sc.to_dict()),
                   "rig_toml": to_toml(sim.rig.model_dump(mode="json")),
                   "log_rate_Hz": repr(sc.log_rate_Hz)},
        "ground_truth": {e: json.dumps(sim.imperfections[e].model_dump(mode="json"), sort_keys=True)
                         for e in sim.imperfections},
    }
    return McapLog(path, list(sim.log_signals), meta, {"model.xml": sim.spec.to_xml()}, series=tuple(sim.series_names()))
