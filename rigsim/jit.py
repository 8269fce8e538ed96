"""The one place that decides how hot-path kernels are compiled.

Kernels are plain Python functions over floats and numpy arrays, compiled by numba in nopython mode
and cached on disk next to their modules (the first run after a change compiles them once, a few
seconds; later runs and sweep workers load the cache). ``NUMBA_DISABLE_JIT=1`` runs them as Python,
identical in results, for a debugger or a traceback that goes inside a kernel.
"""

from __future__ import annotations

import numba

kernel = numba.njit(cache=True, error_model="numpy")
