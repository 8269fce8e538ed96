"""Files written whole or not at all: readers (a user, a sweep worker, a viewer) never see half of one,
and processes writing the same file at once leave one whole copy."""

from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def whole(path: Path) -> Iterator[Path]:
    """The temporary path to write ``path`` through (hidden, beside it, named by this process): renamed
    onto ``path`` when the block ends (atomic on one file system), removed when it fails. A full disk
    leaves no truncated file that looks complete."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write(path: Path, data: bytes | str) -> None:
    """Write ``data`` (text or bytes) to ``path`` whole (:func:`whole`)."""
    with whole(path) as tmp:
        if isinstance(data, str):
            tmp.write_text(data)
        else:
            tmp.write_bytes(data)


def atomic_copy(src: Path, dst: Path) -> None:
    """Copy ``src`` to ``dst`` whole (:func:`whole`)."""
    with whole(dst) as tmp:
        shutil.copyfile(src, tmp)
