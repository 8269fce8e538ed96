"""Rerun: live streaming of a run, and replay of a logged one (``rigsim replay RUN/log.mcap``).

What is sent (timeline ``sim_time``, simulated seconds; everything in blocks with ``send_columns``):

- ``/rig``: a 3D view built from the MJCF geometry (boxes, cylinders, capsules of every geom), each
  body posed by MuJoCo's own kinematics from the logged joint positions at ``FRAME_RATE_HZ``, each EMA's
  housing and horn in its colour (:mod:`rigsim.outputs.palette`). The housings move micrometres on their
  attachment springs: their displacement is drawn multiplied by ``exaggeration`` (default
  ``HOUSING_EXAGGERATION``); rods and surface move as simulated. The load in each surface link is an
  arrow at the rod end along the actuator axis, ``ARROW_M_PER_N`` long per newton, red in compression,
  blue in tension.
- ``/series/<signal>``: every logged signal as a time series (positions, speeds, currents, voltages,
  load-cell and true forces, force fight, references, corrections, true mismatch), labelled by its
  quantity and unit (:func:`short_label`), in its EMA's or group's colour and its kind's style
  (:func:`series_style`), with its description, unit and kind beside (``AnyValues``); all of them in
  the ``/run/signals`` table.
- ``/series/<name>/<i>``: a controller's series (the GRNN weights: ``/series/grnn/weights_m/<i>``).
- ``/mismatch/surface``: with a controller that learns the position mismatch
  (:class:`~rigsim.simulation.controller.MismatchMap`, the GRNN), its identified surface over (force,
  stroke) as a line grid at each sample of its series (``identified``, at most ``FRAME_RATE_HZ``), beside
  the mismatch the scenario injected (``true``, static): how well the learning finds the injected mismatch.
- A default blueprint arranging them (:func:`blueprint`), a fixed y range for a plot whose series are
  numerically constant (:func:`constant_ranges`).
"""

from __future__ import annotations

import math
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
import tomllib

import numpy as np

from rigsim.engine.signals import (EMA_SIGNALS, HEALTH_EMA_SIGNALS, HEALTH_RIG_SIGNALS, RIG_SIGNALS, TRUTH_SIGNALS,
                                   channel_of, signal_of)
from rigsim.outputs.palette import GROUP_RGB, OTHER_RGB, ema_rgb, styled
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


# the blocks whose signals are the simulated truth (the plant's states, the injected mismatch), not a
# sensor's reading, a demand or an estimate
TRUE_BLOCKS = ("MuJoCo", "drivetrain", "motor", "load control", "truth")
CONSTANT_RELATIVE = 1e-9  # a series whose peak-to-peak is below this of its unit's largest |value| is constant


def quantity_kind(name: str, block: str = "") -> str:
    """What a signal is (:data:`rigsim.outputs.palette.KIND_STYLE`), from the words of its name and the block
    that writes it: a ``reference`` or demand, an ``estimate`` (identified), ``measured`` (a sensor's),
    ``true`` (the plant's state or the injected truth), else ``plain``."""
    words = set(re.split(r"[/_]", name))
    if words & {"ref", "reference", "demand"}:
        return "reference"
    if words & {"identified", "estimate", "estimated"}:
        return "estimate"
    if block == "sensors" or words & {"measured", "meas"}:
        return "measured"
    if block in TRUE_BLOCKS or words & {"true", "truth"}:
        return "true"
    return "plain"


def short_label(name: str, unit: str | None) -> str:
    """A legend's label: the quantity from the signal's name with its unit (``ema1/rod/position_m`` ->
    ``EMA 1 rod position [m]``, ``force_fight/true_N`` -> ``force fight true [N]``)."""
    parts = name.split("/")
    k = ema_number(parts[0])
    head, rest = (f"EMA {k} ", parts[1:]) if k is not None and len(parts) > 1 else ("", parts)
    if unit and unit != "-":
        suffix = "_" + re.sub(r"[·/]", "_", unit)
        rest = [p[: -len(suffix)] if p.endswith(suffix) and len(p) > len(suffix) else p for p in rest]
    words = " ".join(p.replace("_", " ") for p in rest)
    return head + words + (f" [{unit}]" if unit and unit != "-" else "")


def series_style(name: str, entry: dict | None = None) -> dict:
    """A series' look in the plots: ``label`` (:func:`short_label`), ``description`` (the catalogue's
    sentence), ``unit``, ``kind`` (:func:`quantity_kind`), ``colour`` (the EMA's, or its rig-wide group's,
    :mod:`rigsim.outputs.palette`, styled by its kind) and line ``width``. ``entry``: the signal's row of
    the run's catalogue (:meth:`rigsim.simulation.simulator.Simulator.signal_catalogue`); None: the static
    signal table's, or the name alone."""
    if entry is None:
        entry = _table_entry(name)
    unit, block = (entry or {}).get("unit"), (entry or {}).get("block", "")
    head = name.split("/")[0]
    k = ema_number(head)
    base = ema_rgb(k) if k is not None else GROUP_RGB.get(head, OTHER_RGB)
    kind = quantity_kind(name, block)
    colour, width = styled(base, kind)
    return dict(label=short_label(name, unit), description=(entry or {}).get("description", ""), unit=unit or "",
                kind=kind, colour=colour, width=width)


def _table_entry(name: str) -> dict | None:
    head, _, rest = name.partition("/")
    if ema_number(head) is not None:
        sig = next((s for s in EMA_SIGNALS + HEALTH_EMA_SIGNALS if s.name == rest), None)
    else:
        sig = next((s for s in RIG_SIGNALS + TRUTH_SIGNALS + HEALTH_RIG_SIGNALS if s.name == name), None)
    return None if sig is None else dict(unit=sig.unit, description=sig.description, block=sig.block)


def constant_ranges(views: dict[str, list[str]], stats: dict[str, tuple[float, float]],
                    units: dict[str, str]) -> dict[str, tuple[float, float]]:
    """A fixed y range for each view whose series are all numerically constant (``stats``: name -> (min,
    max)): peak-to-peak below ``CONSTANT_RELATIVE`` of the largest |value| of any series of the same unit.
    Rerun's auto-range would zoom into the last bits of such a series (1.7e-18 m drawn as a square wave);
    the range is the values' middle ± the largest of their spread, their magnitude and a thousandth of
    their unit's scale (1 where everything is 0)."""
    scale: dict[str, float] = {}
    for n, (lo, hi) in stats.items():
        u = units.get(n, n)
        scale[u] = max(scale.get(u, 0.0), abs(lo), abs(hi))
    out = {}
    for view, names in views.items():
        have = [n for n in names if n in stats]
        if not have:
            continue
        if all(stats[n][1] - stats[n][0] <= CONSTANT_RELATIVE * scale[units.get(n, n)] for n in have):
            lo, hi = min(stats[n][0] for n in have), max(stats[n][1] for n in have)
            s = max(scale[units.get(n, n)] for n in have)
            mid = 0.5 * (lo + hi)
            half = max(hi - lo, abs(mid), 1e-3 * s) or 1.0
            out[view] = (mid - half, mid + half)
    return out


class RerunSink:
    """A sink of :meth:`rigsim.simulation.simulator.Simulator.run` (and of :func:`replay`) writing into a Rerun recording."""

    def __init__(self, rec, model_xml: str, signal_names: list[str], exaggeration: float = HOUSING_EXAGGERATION,
                 mismatch=None, truth_fn=None, catalogue: list[dict] | None = None):
        """``mismatch``: a controller's :class:`~rigsim.simulation.controller.MismatchMap`, drawn with
        ``truth_fn(stroke_m, force_N)``, the injected mismatch [m] (both or neither). ``catalogue``: the
        run's signals with units and descriptions (:meth:`~rigsim.simulation.simulator.Simulator.signal_catalogue`;
        None: the static signal table's)."""
        import rerun as rr  # rerun-sdk: loaded only where needed

        self.rr, self.rec = rr, rec
        self.names = list(signal_names)
        self.catalogue = {c["name"]: c for c in catalogue or []}
        self.scene = RigScene(model_xml, exaggeration)
        self.mismatch = mismatch if truth_fn is not None else None
        self._last_frame_t = -math.inf
        self._last_surface_t = -math.inf
        self._pending_rows: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_series: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
        self.stats: dict[str, tuple[float, float]] = {}  # series -> (min, max) of the values sent
        self.units: dict[str, str] = {}
        self.styles: dict[str, dict] = {}  # series -> series_style
        self._layout = None  # (the blueprint's arguments, the ranges sent in it)
        rec.log("/rig", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.bodies = self.scene.bodies
        self.emas = self.scene.emas
        for g in self.scene.geoms():
            self._log_geom(g)
        for name in self.names:
            if name != "time_s":
                self._log_style(name, name)
        self._log_signal_table()
        if self.mismatch is not None:
            self._log_surface("/mismatch/surface/true", truth_fn, [0.6, 0.6, 0.6], static=True)

    def _entry(self, name: str) -> dict | None:
        return self.catalogue.get(name) or _table_entry(name)

    def _log_style(self, entity: str, signal: str, suffix: str = "") -> None:
        """A series' short label, colour and width (SeriesLines) and, beside them on the entity, its
        description and unit (AnyValues: the selection panel shows them)."""
        rr = self.rr
        st = series_style(signal, self._entry(signal))
        if suffix:  # one value of a controller's series (a GRNN weight): Rerun's own colour per entity
            st = dict(st, label=short_label(f"{signal}/{suffix}", st["unit"]), colour=None)
        self.styles[entity], self.units[entity] = st, st["unit"]
        self.rec.log(f"/series/{entity}", rr.SeriesLines(names=[st["label"]], widths=[st["width"]],
                                                         colors=None if st["colour"] is None else [st["colour"]]),
                     static=True)
        self.rec.log(f"/series/{entity}", rr.AnyValues(description=st["description"] or st["label"],
                                                       unit=st["unit"], signal=signal, kind=st["kind"]), static=True)

    def _log_signal_table(self) -> None:
        """Every series' label, unit and description in one document (``/run/signals``)."""
        rows = [f"| `{n}` | {st['label']} | {st['kind']} | {st['description']} |" for n, st in self.styles.items()]
        text = "| signal | label | kind | description |\n|---|---|---|---|\n" + "\n".join(rows)
        self.rec.log("/run/signals", self.rr.TextDocument(text, media_type=self.rr.MediaType.MARKDOWN), static=True)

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
        lo, hi = np.nanmin(rows, axis=0), np.nanmax(rows, axis=0)
        for k, name in enumerate(self.names):
            if name == "time_s":
                continue
            rec.send_columns(f"/series/{name}", indexes=idx, columns=rr.Scalars.columns(scalars=rows[:, k]))
            self._add_stats(name, lo[k], hi[k])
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

    def _add_stats(self, name: str, lo: float, hi: float) -> None:
        if name in self.stats:
            lo, hi = min(lo, self.stats[name][0]), max(hi, self.stats[name][1])
        self.stats[name] = (float(lo), float(hi))

    def _send_series(self, name: str, t: np.ndarray, W: np.ndarray) -> None:
        rr, rec = self.rr, self.rec
        idx = [rr.TimeColumn("sim_time", duration=t)]
        lo, hi = np.nanmin(W, axis=0), np.nanmax(W, axis=0)
        for i in range(W.shape[1]):  # the series' one name, a value an entity
            entity = f"{name}/{i:02d}"
            if entity not in self.styles:
                self._log_style(entity, name, f"{i:02d}")
            rec.send_columns(f"/series/{entity}", indexes=idx, columns=rr.Scalars.columns(scalars=W[:, i]))
            self._add_stats(entity, lo[i], hi[i])
        m = self.mismatch
        if m is not None and name == m.series and W.shape[1] == m.n_parameters:
            # the identified surface as it learns: at each sample of the weights (at most FRAME_RATE_HZ)
            frames, self._last_surface_t = RigScene.frame_rows(t, self._last_surface_t)
            for j in frames:
                rec.set_time("sim_time", duration=float(t[j]))
                self._log_surface("/mismatch/surface/identified", lambda x, f, w=W[j]: m.evaluate(w, x, f),
                                  [40, 160, 90])

    def send_layout(self, signal_names, emas) -> None:
        """Send the default blueprint (:func:`blueprint`), with a fixed y range for each view whose series
        are all numerically constant so far (:func:`constant_ranges`); :meth:`close` sends it again if
        the whole run's data asks for other ranges."""
        views = series_views(signal_names, self.mismatch, emas)
        ranges = constant_ranges(views, self.stats, self.units)
        self.rec.send_blueprint(blueprint(signal_names, self.mismatch, emas, y_ranges=ranges))
        self._layout = (signal_names, emas, ranges)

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
        if self._layout is not None:  # a live run: the constant series are known at its end
            signal_names, emas, ranges = self._layout
            if constant_ranges(series_views(signal_names, self.mismatch, emas), self.stats, self.units) != ranges:
                self.send_layout(signal_names, emas)
        text = f"status: {status}\n\n" + (json.dumps(metrics, indent=1, sort_keys=True, default=str) if metrics else "")
        self.rec.log("/run/status", self.rr.TextDocument(text), static=True)
        try:  # a viewer that went away must not hang or fail the run: the log on disk is the record
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except Exception as exc:  # rerun raises its own error types here

            print(f"rigsim: warning: the Rerun stream was not delivered: {exc}", file=sys.stderr)


def series_views(signal_names, mismatch=None, emas=("ema1", "ema2")) -> dict[str, list[str]]:
    """The default layout's time-series views: {view name: the series it shows}, in order."""
    have = set(signal_names)

    def each(*signals):
        return [n for s in signals for e in emas if (n := f"{e}/{s}") in have]

    views = {
        "force fight": [n for n in signal_names if n.startswith("force_fight/")],
        "actuator forces": each("force_N", "load_cell/force_N"),
        "rod positions": each("rod/position_m", "position_ref_m"),
        "motor currents": each("motor/current_q_A"),
        "corrections vs true mismatch": [n for n in signal_names if n.endswith(("/correction_m", "/identified_mismatch_m"))]
        + [n for n in ("truth/mismatch_m",) if n in have],
    }
    if mismatch is not None:
        views[mismatch.series] = [f"{mismatch.series}/{i:02d}" for i in range(mismatch.n_parameters)]
    return views


def blueprint(signal_names, mismatch=None, emas=("ema1", "ema2"), y_ranges=None):
    """The default layout: the rig, the force fight, forces, positions, currents, the controllers'
    corrections beside the true mismatch and, with a :class:`~rigsim.simulation.controller.MismatchMap`
    ``mismatch``, its series and the identified surface against the true one. ``y_ranges``: {view name:
    (low, high)}, a fixed y range (:func:`constant_ranges`); the other views range over their data. The
    time cursor follows the latest data (a recording opens at its end)."""
    import rerun.blueprint as rrb  # rerun-sdk: loaded only where needed

    y_ranges = y_ranges or {}
    series = []
    for name, names in series_views(signal_names, mismatch, emas).items():
        kw = {}
        if name in y_ranges:
            kw["axis_y"] = rrb.ScalarAxis(range=y_ranges[name], zoom_lock=False)
        if mismatch is not None and name == mismatch.series:  # one line per weight: a legend would cover them
            kw["plot_legend"] = rrb.PlotLegend(visible=False)
        else:
            kw["plot_legend"] = rrb.PlotLegend(corner=rrb.components.Corner2D.LeftTop)
        series.append(rrb.TimeSeriesView(name=name, contents=[f"/series/{n}" for n in names], **kw))
    left = [rrb.Spatial3DView(name=f"rig (housing motion x{HOUSING_EXAGGERATION:g})", origin="/rig")]
    shares = [3.0]
    if mismatch is not None:
        left.append(rrb.Spatial3DView(name="mismatch surface: identified (green), true (grey)",
                                      origin="/mismatch/surface"))
        shares.append(3.0)
    left.append(rrb.Tabs(rrb.TextDocumentView(origin="/run/status", name="run"),
                         rrb.TextDocumentView(origin="/run/signals", name="signals: labels, descriptions")))
    shares.append(1.0)
    if any(n.startswith("monitor/") for n in signal_names):  # a run with faults or monitors: its events
        left.append(rrb.TextLogView(origin="/run/events", name="events: faults, alarms, passivations"))
        shares.append(1.5)
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*left, row_shares=shares), rrb.Vertical(*series),
                                        column_shares=[2, 3]),
                         rrb.TimePanel(state="collapsed", play_state="following"),
                         rrb.SelectionPanel(state="collapsed"), collapse_panels=False)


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
    sink = RerunSink(rec, sim.spec.to_xml(), list(sim.log_signals), exaggeration, mismatch=mismatch, truth_fn=truth_fn,
                     catalogue=sim.signal_catalogue())
    sink.send_layout(list(sim.log_signals), sim.ema_names)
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
    mismatch, truth_fn, imps_builds, catalogue = None, None, None, None
    meta = log["metadata"].get("rigsim", {})
    if "scenario_toml" in meta:
        try:
            sc = scenario_from_dict(tomllib.loads(meta["scenario_toml"]), source=str(log_path))
            sim = Simulator(sc)
            catalogue = sim.signal_catalogue()  # the controllers' signals' units and descriptions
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
                     truth_fn=truth_fn, catalogue=catalogue)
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
    sink._send_pending()
    sink.send_layout(names, sink.emas)  # after the data: the constant series' ranges known
    status = log["metadata"].get("run_status", {}).get("status", "incomplete (recovered)")
    sink.close(status)
    return counts
