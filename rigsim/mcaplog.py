"""The MCAP record of a run (``log.mcap``): every signal, the GRNN weights, metadata, the MJCF.

Encoding: **protobuf**. Rerun's MCAP importer and Foxglove both decode protobuf into structured
fields (Rerun has no JSON decoder: JSON channels arrive there as opaque blobs), the files are smaller,
and it is faster to write. The schemas are built at run time (no protoc step) and stored in the file
as a FileDescriptorSet, so any reader decodes them without rigsim.

Channels: one per signal group, named by the first part of the signal name (``/ema1``, ``/ema2``,
``/surface``, ``/force_fight``, ``/feedback``, ``/feedforward``, ``/truth``; a controller that is
off has no channel), one message per log sample, fields named by the rest of the signal name with ``/`` -> ``_`` (``ema1/rod/position_m`` ->
``/ema1`` field ``rod_position_m``); ``/grnn/weights`` at the weights' log rate. Log time: simulated
time in ns. The hot path writes the protobuf wire format of all-double messages directly (a tag
byte and 8 little-endian bytes per field, packed for a whole block with numpy); a test decodes it
with the protobuf library from the file's own schema.

Metadata records ``rigsim`` (version, git revision, seed, resolved scenario and parameters as TOML),
``ground_truth`` (the injected imperfections) and, last, ``run_status`` (completed / interrupted /
diverged, the metrics). Attachment ``model.xml``: the MJCF simulated.

Crash safety: the writer flushes (closes a chunk and flushes the stream) after every block of
samples the simulator sends, ``rigsim.sim.FLUSH_EVERY_S`` (0.25 s) of simulated time; a run killed with SIGKILL loses at most the last
block. :func:`read_log` reads finished and unfinished files alike (``rigsim inspect``).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType, Writer

PACKAGE = "rigsim"
_F = descriptor_pb2.FieldDescriptorProto


def channel_of(signal: str) -> tuple[str, str]:
    """('/ema1', 'rod_position_m') for 'ema1/rod/position_m'."""
    head, _, rest = signal.partition("/")
    return "/" + head, rest.replace("/", "_")


def _message_name(topic: str) -> str:
    base = topic.strip("/").rstrip("0123456789")  # ema1, ema2 share the Ema schema
    return "".join(p.capitalize() for p in base.replace("/", "_").split("_"))


def git_revision() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


class _PackedMessageIndex(MessageIndex):
    """A chunk's message index whose (time, offset) pairs are written at once (the writer's own
    ``write`` packs them one integer at a time, two per message)."""

    def write(self, stream) -> None:
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(self.records) * 16)
        stream.write(np.asarray(self.records, dtype="<u8").tobytes())
        stream.finish_record()


class BulkMessages:
    """Message records of one channel for a block of samples, appended to the writer's open chunk at once.

    Uses the ``mcap`` (1.x) writer's chunk builder and statistics (private attributes): the record
    layout is the MCAP specification's (opcode 0x05, u64 length, u16 channel, u32 sequence, u64 log
    time, u64 publish time, data), the message index and statistics are updated as ``add_message``
    updates them. :meth:`attach` returns None when those attributes are not there.
    """

    HEADER = [("opcode", "u1"), ("length", "<u8"), ("channel_id", "<u2"), ("sequence", "<u4"),
              ("log_time", "<u8"), ("publish_time", "<u8")]

    def __init__(self, chunk_builder, statistics):
        self.cb, self.stats = chunk_builder, statistics

    @classmethod
    def attach(cls, writer) -> "BulkMessages | None":
        cb = getattr(writer, "_Writer__chunk_builder", None)
        stats = getattr(writer, "_Writer__statistics", None)
        needed = (hasattr(cb, "record_writer") and hasattr(cb, "message_indices") and hasattr(cb, "num_messages")
                  and hasattr(stats, "channel_message_counts") and hasattr(stats, "message_count"))
        return cls(cb, stats) if needed else None

    def add(self, channel_id: int, t_ns: np.ndarray, payload: np.ndarray) -> None:
        n = len(t_ns)
        rec = np.empty(n, dtype=np.dtype(self.HEADER + [("data", payload.dtype)]))
        rec["opcode"] = int(Opcode.MESSAGE)
        rec["length"] = rec.dtype.itemsize - 9  # the record after opcode and length
        rec["channel_id"] = channel_id
        rec["sequence"] = 0
        rec["log_time"] = t_ns
        rec["publish_time"] = t_ns
        rec["data"] = payload
        cb, stats = self.cb, self.stats
        t0, t1 = int(t_ns.min()), int(t_ns.max())
        base = cb.record_writer.count
        times = t_ns.tolist()
        offsets = range(base, base + n * rec.dtype.itemsize, rec.dtype.itemsize)
        if not cb.message_indices.get(channel_id):
            cb.message_indices[channel_id] = _PackedMessageIndex(channel_id=channel_id, records=[])
        cb.message_indices[channel_id].records.extend(zip(times, offsets))
        cb.message_start_time = t0 if cb.num_messages == 0 else min(cb.message_start_time, t0)
        cb.message_end_time = max(cb.message_end_time, t1)
        cb.num_messages += n
        cb.record_writer.write(rec.tobytes())
        stats.message_start_time = t0 if stats.message_count == 0 else min(stats.message_start_time, t0)
        stats.message_end_time = max(stats.message_end_time, t1)
        stats.channel_message_counts[channel_id] += n
        stats.message_count += n


class McapLog:
    """Writes one run's log. :meth:`write_block` (rows of the signal table), :meth:`write_weights`,
    :meth:`close` (status)."""

    def __init__(self, path: Path, signal_names: list[str], metadata: dict[str, dict[str, str]],
                 attachments: dict[str, str] | None = None, n_weights: int = 0):
        self.path = Path(path)
        self._f = open(self.path, "wb")
        self.writer = Writer(self._f, chunk_size=1 << 20, compression=CompressionType.ZSTD)
        from . import __version__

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
        if n_weights:
            msg = fdp.message_type.add(name="GrnnWeights")
            msg.field.add(name="weights_m", number=1, type=_F.TYPE_DOUBLE, label=_F.LABEL_REPEATED)
        fds = descriptor_pb2.FileDescriptorSet(file=[fdp]).SerializeToString()
        schema_ids = {m: self.writer.register_schema(f"{PACKAGE}.{m}", "protobuf", fds) for m in seen}
        self._channels = []
        for topic, cols in groups.items():
            cid = self.writer.register_channel(topic, "protobuf", schema_ids[_message_name(topic)])
            idx = np.array([k for k, _ in cols])
            # wire format of each field: tag byte (field number << 3 | 1 = 64-bit), 8 bytes LE double
            dt = np.dtype([(f"{x}{i}", "u1" if x == "t" else "<f8") for i in range(len(cols)) for x in "tv"])
            tags = [((i + 1) << 3) | 1 for i in range(len(cols))]
            self._channels.append((cid, idx, dt, tags))
        self._weights_channel = None
        if n_weights:
            wsid = self.writer.register_schema(f"{PACKAGE}.GrnnWeights", "protobuf", fds)
            self._weights_channel = self.writer.register_channel("/grnn/weights", "protobuf", wsid)
            pool = descriptor_pool.DescriptorPool()
            pool.Add(fdp)
            self._Weights = message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.GrnnWeights"))
        for name, data in metadata.items():
            self.writer.add_metadata(name, data)
        for name, text in (attachments or {}).items():
            self.writer.add_attachment(0, 0, name, "application/xml" if name.endswith(".xml") else "text/plain",
                                       text.encode())
        self.messages = 0
        self._bulk = BulkMessages.attach(self.writer)
        self.writer.flush()

    def write_block(self, time_s: np.ndarray, rows: np.ndarray) -> None:
        """Rows of the signal table (n x n_signals, the order given at construction), then flush."""
        if not len(rows):
            return
        t_ns = np.round(np.asarray(time_s) * 1e9).astype(np.int64)
        for cid, idx, dt, tags in self._channels:
            payload = np.empty(len(rows), dtype=dt)
            for i, k in enumerate(idx):
                payload[f"t{i}"] = tags[i]
                payload[f"v{i}"] = rows[:, k]
            self._add_messages(cid, t_ns, payload)
        self.messages += len(rows) * len(self._channels)
        self.writer.flush()

    def _add_messages(self, channel_id: int, t_ns: np.ndarray, payload: np.ndarray) -> None:
        """Messages of one channel, log time = publish time = t_ns, sequence 0, data = the payload rows.

        The ``mcap`` writer costs ~10 µs a message in Python (a record object and five struct packs
        each), as much as the compiled simulation of a physics step. :class:`BulkMessages` writes
        the same records for a whole block at once; the file is byte for byte what ``add_message``
        writes (tested), and when the writer's internals are not the ones it knows, this falls back to
        ``add_message``."""
        if self._bulk is not None:
            self._bulk.add(channel_id, t_ns, payload)
            return
        blob, sz = payload.tobytes(), payload.dtype.itemsize
        add = self.writer.add_message
        for j, t in enumerate(t_ns.tolist()):
            add(channel_id, t, blob[j * sz:(j + 1) * sz], t)

    def write_weights(self, time_s: np.ndarray, weights: np.ndarray) -> None:
        if self._weights_channel is None or not len(weights):
            return
        for t, w in zip(np.asarray(time_s), np.asarray(weights)):
            tn = int(round(float(t) * 1e9))
            self.writer.add_message(self._weights_channel, tn, self._Weights(weights_m=w.tolist()).SerializeToString(), tn)
        self.messages += len(weights)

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


def read_log(path: str | Path) -> dict:
    """Everything in a log, decoded with the file's own protobuf schemas; works on unfinished files.

    Returns {"topics": {topic: {"log_time_ns": array, field: array, ...}}, "metadata": {...},
    "attachments": {name: bytes}, "complete": bool}.
    """
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    schemas, channels, classes = {}, {}, {}
    data: dict[str, dict[str, list]] = {}
    metadata, attachments = {}, {}
    complete = False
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
    topics = {t: {k: np.asarray(v) for k, v in cols.items()} for t, cols in data.items()}
    return {"topics": topics, "metadata": metadata, "attachments": attachments,
            "complete": complete and "run_status" in metadata}


def open_run_log(path: Path, sim) -> McapLog:
    """The log of a :class:`rigsim.sim.Simulator`'s run, with its metadata and MJCF attached."""

    from . import __version__
    from .runfolder import to_toml

    sc = sim.scenario
    meta = {
        "rigsim": {"version": __version__, "git_revision": git_revision(), "seed": str(sc.seed),
                   "scenario_toml": to_toml(sc.to_dict()),
                   "rig_toml": to_toml(sim.rig.model_dump(mode="json")),
                   "log_rate_Hz": repr(sc.log_rate_Hz)},
        "ground_truth": {e: json.dumps(sim.imperfections[e].model_dump(mode="json"), sort_keys=True)
                         for e in sim.imperfections},
    }
    n_w = sim.grnn.n_neurons * sim.context.n_coordinates if sim.grnn is not None else 0
    return McapLog(path, list(sim.log_signals), meta, {"model.xml": sim.spec.to_xml()}, n_weights=n_w)
