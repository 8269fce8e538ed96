"""Files written whole or not at all: readers (a user, a sweep worker, a viewer) never see half of one."""

from __future__ import annotations

import os
from pathlib import Path


def atomic_write(path: Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` through a temporary file beside it, then rename it into place (atomic
    on one file system, so processes writing the same file at once leave one whole copy)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        if isinstance(data, str):
            tmp.write_text(data)
        else:
            tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_copy(src: Path, dst: Path) -> None:
    """Copy ``src`` to ``dst`` atomically (:func:`atomic_write` of its bytes)."""
    atomic_write(dst, Path(src).read_bytes())
