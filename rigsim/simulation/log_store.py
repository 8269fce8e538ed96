"""Where a run's log rows live: in memory, or in files mapped from disk for a long run."""

from __future__ import annotations

import mmap
import os
import tempfile
from pathlib import Path

import numpy as np

LOG_IN_MEMORY_MAX_BYTES = 2 * 2**30   # a longer log (and its result) lives in files mapped from disk ...
LOG_IN_MEMORY_MAX_FRACTION = 0.25      # ... as does one above this share of the available memory


def log_directory() -> Path:
    """Where a long run maps its log from: ``$RIGSIM_LOG_DIR``, else the temporary folder ($TMPDIR)."""
    return Path(os.environ.get("RIGSIM_LOG_DIR") or tempfile.gettempdir())


def _mapped_zeros(dtype, shape: tuple, directory: Path) -> np.ndarray:
    """Zeros of ``dtype`` and ``shape`` in a file mapped into memory: the OS pages them out, so a long run
    does not need its whole log in RAM. The file is unlinked at once (the mapping keeps its space until
    the array is dropped; a killed run leaves nothing) and its blocks reserved up front, so that a full disk
    is an error here and not a SIGBUS mid-run."""
    dtype = np.dtype(dtype)
    n = int(np.prod(shape))
    if n == 0:
        return np.zeros(shape, dtype)
    fd, path = tempfile.mkstemp(prefix="rigsim-log-", suffix=".bin", dir=directory)
    try:
        os.unlink(path)
        os.posix_fallocate(fd, 0, n * dtype.itemsize)
        buf = mmap.mmap(fd, n * dtype.itemsize)
    finally:
        os.close(fd)
    return np.frombuffer(buf, dtype=dtype, count=n).reshape(shape)


def is_mapped(a: np.ndarray) -> bool:
    """Whether an array's memory is a file mapping (:func:`_mapped_zeros`)."""
    while a is not None and not isinstance(a, mmap.mmap):
        a = getattr(a, "base", None) if isinstance(a, np.ndarray) else getattr(a, "obj", None)
    return a is not None


def _available_memory_bytes() -> float | None:
    """MemAvailable of /proc/meminfo (Linux), else the physical memory, else None (unknown: no check)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return None
