"""The log-time order of an MCAP file's messages in file order, read with the official ``mcap`` reader
(its stream reader, chunks as they are in the file, each broken up into its records in order).

A message is out of order when its log time is below the greatest log time before it: in its chunk
(``out_of_order_in_chunk``), or anywhere earlier in the file (``out_of_order_in_file``: what
``mcap doctor --strict-message-order`` refuses).
Usage: python tests/mcap_order.py LOG.mcap ...
"""

from __future__ import annotations

import sys
from pathlib import Path


def message_order(path: str | Path) -> dict:
    """Counts of messages, chunks and out-of-order messages (in their chunk, in the file) of a log."""
    from mcap.records import Chunk, Message  # mcap: loaded only where needed
    from mcap.stream_reader import StreamReader, breakup_chunk  # mcap: loaded only where needed

    n = chunks = in_chunk = in_file = 0
    file_max = -1
    with open(path, "rb") as f:
        for record in StreamReader(f, emit_chunks=True, validate_crcs=True).records:
            if isinstance(record, Chunk):
                chunks += 1
                msgs = [r for r in breakup_chunk(record, validate_crc=True) if isinstance(r, Message)]
            elif isinstance(record, Message):  # a message outside any chunk
                msgs = [record]
            else:
                continue
            chunk_max = -1
            for m in msgs:
                n += 1
                in_chunk += m.log_time < chunk_max
                in_file += m.log_time < file_max
                chunk_max, file_max = max(chunk_max, m.log_time), max(file_max, m.log_time)
    return {"messages": n, "chunks": chunks, "out_of_order_in_chunk": in_chunk, "out_of_order_in_file": in_file}


if __name__ == "__main__":
    for p in sys.argv[1:]:
        s = message_order(p)
        print(f"{p}: {s['messages']} messages in {s['chunks']} chunks; out of log-time order: "
              f"{s['out_of_order_in_chunk']} in their chunk ({s['out_of_order_in_chunk'] / max(s['messages'], 1):.1%}), "
              f"{s['out_of_order_in_file']} in the file ({s['out_of_order_in_file'] / max(s['messages'], 1):.1%})")
