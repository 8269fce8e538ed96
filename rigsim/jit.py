"""The one place that decides how hot-path kernels are compiled.

Kernels are plain Python functions over floats and numpy arrays, compiled by numba in nopython mode
and cached on disk next to their modules (the first run after a change compiles them once, a few
seconds; later runs and sweep workers load the cache). ``NUMBA_DISABLE_JIT=1`` runs them as Python,
identical in results, for a debugger or a traceback that goes inside a kernel.

numba invalidates a cached kernel when its own file changes, not when a kernel it calls from another
file does (the rig loop's kernels in ``core.py`` compile the PMSM, cascade, sensor and drivetrain
kernels into themselves): an edit of ``motor.py`` alone would leave the loop running the old PMSM. So
the kernel modules are listed here, and when any of their sources differs from the last seen, every
kernel cache of these modules is dropped (:func:`drop_stale_caches`, called by :mod:`rigsim.loopgen`
before it loads the loop; the generated span modules carry a digest of these sources in their names).

The kernels are compiled for LLVM's ``generic`` x86-64 CPU rather than this machine's: a cache built
once then loads on any x86-64 machine with the same numba and Python, and rigsim ships one
(:mod:`rigsim.kernel_cache`), so the first run after such an install compiles nothing. Measured: results bit for bit those of a host-CPU compile, and
the loop's cost the same within noise (README "Performance"). This sets ``NUMBA_CPU_NAME=generic`` for
the process when rigsim imports numba first and the variable is not set, so a user's own numba code
compiled later in the same process is generic too; ``RIGSIM_HOST_CPU=1`` (or importing numba before
rigsim) compiles for the host instead, and the shipped cache is then not used.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
from pathlib import Path

if "numba" not in sys.modules and not os.environ.get("RIGSIM_HOST_CPU"):
    # before numba's first import: numba fixes its target machine when it first compiles, and a
    # variable set after that would label host code "generic" in the cache
    os.environ.setdefault("NUMBA_CPU_NAME", "generic")

import numba  # noqa: E402

_PKG = Path(__file__).resolve().parent
_CONTROLLERS = Path(importlib.util.find_spec("rigsim.controllers").origin).parent  # installed, or a source tree's
KERNEL_FILES = tuple(_PKG / f for f in ("jit.py", "pi.py", "records.py", "motor.py", "cascade.py", "sensors.py",
                                         "drivetrain.py", "load_control.py", "rig_computer.py", "core.py")) + tuple(
    _CONTROLLERS / f for f in ("grnn.py", "feedforward.py", "force_fight_pi.py", "learning_benchmark.py"))
STAMP = _PKG / "__pycache__" / "kernel-sources.sha256"


def sources_digest(files) -> str:
    """sha256 over the files' names and contents (a missing file counts as empty)."""
    digest = hashlib.sha256()
    for f in files:
        digest.update(f.name.encode())
        digest.update(f.read_bytes() if f.exists() else b"")
    return digest.hexdigest()


def drop_stale_caches(files=KERNEL_FILES, stamp: Path = STAMP) -> bool:
    """Delete the numba caches (``__pycache__/<module>.*.nbi|nbc``) of ``files`` when their sources
    changed since the digest in ``stamp``; returns whether it did. An unwritable tree is left as it is."""
    digest = sources_digest(files)
    try:
        if stamp.exists() and stamp.read_text().strip() == digest:
            return False
        for f in files:
            for cached in list((f.parent / "__pycache__").glob(f"{f.stem}.*.nb[ic]")):
                cached.unlink(missing_ok=True)
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(digest + "\n")
    except OSError:
        return False
    return True


_checked = False


def ensure_fresh_caches() -> None:
    """:func:`drop_stale_caches` once per process, before the first kernel compiles or loads (the
    simulator and the loop generator call it; importing rigsim deletes nothing); then the shipped
    cache is copied in where it applies (:func:`rigsim.kernel_cache.install`)."""
    global _checked
    if not _checked:
        _checked = True
        if drop_stale_caches():
            loops = _PKG / "__pycache__" / "loops"
            for old in loops.glob("rigsim_loop_*"):
                old.unlink(missing_ok=True)
            for old in (loops / "__pycache__").glob("rigsim_loop_*"):
                old.unlink(missing_ok=True)
        from . import kernel_cache

        kernel_cache.install()


kernel = numba.njit(cache=True, error_model="numpy")
# for the loop's per-tick and per-step pieces and the built-in controllers' kernels: inlined by numba
# into the span function rather than called (they take tuples of many arrays); measured 0.13-0.15 us a
# physics step faster on the full rig
inline_kernel = numba.njit(cache=True, error_model="numpy", inline="always")
# the generated span function (rigsim.loopgen): it touches no Python object, so it releases the GIL and
# other threads (a Rerun stream's, a user's driver) run beside it. The staged run's figures are drawn in
# forked processes, not threads: a figure thread still doubled the next stage's simulation (GIL hand-offs
# between spans; rigsim.runfolder.StageWriter)
loop_kernel = numba.njit(cache=True, error_model="numpy", nogil=True)
