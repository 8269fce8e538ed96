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
"""

from __future__ import annotations

import hashlib
import importlib.util
from pathlib import Path

import numba

_PKG = Path(__file__).resolve().parent
_CONTROLLERS = Path(importlib.util.find_spec("rigsim.controllers").origin).parent  # installed, or a source tree's
KERNEL_FILES = tuple(_PKG / f for f in ("jit.py", "pi.py", "records.py", "motor.py", "cascade.py", "sensors.py",
                                         "drivetrain.py", "load_control.py", "rig_computer.py", "core.py")) + tuple(
    _CONTROLLERS / f for f in ("grnn.py", "feedforward.py", "force_fight_pi.py", "learning_benchmark.py"))
STAMP = _PKG / "__pycache__" / "kernel-sources.sha256"


def drop_stale_caches(files=KERNEL_FILES, stamp: Path = STAMP) -> bool:
    """Delete the numba caches (``__pycache__/<module>.*.nbi|nbc``) of ``files`` when their sources
    changed since the digest in ``stamp``; returns whether it did. An unwritable tree is left as it is."""
    digest = hashlib.sha256()
    for f in files:
        digest.update(f.name.encode())
        digest.update(f.read_bytes() if f.exists() else b"")
    digest = digest.hexdigest()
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
    simulator and the loop generator call it; importing rigsim deletes nothing)."""
    global _checked
    if not _checked:
        _checked = True
        if drop_stale_caches():
            loops = _PKG / "__pycache__" / "loops"
            for old in loops.glob("rigsim_loop_*"):
                old.unlink(missing_ok=True)
            for old in (loops / "__pycache__").glob("rigsim_loop_*"):
                old.unlink(missing_ok=True)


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
