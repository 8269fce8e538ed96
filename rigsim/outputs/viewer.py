"""Rerun: live streaming of a run, and replay of a logged one (``rigsim replay RUN/log.mcap``).

What is sent (timeline ``sim_time``, simulated seconds; everything in blocks with ``send_columns``):

- ``/rig``: a 3D view built from the MJCF geometry (boxes, cylinders, capsules of every geom), each
  body posed by MuJoCo's own kinematics from the logged joint positions at ``FRAME_RATE_HZ``. The
  housings move micrometres on their attachment springs: their displacement is drawn multiplied by
  ``exaggeration`` (default ``HOUSING_EXAGGERATION``); rods and surface move as simulated. The load in
  each surface link is an arrow at the rod end along the actuator axis, ``ARROW_M_PER_N`` long per
  newton, red in compression, blue in tension.
- ``/series/<signal>``: every logged signal as a time series (positions, speeds, currents, voltages,
  load-cell and true forces, force fight, references, corrections, true mismatch).
- ``/series/<name>/<i>``: a controller's series (the GRNN weights: ``/series/grnn/weights_m/<i>``).
- ``/mismatch/surface``: with a controller that learns the position mismatch
  (:class:`~rigsim.simulation.controller.MismatchMap`, the GRNN), its identified surface over (force,
  stroke) as a line grid at each sample of its series (``identified``), beside the mismatch the
  scenario injected (``true``, static): how well the learning finds the injected mismatch.
- A default blueprint arranging them.
"""

from __future__ import annotations

import math
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import tomllib

import numpy as np

from rigsim.engine.signals import EMA_SIGNALS, RIG_SIGNALS, TRUTH_SIGNALS, channel_of, signal_of
from rigsim.outputs.scene import HOUSING_EXAGGERATION, STATUS_COLORS, STATUS_RADIUS_M, RigScene

# the health markers' colours, indexed by scene.STATUS_* (8-bit RGB)
STATUS_PALETTE = (np.array([STATUS_COLORS[k] for k in sorted(STATUS_COLORS)]) * 255).astype(np.uint8)
from rigsim.base.errors import RigsimError, ScenarioError
from rigsim.model.names import ema_number
from rigsim.simulation.scenario import scenario_from_dict
# simulated time buffered before a send: Rerun's Python cost is per send_columns call (one per signal),
# and the simulator runs faster than real time, so sends one simulated second apart come a fraction of
# a second of wall time apart
SEND_EVERY_S = 1.0
SURFACE_BOX_M = (0.4, 0.3, 0.2)  # the (force, stroke, mismatch) surface drawn in a box of this size
SURFACE_GRID = (25, 17)


def _quat_xyzw(q_wxyz) -> np.ndarray:
    q = np.asarray(q_wxyz, float)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


# matplotlib's C0..C3 (tab10), the figures' EMA colours (rigsim.outputs.figures.EMA_COLOURS)
EMA_RGB = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40))
OTHER_RGB = (90, 90, 90)


def series_style(name: str) -> tuple[str, tuple[int, int, int]]:
    """A series' legend in words with its unit, from the signal table (``EMA 1 rod position x_rod
    relative to the housing [m]``), and its colour: the EMA's, or grey for rig-wide signals. A name the
    table does not hold (a controller's signal) is its own label."""
    head, _, rest = name.partition("/")
    k = ema_number(head)
    if k is not None:
        sig = next((s for s in EMA_SIGNALS if s.name == rest), None)
        label = f"EMA {k} {sig.description} [{sig.unit}]" if sig else name
        return label, EMA_RGB[(k - 1) % len(EMA_RGB)]
    sig = next((s for s in RIG_SIGNALS + TRUTH_SIGNALS if s.name == name), None)
    return (f"{sig.description} [{sig.unit}]" if sig else name), OTHER_RGB


class RerunSink:
    """A sink of :meth:`rigsim.simulation.simulator.Simulator.run` (and of :func:`replay`) writing into a Rerun recording."""

    def __init__(self, rec, model_xml: str, signal_names: list[str], exaggeration: float = HOUSING_EXAGGERATION,
                 mismatch=None, truth_fn=None):
        """``mismatch``: a controller's :class:`~rigsim.simulation.controller.MismatchMap`, drawn with
        ``truth_fn(stroke_m, force_N)``, the injected mismatch [m] (both or neither)."""
        import rerun as rr  # rerun-sdk: loaded only where needed

        self.rr, self.rec = rr, rec
        self.names = list(signal_names)
        self.scene = RigScene(model_xml, exaggeration)
        self.mismatch = mismatch if truth_fn is not None else None
        self._last_frame_t = -math.inf
        self._pending_rows: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_series: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        rec.log("/rig", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.bodies = self.scene.bodies
        self.emas = self.scene.emas
        for g in self.scene.geoms():
            self._log_geom(g)
        for name in self.names:  # each series named in words with its unit, coloured per EMA (as the figures)
            if name != "time_s":
                label, rgb = series_style(name)
                rec.log(f"/series/{name}", rr.SeriesLines(names=[label], colors=[rgb]), static=True)
        if self.mismatch is not None:
            self._log_surface("/mismatch/surface/true", truth_fn, [0.6, 0.6, 0.6], static=True)

    # ------------------------------------------------------------ geometry
    def _log_geom(self, g) -> None:
        rr = self.rr
        size, rgba = g.size, (np.asarray(g.rgba) * 255).astype(np.uint8)
        path = f"/rig/{g.body}/{g.name}"
        pose = rr.Transform3D(translation=g.pos, quaternion=_quat_xyzw(g.quat_wxyz))
        if g.kind == "box":
            shape = rr.Boxes3D(half_sizes=[size], colors=[rgba])
        elif g.kind == "cylinder":
            shape = rr.Cylinders3D(lengths=[2 * size[1]], radii=[size[0]], colors=[rgba])
        elif g.kind == "capsule":
            shape = rr.Capsules3D(lengths=[2 * size[1]], radii=[size[0]], colors=[rgba])
        else:
            shape = rr.Ellipsoids3D(half_sizes=[[size[0]] * 3], colors=[rgba])
        self.rec.log(path, pose, static=True)
        self.rec.log(path, shape, static=True)

    # ------------------------------------------------------------ sink interface
    def write_block(self, time_s: np.ndarray, rows: np.ndarray) -> None:
        """Buffer rows; send them every ``SEND_EVERY_S`` of simulated time (and at :meth:`close`)."""
        t = np.asarray(time_s, float)
        if not len(t):
            return
        self._pending_rows.append((t.copy(), np.array(rows)))  # the caller's buffers may be views
        if t[-1] - self._pending_rows[0][0][0] >= SEND_EVERY_S - 1e-9:
            self._send_pending()

    def write_series(self, name: str, time_s: np.ndarray, values: np.ndarray) -> None:
        if len(time_s):
            self._pending_series.setdefault(name, []).append((np.array(time_s, float), np.array(values, float)))

    def _send_pending(self) -> None:
        if self._pending_rows:
            self._send_rows(np.concatenate([t for t, _ in self._pending_rows]),
                            np.concatenate([r for _, r in self._pending_rows]))
            self._pending_rows = []
        for name, parts in self._pending_series.items():
            self._send_series(name, np.concatenate([t for t, _ in parts]), np.concatenate([v for _, v in parts]))
        self._pending_series = {}

    def _send_rows(self, t: np.ndarray, rows: np.ndarray) -> None:
        rr, rec = self.rr, self.rec
        idx = [rr.TimeColumn("sim_time", duration=t)]
        for k, name in enumerate(self.names):
            if name == "time_s":
                continue
            rec.send_columns(f"/series/{name}", indexes=idx, columns=rr.Scalars.columns(scalars=rows[:, k]))
        # 3D frames at the frame rate
        frames, self._last_frame_t = RigScene.frame_rows(t, self._last_frame_t)
        if frames:
            self._send_frames(t[frames], rows[frames])

    def _send_frames(self, t: np.ndarray, rows: np.ndarray) -> None:
        rr, rec = self.rr, self.rec
        P = self.scene.poses({n: rows[:, k] for k, n in enumerate(self.names)})
        idx = [rr.TimeColumn("sim_time", duration=t)]
        for b in range(1, len(self.bodies)):
            rec.send_columns(f"/rig/{self.bodies[b]}", indexes=idx,
                             columns=rr.Transform3D.columns(translation=P["pos"][:, b],
                                                            quaternion=_quat_xyzw(P["quat_wxyz"][:, b])))
        for e in self.emas:
            col = np.where(P[f"arrow_compression/{e}"][:, None], np.uint8([220, 50, 40]), np.uint8([40, 90, 220]))
            rec.send_columns(f"/rig/forces/{e}", indexes=idx,
                             columns=rr.Arrows3D.columns(origins=P[f"arrow_origin/{e}"],
                                                         vectors=P[f"arrow_vector/{e}"], colors=col))
            if f"status/{e}" in P:  # its health: green, amber while a fault acts, grey once passivated
                rec.send_columns(f"/rig/status/{e}", indexes=idx,
                                 columns=rr.Points3D.columns(positions=P[f"status_pos/{e}"],
                                                             colors=STATUS_PALETTE[P[f"status/{e}"]],
                                                             radii=np.full(len(t), STATUS_RADIUS_M)))

    def _send_series(self, name: str, t: np.ndarray, W: np.ndarray) -> None:
        rr, rec = self.rr, self.rec
        idx = [rr.TimeColumn("sim_time", duration=t)]
        for i in range(W.shape[1]):  # the series' one name, a value an entity
            rec.send_columns(f"/series/{name}/{i:02d}", indexes=idx, columns=rr.Scalars.columns(scalars=W[:, i]))
        m = self.mismatch
        if m is not None and name == m.series and W.shape[1] == m.n_parameters:
            rec.set_time("sim_time", duration=float(t[-1]))
            self._log_surface("/mismatch/surface/identified", lambda x, f: m.evaluate(W[-1], x, f), [40, 160, 90])

    def _log_surface(self, path, fn, color, static=False):
        """A (force, stroke) -> mismatch surface as a line grid in a box of SURFACE_BOX_M, 100 µm full scale."""
        F_r, x_r = self.mismatch.force_range_N, self.mismatch.stroke_range_m
        F = np.linspace(-F_r, F_r, SURFACE_GRID[0])
        X = np.linspace(-0.8 * x_r, 0.8 * x_r, SURFACE_GRID[1])
        FF, XX = np.meshgrid(F, X)
        Z = fn(XX, FF)
        bx, by, bz = SURFACE_BOX_M
        P = np.stack([FF / F_r * bx / 2, XX / x_r * by / 2, Z / 100e-6 * bz / 2], axis=-1)
        strips = [P[i] for i in range(P.shape[0])] + [P[:, j] for j in range(P.shape[1])]
        self.rec.log(path, self.rr.LineStrips3D(strips, colors=[color]), static=static)

    def write_events(self, events: list[dict]) -> None:
        """The run's events (faults applied, alarms, passivations) as a text log on ``/run/events`` at their
        simulated times (a fault at level ERROR, an alarm WARN, a passivation INFO)."""
        rr = self.rr
        level = {"fault": "ERROR", "alarm": "WARN", "passivation": "INFO"}
        for ev in events:
            self.rec.set_time("sim_time", duration=float(ev["time_s"]))
            self.rec.log("/run/events", rr.TextLog(ev["what"], level=level.get(ev["kind"], "INFO")))

    def close(self, status: str, metrics: dict | None = None) -> None:
        self._send_pending()
        text = f"status: {status}\n\n" + (json.dumps(metrics, indent=1, sort_keys=True, default=str) if metrics else "")
        self.rec.log("/run/status", self.rr.TextDocument(text), static=True)
        try:  # a viewer that went away must not hang or fail the run: the log on disk is the record
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except Exception as exc:  # rerun raises its own error types here

            print(f"rigsim: warning: the Rerun stream was not delivered: {exc}", file=sys.stderr)


def blueprint(signal_names, mismatch=None, emas=("ema1", "ema2")):
    """The default layout: the rig, the force fight, forces, positions, currents, the controllers'
    corrections beside the true mismatch and, with a :class:`~rigsim.simulation.controller.MismatchMap`
    ``mismatch``, its series and the identified surface against the true one."""
    import rerun.blueprint as rrb  # rerun-sdk: loaded only where needed

    def each(*signals):
        return [f"/series/{e}/{s}" for s in signals for e in emas]

    series = [
        rrb.TimeSeriesView(name="force fight", contents=["/series/force_fight/**"]),
        rrb.TimeSeriesView(name="actuator forces", contents=each("force_N", "load_cell/force_N")),
        rrb.TimeSeriesView(name="rod positions", contents=each("rod/position_m", "position_ref_m")),
        rrb.TimeSeriesView(name="motor currents", contents=each("motor/current_q_A")),
        rrb.TimeSeriesView(name="corrections vs true mismatch",
                           contents=[f"/series/{n}" for n in signal_names
                                     if n.endswith(("/correction_m", "/identified_mismatch_m"))]
                           + ["/series/truth/mismatch_m"]),
    ]
    left = [rrb.Spatial3DView(name=f"rig (housing motion x{HOUSING_EXAGGERATION:g})", origin="/rig")]
    if mismatch is not None:
        series.append(rrb.TimeSeriesView(name=mismatch.series, origin=f"/series/{mismatch.series}"))
        left.append(rrb.Spatial3DView(name="mismatch surface: identified (green), true (grey)",
                                      origin="/mismatch/surface"))
    left.append(rrb.TextDocumentView(origin="/run/status", name="run"))
    if any(n.startswith("monitor/") for n in signal_names):  # a run with faults or monitors: its events
        left.append(rrb.TextLogView(origin="/run/events", name="events: faults, alarms, passivations"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*left), rrb.Vertical(*series), column_shares=[2, 3]),
                         collapse_panels=False)


def open_recording(name: str, save: str | None = None, addr: str | None = None, spawn: bool = False,
                   bind: str = "127.0.0.1"):
    """A Rerun recording stream to a file (headless), a running viewer at ``addr``, or a spawned viewer
    listening on ``bind`` (loopback unless the user asks for more)."""
    import rerun as rr  # rerun-sdk: loaded only where needed

    rec = rr.RecordingStream("rigsim-" + "".join(ch if ch.isalnum() or ch in "-_" else "-" for ch in name))
    if save:
        rec.save(save)
    elif addr:
        rec.connect_grpc(addr)
    elif spawn:
        require_display()
        rec.connect_grpc(spawn_viewer(bind=bind))
    return rec


FLUSH_TIMEOUT_S = 30.0  # a stream's last flush waits this long for a viewer (rerun's default is forever)
VIEWER_PORT = 9876  # Rerun's own default, so a viewer the user started by hand (`rerun`) is found and reused


def viewer_command(port: int = VIEWER_PORT, bind: str = "127.0.0.1", memory_limit: str = "75%") -> list[str]:
    """The command that starts a Rerun viewer for rigsim. Rerun's own spawn listens on 0.0.0.0 (every
    interface); a simulator's viewer is for this machine, so it binds to loopback unless told otherwise."""
    return [sys.executable, "-m", "rerun_cli", "--port", str(port), "--bind", bind, "--memory-limit", memory_limit,
            "--hide-welcome-screen"]


def _listening(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def spawn_viewer(port: int = VIEWER_PORT, bind: str = "127.0.0.1", wait_s: float = 20.0) -> str:
    """Start a Rerun viewer (or reuse one already listening on ``port``) and return its proxy URL.

    It waits until the viewer listens, and gives up with a clear error if the process ends first (no
    usable display, a missing GPU driver) or never listens: a stream to a viewer that never comes up would
    wait forever."""
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if _listening("127.0.0.1", port):
        return url
    # detached (start_new_session: setsid): the viewer outlives rigsim (as Rerun's detached spawn does)
    # and Ctrl-C in the terminal stops rigsim, not the window the user is looking at
    err_file = tempfile.TemporaryFile()  # a file, not a pipe: a pipe nobody reads would stall the viewer
    proc = subprocess.Popen(viewer_command(port, bind), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=err_file, start_new_session=True)
    deadline, listening_since = time.monotonic() + wait_s, None
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            err_file.seek(0)
            err = [ln for ln in err_file.read().decode(errors="replace").splitlines() if "Error" in ln] or ["no message"]
            raise ScenarioError(f"the Rerun viewer exited at start (code {proc.returncode}): "
                                f"{err[-1].strip()}; record into a file with --rerun-save FILE.rrd "
                                "instead, or stream to a viewer running elsewhere with --rerun-addr")
        if _listening("127.0.0.1", port):
            # a viewer without a usable display listens first and exits a few ms later (winit): wait a
            # moment for that, so the refusal comes here and not as a stream into nothing
            if listening_since is None:
                listening_since = time.monotonic()
            elif time.monotonic() - listening_since > 1.0:
                return url
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    raise ScenarioError(f"the Rerun viewer did not listen on port {port} within {wait_s:g} s; record into a file "
                        "with --rerun-save FILE.rrd instead")


def spawns_viewer(save: str | None, addr: str | None, spawn: bool) -> bool:
    """Whether a recording asked for so spawns a viewer here: a file (``save``) comes first, then a
    running viewer (``addr``), then a spawned one (:func:`open_recording`'s order)."""
    return bool(spawn and not save and not addr)


def require_display() -> None:
    """A spawned viewer needs a display; without one (a headless Linux server, CI) it never comes up and
    the stream waits for it forever: refuse at once, saying what works there."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ScenarioError("no display for a Rerun viewer (DISPLAY and WAYLAND_DISPLAY are unset): record into a "
                            "file with --rerun-save FILE.rrd (rigsim replay: --save FILE.rrd) and open it where there "
                            "is a screen, or stream to a viewer running elsewhere with --rerun-addr")


def sink_for_simulator(sim, rec, exaggeration: float = HOUSING_EXAGGERATION) -> RerunSink:
    from rigsim.model import truth  # MuJoCo, numba, scipy: loaded only where needed

    mismatch = sim.mismatch_map()
    truth_fn = None
    if mismatch is not None:
        imps = sim.imperfections
        truth_fn = lambda x, f: truth.mismatch_m(x, f, imps, sim.builds, sim.rig)  # noqa: E731
    sink = RerunSink(rec, sim.spec.to_xml(), list(sim.log_signals), exaggeration, mismatch=mismatch, truth_fn=truth_fn)
    rec.send_blueprint(blueprint(sim.log_signals, sink.mismatch, sim.ema_names))
    return sink


def replay(log_path, save: str | None = None, addr: str | None = None, spawn: bool = True,
           exaggeration: float = HOUSING_EXAGGERATION, block_s: float = 5.0, bind: str = "127.0.0.1") -> dict:
    """Send a logged run (``log.mcap``) to Rerun; returns {entity path: samples sent} of the series."""
    from rigsim.outputs.mcaplog import read_log  # mcap: loaded only where needed
    from rigsim.simulation.simulator import Simulator  # MuJoCo, numba, scipy: loaded only where needed

    log = read_log(log_path)
    if "model.xml" not in log["attachments"] or "/ema1" not in log["topics"]:
        raise ValueError(f"{log_path}: not a rigsim log (no model.xml attachment or /ema1 channel)")
    # a series (a controller's record on its own time base) is a topic of one repeated field
    series = {tp: signal_of(tp, f) for tp, cols in log["topics"].items() for f in cols
              if f != "log_time_ns" and np.asarray(cols[f]).ndim == 2}
    topics = {tp: cols for tp, cols in log["topics"].items() if tp not in series}
    n = min(len(topics[t]["log_time_ns"]) for t in topics)
    t = topics["/ema1"]["log_time_ns"][:n] * 1e-9
    # a learnt mismatch map and the truth, from the resolved scenario stored in the log
    mismatch, truth_fn, imps_builds = None, None, None
    meta = log["metadata"].get("rigsim", {})
    if "scenario_toml" in meta:
        try:
            sc = scenario_from_dict(tomllib.loads(meta["scenario_toml"]), source=str(log_path))
            sim = Simulator(sc)
            mismatch = sim.mismatch_map()
            if mismatch is not None and mismatch.series in series.values():
                imps_builds = (sim.imperfections, sim.builds, sim.rig)
            else:
                mismatch = None
        except (RigsimError, ValueError, KeyError):  # an old or foreign scenario: signals without the surface
            mismatch = None
    # topic + field is the signal's name (mcaplog): no table needed, a foreign field is named the same way
    names = ["time_s"] + [signal_of(tp, f) for tp in topics for f in topics[tp] if f != "log_time_ns"]
    rows = np.column_stack([t] + [topics[tp][f][:n] for tp in topics for f in topics[tp] if f != "log_time_ns"])
    if imps_builds is not None:
        from rigsim.model import truth  # MuJoCo, numba, scipy: loaded only where needed

        truth_fn = lambda x, f: truth.mismatch_m(x, f, imps_builds[0], imps_builds[1], imps_builds[2])  # noqa: E731
    name = str(log_path)
    rec = open_recording(name, save=save, addr=addr, spawn=spawn and not save and not addr, bind=bind)
    sink = RerunSink(rec, log["attachments"]["model.xml"].decode(), names, exaggeration, mismatch=mismatch,
                     truth_fn=truth_fn)
    rec.send_blueprint(blueprint(names, sink.mismatch, sink.emas))
    step = max(1, int(block_s / max(t[1] - t[0], 1e-9))) if n > 1 else 1
    for a in range(0, n, step):
        sink.write_block(t[a:a + step], rows[a:a + step])
    counts = {f"/series/{nm}": n for nm in names if nm != "time_s"}
    events = log["other_topics"].get("/events")
    if events is not None:  # the run's faults, alarms and passivations (McapLog.write_events)
        sink.write_events([dict(time_s=t * 1e-9, kind=m.name, what=m.message)
                           for t, m in zip(events["log_time_ns"], events["messages"])])
        counts["/run/events"] = len(events["messages"])
    for tp, sname in series.items():
        st = log["topics"][tp]["log_time_ns"] * 1e-9
        V = np.asarray(log["topics"][tp][channel_of(sname)[1]], float)
        for a in range(0, len(st), 50):
            sink.write_series(sname, st[a:a + 50], V[a:a + 50])
        counts.update({f"/series/{sname}/{i:02d}": len(st) for i in range(V.shape[1])})
    status = log["metadata"].get("run_status", {}).get("status", "incomplete (recovered)")
    sink.close(status)
    return counts
