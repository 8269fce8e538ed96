"""Writing many all-double protobuf messages into an MCAP file at once: the wire format packed for a
whole block with numpy, appended to the ``mcap`` writer's current chunk in log-time order (sample after
sample, each sample's channels in turn, other messages merged in at their log times: :func:`merge_order`).

It reaches into the ``mcap`` 1.x writer's chunk builder and statistics (private attributes, checked
against :data:`MCAP_CHECKED`); :meth:`BulkMessages.attach` returns None when they are not there, and
the caller writes message by message instead.
"""

from __future__ import annotations

import struct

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


def merge_order(t_ns: np.ndarray, extras: list) -> tuple[list, np.ndarray]:
    """Where other messages go among a block's samples (log times ``t_ns``, non-decreasing): ``extras``
    ((channel, log time [ns], sequence, data) each) sorted by log time (stable: equal times keep their
    order), and for each the number of samples written before it (those at its log time or earlier)."""
    extras = sorted(extras, key=lambda m: m[1])
    return extras, np.searchsorted(t_ns, np.array([m[1] for m in extras], np.int64), side="right")


def message_record(channel: int, sequence: int, log_time: int, data: bytes) -> bytes:
    """One message record as the writer's ``add_message`` writes it (publish time = log time)."""
    return struct.pack("<BQHIQQ", int(Opcode.MESSAGE), _HEADER_BYTES - 9 + len(data), channel, sequence,
                       log_time, log_time) + data


class BulkMessages:
    """The message records of a block of samples on every channel, appended to the writer's open chunk
    as one buffer in log-time order: sample after sample, each sample's channels in their order, and the
    other messages of the block (the 3D scene's frames, a controller's series, the events, already
    encoded) merged in at their log times, after the samples at the same time (:func:`merge_order`) —
    what ``add_message`` writes called in that order.

    Uses the ``mcap`` (1.x) writer's chunk builder and statistics (private attributes): the record
    layout is the MCAP specification's (opcode 0x05, u64 length, u16 channel, u32 sequence, u64 log
    time, u64 publish time, data), the message index and statistics are updated as ``add_message``
    updates them. :meth:`attach` returns None when those attributes are not there.

    Each channel's message is all-double protobuf (a tag — one byte up to field 15, two beyond — and 8
    little-endian bytes per field), so a record is a fixed template (opcode, length, channel, tags) with
    the sequence numbers (per channel, from 0), times and values written into it through strided views
    (a row of the buffer per sample, a channel's record at a fixed place in the row), one per run of equal
    tag length: a handful of numpy operations per channel and block.
    """

    def __init__(self, chunk_builder, statistics, channels, sequences: Sequences):
        self.cb, self.stats = chunk_builder, statistics
        self.sequences = sequences
        self.layout = []  # (channel id, signal columns, record size, template record, value groups, place in the row)
        self.row_size = 0  # the bytes of one sample's records, every channel
        for cid, idx in channels:
            body, groups = message_template(len(idx))
            size = _HEADER_BYTES + len(body)
            tpl = np.zeros(size, np.uint8)
            tpl[0] = int(Opcode.MESSAGE)
            tpl[1:9] = np.frombuffer(np.uint64(size - 9).astype("<u8").tobytes(), np.uint8)
            tpl[9:11] = np.frombuffer(np.uint16(cid).astype("<u2").tobytes(), np.uint8)
            tpl[_HEADER_BYTES:] = body
            self.layout.append((cid, np.asarray(idx), size, tpl,
                                [(c0, c1, _HEADER_BYTES + off, stride) for c0, c1, off, stride in groups],
                                self.row_size))
            self.row_size += size

    @classmethod
    def attach(cls, writer, channels, sequences: Sequences) -> "BulkMessages | None":
        cb = getattr(writer, "_Writer__chunk_builder", None)
        stats = getattr(writer, "_Writer__statistics", None)
        needed = (hasattr(cb, "record_writer") and hasattr(cb, "message_indices") and hasattr(cb, "num_messages")
                  and hasattr(stats, "channel_message_counts") and hasattr(stats, "message_count"))
        return cls(cb, stats, channels, sequences) if needed else None

    def add_block(self, t_ns: np.ndarray, rows: np.ndarray, extras: list = ()) -> None:
        """Rows (n x signals) at log times t_ns [ns] (non-decreasing) on every channel, with ``extras``
        ((channel, log time [ns], sequence, data) each) merged in by log time."""
        t_ns = np.asarray(t_ns, np.int64) if self.layout else np.zeros(0, np.int64)  # no channel: no rows
        n = len(t_ns)
        extras, before = merge_order(t_ns, list(extras))
        ext_records = [message_record(cid, seq, t, data) for cid, t, seq, data in extras]
        if not n and not ext_records:
            return
        S, cb, stats = self.row_size, self.cb, self.stats
        base = cb.record_writer.count
        ext_len = np.array([len(r) for r in ext_records], np.int64)
        ext_at = np.zeros(n + 1, np.int64)  # the extras' bytes written before each sample's row
        np.add.at(ext_at, before, ext_len)
        shift = np.cumsum(ext_at)
        buf = np.empty((n, S), np.uint8)
        first, pairs_of = {}, {}  # channel -> offset of its first record, its (log time, offset) pairs
        if n:
            t_bytes = np.ascontiguousarray(t_ns, "<u8").view(np.uint8).reshape(n, 8)
            row_at = base + S * np.arange(n, dtype=np.int64) + shift[:n]
            for cid, idx, size, tpl, groups, at in self.layout:
                recs = buf[:, at:at + size]
                recs[:] = tpl
                recs[:, _LOG_TIME_AT:_LOG_TIME_AT + 8] = t_bytes
                recs[:, _PUBLISH_TIME_AT:_PUBLISH_TIME_AT + 8] = t_bytes
                seq0 = self.sequences.take(cid, n)
                recs[:, _SEQUENCE_AT:_SEQUENCE_AT + 4] = np.arange(seq0, seq0 + n, dtype="<u4").view(np.uint8).reshape(n, 4)
                for c0, c1, off, stride in groups:  # fields with 1-byte tags, then 2-byte ones (field 16 on)
                    values = np.ndarray((n, c1 - c0), "<f8", buffer=buf, offset=at + off, strides=(S, stride))
                    values[:] = rows[:, idx[c0:c1]]
                pairs = np.empty((n, 2), "<u8")
                pairs[:, 0] = t_ns
                pairs[:, 1] = row_at + at
                first[cid], pairs_of[cid] = int(pairs[0, 1]), [pairs]
        flat, parts, done = buf.reshape(-1), [], 0
        ext_off = base + S * before + np.cumsum(ext_len) - ext_len
        for (cid, t, _, _), rec, k, off in zip(extras, ext_records, before.tolist(), ext_off.tolist()):
            if k > done:
                parts.append(flat[done * S:k * S])
                done = k
            parts.append(rec)
            first.setdefault(cid, off)
            pairs_of.setdefault(cid, []).append(np.array([[t, off]], "<u8"))
        parts.append(flat[done * S:])
        for cid in sorted(first, key=first.get):  # the channels' indices and counts in add_message's order
            stats.channel_message_counts[cid] += sum(len(p) for p in pairs_of[cid])
            index = cb.message_indices.get(cid)
            if not isinstance(index, _PackedMessageIndex):
                old = np.array(index.records, "<u8").reshape(-1, 2) if index is not None else None
                index = cb.message_indices[cid] = _PackedMessageIndex(channel_id=cid, records=[] if old is None else [old])
            index.records.extend(pairs_of[cid])
        times = ([int(t_ns[0]), int(t_ns[-1])] if n else []) + ([extras[0][1], extras[-1][1]] if extras else [])
        t0, t1 = min(times), max(times)
        n_all = n * len(self.layout) + len(extras)
        cb.message_start_time = t0 if cb.num_messages == 0 else min(cb.message_start_time, t0)
        cb.message_end_time = max(cb.message_end_time, t1)
        cb.num_messages += n_all
        cb.record_writer.write(b"".join(parts))
        stats.message_start_time = t0 if stats.message_count == 0 else min(stats.message_start_time, t0)
        stats.message_end_time = max(stats.message_end_time, t1)
        stats.message_count += n_all
