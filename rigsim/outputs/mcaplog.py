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
with numpy; the EMA channel has 17 fields, so fields 16 and 17 take the 2-byte tag); a test decodes it
with the protobuf library from the file's own schema.

Metadata records ``rigsim`` (version, git revision, seed, resolved scenario and parameters as TOML),
``ground_truth`` (the injected imperfections) and, last, ``run_status`` (completed / interrupted /
diverged, the metrics). Attachment ``model.xml``: the MJCF simulated.

Order: every message in log-time order, sample after sample (each sample's channels in turn), the 3D
frames, series samples and events merged in at their log times (:class:`McapLog`).

Crash safety: the writer flushes (closes a chunk and flushes the stream) after every block of
samples the simulator sends, ``rigsim.simulation.simulator.FLUSH_EVERY_S`` (0.25 s) of simulated time; a run killed with SIGKILL loses at most the last
block. :func:`read_log` reads finished and unfinished files alike (``rigsim inspect``).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
import struct

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.writer import CompressionType, Writer

from rigsim.engine.signals import channel_of
from rigsim.outputs.foxglove_scene import FoxgloveScene, file_descriptor_set
from rigsim.outputs.mcap_bulk import BulkMessages, Sequences, encode_doubles, merge_order, message_template
from rigsim import __version__
from rigsim.base.errors import ScenarioError
from rigsim.outputs.runfolder import to_toml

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


def _log_schemas(signal_names: list[str], series: tuple[str, ...]):
    """The log's channels and their protobuf schemas, built from the signal names: (topic -> [(column,
    field)], the FileDescriptorProto, schema name -> its fields). Channels of the same shape share a
    schema; a controller's series is a channel of one repeated double."""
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
    return groups, fdp, seen


class McapLog:
    """Writes one run's log. :meth:`write_block` (rows of the signal table), :meth:`write_series`,
    :meth:`write_events`, :meth:`close` (status).

    Every message is written in log-time order: in file order, log times never decrease, within a
    chunk and across the file (``mcap doctor --strict-message-order`` holds; a reader streaming in file
    order needs no sort). The series samples, events and 3D frames are queued and merged into the next
    block by log time, so a caller sends a block's series and events before its rows (as
    :meth:`rigsim.simulation.simulator.Simulator.run` does); what is later than the block waits for the
    next one."""

    def __init__(self, path: Path, signal_names: list[str], metadata: dict[str, dict[str, str]],
                 attachments: dict[str, str] | None = None, series: tuple[str, ...] = (), scene: bool = True):
        """``scene``: the rig's 3D scene with Foxglove's schemas (:class:`FoxgloveScene`), from the
        ``model.xml`` attachment (when there is one and the signals hold the rig's joint positions)."""
        self.path = Path(path)
        self._f = open(self.path, "wb")
        self.writer = Writer(self._f, chunk_size=1 << 20, compression=CompressionType.ZSTD)

        self.writer.start(profile="", library=f"rigsim {__version__}")
        groups, fdp, seen = _log_schemas(signal_names, series)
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
        self._events_channel = None  # /events, registered with the first event
        self._sequences = Sequences()
        self._pending: list[tuple[int, int, int, bytes]] = []  # (channel, log time [ns], sequence, data) to merge
        self._bulk = BulkMessages.attach(self.writer, self._channels, self._sequences)
        self._scene = (FoxgloveScene(self.writer, attachments["model.xml"], signal_names, self._queue)
                       if scene and attachments and "model.xml" in attachments
                       and "surface/deflection_rad" in signal_names else None)
        self._n_signals = len(signal_names)
        self._write_pending()  # the 3D scene at t = 0
        self.writer.flush()

    def _queue(self, channel: int, t_ns: int, data: bytes) -> None:
        """A message (its sequence number taken now) for the next :meth:`write_block` to merge by log time."""
        self._pending.append((channel, t_ns, self._sequences.take(channel), data))

    def _take_pending(self, upto_ns: int | None = None) -> list:
        """The queued messages at ``upto_ns`` or earlier (all of them: None); the later ones stay queued."""
        due = [m for m in self._pending if upto_ns is None or m[1] <= upto_ns]
        self._pending = [m for m in self._pending if upto_ns is not None and m[1] > upto_ns]
        return due

    def _write_pending(self) -> None:
        """Every queued message, in log-time order."""
        self._write(np.zeros(0, np.int64), np.zeros((0, self._n_signals)), self._take_pending())

    def _write(self, t_ns: np.ndarray, rows: np.ndarray, extras: list) -> None:
        """Rows at log times ``t_ns`` on every signal channel and the queued messages ``extras``, in
        log-time order (:func:`rigsim.outputs.mcap_bulk.merge_order`)."""
        if self._bulk is not None:
            self._bulk.add_block(t_ns, rows, extras)
            return
        extras, before = merge_order(t_ns, extras)
        add = self.writer.add_message
        channels = []
        for cid, idx in self._channels:
            body, groups = message_template(len(idx))
            channels.append((cid, self._sequences.take(cid, len(rows)), [encode_doubles(r, body, groups) for r in rows[:, idx]]))
        j = 0
        for i in range(len(t_ns) + 1):
            while j < len(extras) and before[j] == i:
                cid, t, seq, data = extras[j]
                add(cid, t, data, t, sequence=seq)
                j += 1
            if i < len(t_ns):
                t = int(t_ns[i])
                for cid, seq, data in channels:
                    add(cid, t, data[i], t, sequence=seq + i)

    def write_block(self, time_s: np.ndarray, rows: np.ndarray) -> None:
        """Rows of the signal table (n x n_signals, the order given at construction; times non-decreasing)
        with the 3D scene's frames and the series samples and events queued so far up to the block's last
        time, in log-time order, then flush (the later ones wait for the next block, or :meth:`close`).

        The ``mcap`` writer costs a record object and five struct packs a message in Python, of the
        order of the compiled simulation of a physics step. :class:`BulkMessages` writes
        the same records for a whole block at once; the file is byte for byte what ``add_message``
        writes (tested), and when the writer's internals are not the ones it knows, this falls back to
        ``add_message``."""
        if not len(rows):
            return
        t_ns = np.round(np.asarray(time_s) * 1e9).astype(np.int64)
        if self._scene is not None:
            self._scene.write_block(t_ns, rows)
        self._write(t_ns, rows, self._take_pending(int(t_ns[-1])))
        self.messages += len(rows) * len(self._channels)
        self.writer.flush()

    def write_series(self, name: str, time_s: np.ndarray, values: np.ndarray) -> None:
        """Samples of a series named at construction (a few a second), written with the next
        :meth:`write_block` in log-time order."""
        if name not in self._series or not len(values):
            return
        cid, message, field = self._series[name]
        for t, v in zip(np.asarray(time_s), np.asarray(values)):
            self._queue(cid, int(round(float(t) * 1e9)), message(**{field: v.tolist()}).SerializeToString())
        self.messages += len(values)

    def write_events(self, events: list[dict]) -> None:
        """The run's events (faults applied, alarms, passivations: :mod:`rigsim.simulation.fault_metrics`) on
        ``/events`` as ``foxglove.Log`` messages at their simulated times (Foxglove's Log panel lists them;
        ``name`` is the kind: fault, alarm, passivation), written with the next :meth:`write_block` in
        log-time order."""
        from foxglove_schemas_protobuf.Log_pb2 import Log  # the Foxglove schemas: loaded only where needed

        if self._events_channel is None:
            sid = self.writer.register_schema("foxglove.Log", "protobuf", file_descriptor_set(Log))
            self._events_channel = self.writer.register_channel("/events", "protobuf", sid)
        level = {"fault": Log.ERROR, "alarm": Log.WARNING, "passivation": Log.INFO}
        for ev in events:
            tn = int(round(ev["time_s"] * 1e9))
            msg = Log(level=level.get(ev["kind"], Log.INFO), message=ev["what"], name=ev["kind"])
            msg.timestamp.FromNanoseconds(tn)
            self._queue(self._events_channel, tn, msg.SerializeToString())
        self.messages += len(events)

    def close(self, status: str, extra: dict | None = None) -> None:
        """The messages still queued (later than the last block), the status, the summary."""
        self._write_pending()
        data = {"status": status}
        if extra:
            data["metrics"] = json.dumps(extra, sort_keys=True, default=str)
        self.writer.add_metadata("run_status", data)
        self.writer.finish()
        self._f.close()

    def abort(self) -> None:
        """Close the file without a summary (it stays readable up to the last flush; what is queued is lost)."""
        try:
            self._f.close()
        except OSError:
            pass


def _truncation_errors() -> tuple:
    """What reading a file cut short raises (a killed writer: the last record incomplete)."""
    from mcap.exceptions import McapError  # mcap: loaded only where needed

    return (McapError, EOFError, struct.error)


def _corruption_errors() -> tuple:
    """What reading a damaged chunk raises: its CRC, or its compressed bytes (a complete chunk record
    whose zstd stream does not decode is damage, not a cut: a cut leaves the record itself incomplete)."""
    from mcap.stream_reader import CRCValidationError  # mcap: loaded only where needed

    errs = [CRCValidationError]
    try:
        import zstandard  # zstandard: loaded only where needed

        errs.append(zstandard.ZstdError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errs)


_TRUNCATION_ERRORS = _truncation_errors()
_CORRUPTION_ERRORS = _corruption_errors()
MCAP_MAGIC = b"\x89MCAP0\r\n"  # the MCAP specification's leading (and trailing) magic


def _check_is_mcap(path: Path) -> None:
    """Refuse, as bad input, what is not an MCAP file (finished or not): a folder, an unreadable or empty
    file, another format."""
    if path.is_dir():
        raise ScenarioError(f"{path}: a folder, not a log (a run folder's log is {path / 'log.mcap'})")
    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if head != MCAP_MAGIC:  # not an unfinished log: bad input, said as such
        raise ScenarioError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes"
                            f"{'; it is empty' if not head else ''})")


def _message_class(schema):
    """The protobuf message class of an MCAP schema, built from the FileDescriptorSet the file holds."""
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def read_log(path: str | Path) -> dict:
    """Everything in a log, decoded with the file's own protobuf schemas; works on unfinished files.

    Returns {"topics": {topic: {"log_time_ns": array, field: array, ...}} (rigsim's own channels),
    "other_topics": {topic: {"schema", "log_time_ns", "sequence", "messages"}} (the Foxglove scene:
    decoded messages), "metadata": {...}, "attachments": {name: bytes}, "complete": bool}.
    """
    from mcap.records import Attachment, Channel, Message, Metadata, Schema  # mcap: loaded only where needed
    from mcap.stream_reader import StreamReader  # mcap: loaded only where needed

    path = Path(path)
    _check_is_mcap(path)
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
                        classes[ch.id] = _message_class(schemas[ch.schema_id])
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
        except _CORRUPTION_ERRORS as exc:  # a damaged file: what came before the bad chunk, said
            corrupted = str(exc) if "crc" in str(exc).lower() else f"a chunk does not decompress: {exc}"
        except _TRUNCATION_ERRORS:  # a killed writer: keep every complete record before the cut
            pass
    topics = {t: {k: np.asarray(v) for k, v in cols.items()} for t, cols in data.items()}
    return {"topics": topics, "metadata": metadata, "attachments": attachments, "other_topics": other,
            "complete": complete and "run_status" in metadata and corrupted is None, "corrupted": corrupted}


def open_run_log(path: Path, sim) -> McapLog:
    """The log of a :class:`rigsim.simulation.simulator.Simulator`'s run, with its metadata and MJCF attached."""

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
