"""The Rerun viewer on a recording under Xvfb, and its screenshot (the viewer's own ``--screenshot-to``:
it opens its window on the virtual display, renders the recording with the default blueprint, saves
what it drew and exits).

Needs Xvfb and a Vulkan driver that renders on the CPU (Mesa's lavapipe: Debian's ``xvfb``
``mesa-vulkan-drivers``, .ci/run installs them). Every process it starts is ended and waited for.

    python tests/viewer_screen.py RECORDING.rrd SHOT.png [WIDTHxHEIGHT]

writes the screenshot at the window's size in points (the docs' figure of the viewer:
docs/figures/viewer_default_layout.png).
"""

from __future__ import annotations

import glob
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

VULKAN_ICDS = "/usr/share/vulkan/icd.d/lvp_icd*.json"  # Mesa's lavapipe: Vulkan on the CPU


def missing() -> str | None:
    """What this machine lacks for a viewer under Xvfb (None: nothing)."""
    if not sys.platform.startswith("linux"):
        return "Xvfb: Linux only"
    if shutil.which("Xvfb") is None:
        return "no Xvfb (apt-get install xvfb)"
    if not glob.glob(VULKAN_ICDS):
        return "no software Vulkan driver (apt-get install mesa-vulkan-drivers)"
    return None


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


def _end(proc: subprocess.Popen) -> None:
    """End a process started in its own session and everything in its group; wait for them."""
    if _group_alive(proc.pid):
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    t0 = time.monotonic()
    while _group_alive(proc.pid) and time.monotonic() - t0 < 10:  # its children (the viewer binary)
        time.sleep(0.1)
    if _group_alive(proc.pid):
        os.killpg(proc.pid, signal.SIGKILL)


def screenshot(rrd: Path, png: Path, size: tuple[int, int] = (1600, 1000), timeout_s: float = 180.0) -> dict:
    """Open ``rrd`` in the Rerun viewer on a fresh Xvfb display and save its screenshot to ``png``.
    Returns the process groups it started (``xvfb``, ``viewer``: their ids, all ended) and the viewer's
    exit code and stderr."""
    w, h = size
    with tempfile.TemporaryDirectory(prefix="rigsim-xvfb-") as home:
        # the screen larger than the window: the pointer (at the screen's centre) is off the window
        read_fd, write_fd = os.pipe()
        xvfb = subprocess.Popen(["Xvfb", "-displayfd", str(write_fd), "-screen", "0", f"{2 * w + 200}x{2 * h + 200}x24",
                                 "-nolisten", "tcp"], pass_fds=(write_fd,), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=True)
        os.close(write_fd)
        viewer = None
        try:
            with os.fdopen(read_fd) as f:
                display = f.readline().strip()  # Xvfb writes its display number once it accepts clients
            if not display:
                raise RuntimeError("Xvfb did not start")
            runtime = Path(home) / "run"
            runtime.mkdir(mode=0o700)
            # a home of its own: no persisted viewer state (window, panels) of this machine's user
            env = dict(os.environ, DISPLAY=f":{display}", WAYLAND_DISPLAY="", HOME=home,
                       XDG_DATA_HOME=str(Path(home) / "data"), XDG_RUNTIME_DIR=str(runtime))
            import socket

            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            err = Path(home) / "viewer.err"
            with open(err, "w") as err_file:
                viewer = subprocess.Popen([sys.executable, "-m", "rerun_cli", "--port", str(port), "--bind", "127.0.0.1",
                                           "--window-size", f"{w}x{h}", "--screenshot-to", str(png), str(rrd)],
                                          env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                          stderr=err_file, start_new_session=True)
                try:
                    code = viewer.wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    code = None
            return dict(xvfb=xvfb.pid, viewer=viewer.pid, code=code, stderr=err.read_text(errors="replace"))
        finally:
            if viewer is not None:
                _end(viewer)
            _end(xvfb)


def left_running(pgids) -> list[int]:
    """The process groups of ``pgids`` with a process still in them."""
    return [g for g in pgids if _group_alive(g)]


if __name__ == "__main__":
    from PIL import Image

    size = tuple(int(v) for v in sys.argv[3].split("x")) if len(sys.argv) > 3 else (1600, 1000)
    out = Path(sys.argv[2])
    raw = out.with_suffix(".raw.png")
    res = screenshot(Path(sys.argv[1]), raw, size)
    if res["code"] != 0 or not raw.exists():
        sys.exit(f"the viewer failed (exit {res['code']}):\n{res['stderr'][-3000:]}")
    # the viewer saves at its pixel density (2 pixels a point): the docs' figure at the window's size in points
    Image.open(raw).convert("RGB").resize(size, Image.LANCZOS).save(out, optimize=True)
    raw.unlink()
    print(f"-> {out}")
