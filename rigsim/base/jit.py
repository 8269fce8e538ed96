"""The one place that decides how hot-path kernels are compiled.

Kernels are plain Python functions over floats and numpy arrays, compiled by numba in nopython mode
and cached on disk next to their modules (the first run after a change compiles them once, a few
seconds; later runs and sweep workers load the cache). ``NUMBA_DISABLE_JIT=1`` runs them as Python,
identical in results, for a debugger or a traceback that goes inside a kernel.

numba invalidates a cached kernel when its own file changes, not when a kernel it calls from another
file does; :mod:`rigsim.engine.kernel_cache` guards the loop's kernel modules against that.

The kernels are compiled for LLVM's ``generic`` x86-64 CPU rather than this machine's: a cache built
once then loads on any x86-64 machine with the same numba and Python, and rigsim ships one
(:mod:`rigsim.engine.kernel_cache`), so the first run after such an install compiles nothing. Results
are bit for bit those of a host-CPU compile (tested), and the loop's cost the same within noise
(``bench/step_cost.py``). This sets ``NUMBA_CPU_NAME=generic`` for
the process when rigsim imports numba first and the variable is not set, so a user's own numba code
compiled later in the same process is generic too; ``RIGSIM_HOST_CPU=1`` (or importing numba before
rigsim) compiles for the host instead, and the shipped cache is then not used.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

if "numba" not in sys.modules and not os.environ.get("RIGSIM_HOST_CPU"):
    # before numba's first import: numba fixes its target machine when it first compiles, and a
    # variable set after that would label host code "generic" in the cache
    os.environ.setdefault("NUMBA_CPU_NAME", "generic")

import numba  # noqa: E402

PACKAGE_DIR = Path(__file__).resolve().parent.parent  # rigsim's own folder (its data/ and caches)


def sources_digest(files) -> str:
    """sha256 over the files' names and contents (a missing file counts as empty)."""
    digest = hashlib.sha256()
    for f in files:
        digest.update(f.name.encode())
        digest.update(f.read_bytes() if f.exists() else b"")
    return digest.hexdigest()


kernel = numba.njit(cache=True, error_model="numpy")
# for the loop's per-tick and per-step pieces and the built-in controllers' kernels: inlined by numba
# into the span function rather than called (they take tuples of many arrays); inlined, a physics step
# of the full rig is measurably faster (bench/step_cost.py measures it)
inline_kernel = numba.njit(cache=True, error_model="numpy", inline="always")
# the generated span function (rigsim.engine.loopgen): it touches no Python object, so it releases the GIL and
# other threads (a Rerun stream's, a user's driver) run beside it. The staged run's figures are drawn in
# forked processes, not threads: a figure thread would still slow the next stage's simulation markedly
# (GIL hand-offs between spans; rigsim.outputs.runfolder.StageWriter)
loop_kernel = numba.njit(cache=True, error_model="numpy", nogil=True)
