"""Child processes that end with their parent."""

from __future__ import annotations

import ctypes
import os
import signal
import sys


def die_with_parent() -> None:
    """Make the kernel kill this process (SIGKILL) when its parent dies (Linux ``prctl(PR_SET_PDEATHSIG)``).

    Without it a sweep killed with SIGKILL leaves its forkserver and workers running: multiprocessing's
    own shutdown never runs then. The forkserver (``rigsim.apps.preload``) and every worker
    (the pool's initializer) call this, so the sweep's death takes the server and the server's the
    workers; the resource tracker then sees its last writer gone and exits. Elsewhere a no-op (the
    process is then left to the operating system's job control)."""
    if not sys.platform.startswith("linux"):
        return

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the parent died before the call: nothing would signal us
        os._exit(1)
