"""Writing many all-double protobuf messages into an MCAP file at once: the wire format packed for a
whole block with numpy, appended to the ``mcap`` writer's current chunk.

It reaches into the ``mcap`` 1.x writer's chunk builder and statistics (private attributes, checked
against :data:`MCAP_CHECKED`); :meth:`BulkMessages.attach` returns None when they are not there, and
the caller writes message by message instead.
"""

from __future__ import annotations

import numpy as np
from mcap.opcode import Opcode
from mcap.records import MessageIndex

# the mcap versions whose writer internals (``_Writer__chunk_builder``, ``_Writer__statistics``) this
# module is checked against; pyproject.toml pins mcap below 2
MCAP_CHECKED = ((1, 2), (1, 6))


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
