"""A figure's layout as matplotlib draws it: text cut off at the figure's edge, texts drawn over each other,
legends drawn over the data. Every measure is matplotlib's own: the window extents, in the renderer of the
figure as saved, of the texts and legends that were drawn, and the data lines' and markers' points in
display coordinates.

    with checking_layout() as found:   # every figure saved inside, checked as it is saved
        write_figures(...)
    found  # {file name: [problem, ...]}
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

TOLERANCE_PX = 1.0  # a text or a legend may touch an edge or a line by a pixel (antialiasing)


def _drawn(fig):
    """The texts and legends a draw of ``fig`` renders (visible, non-empty), in the figure's renderer."""
    from matplotlib.legend import Legend  # matplotlib: loaded only where needed
    from matplotlib.text import Text

    texts, legends = [], []
    text_draw, legend_draw = Text.draw, Legend.draw

    def record_text(self, renderer):
        if self.get_visible() and self.get_text().strip():
            texts.append(self)
        return text_draw(self, renderer)

    def record_legend(self, renderer):
        if self.get_visible():
            legends.append(self)
        return legend_draw(self, renderer)

    Text.draw, Legend.draw = record_text, record_legend
    try:
        fig.canvas.draw()
    finally:
        Text.draw, Legend.draw = text_draw, legend_draw
    return texts, legends, fig.canvas.get_renderer()


def _inside(outer, inner, tol=TOLERANCE_PX) -> bool:
    return (inner.x0 >= outer.x0 - tol and inner.y0 >= outer.y0 - tol and inner.x1 <= outer.x1 + tol
            and inner.y1 <= outer.y1 + tol)


def _overlap(a, b, tol=TOLERANCE_PX) -> bool:
    return min(a.x1, b.x1) - max(a.x0, b.x0) > tol and min(a.y1, b.y1) - max(a.y0, b.y0) > tol


def _segments_hit(p: np.ndarray, box) -> bool:
    """Whether a polyline of display points ``p`` (n×2; NaN breaks it) passes through ``box`` (Liang–Barsky
    on every segment)."""
    if len(p) == 1:
        return bool(box.x0 < p[0, 0] < box.x1 and box.y0 < p[0, 1] < box.y1)
    a, b = p[:-1], p[1:]
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    a, b = a[ok], b[ok]
    if not len(a):
        return False
    d = b - a
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    hit = np.ones(len(a), bool)
    for pk, qk in ((-d[:, 0], a[:, 0] - box.x0), (d[:, 0], box.x1 - a[:, 0]),
                   (-d[:, 1], a[:, 1] - box.y0), (d[:, 1], box.y1 - a[:, 1])):
        parallel = pk == 0
        hit &= ~(parallel & (qk < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = qk / pk
        t0 = np.where(~parallel & (pk < 0), np.maximum(t0, r), t0)
        t1 = np.where(~parallel & (pk > 0), np.minimum(t1, r), t1)
    return bool(np.any(hit & (t0 <= t1)))


def _data_paths(ax):
    """The data of an axes as display-coordinate polylines (lines, steps) or points (markers, scatter)."""
    from matplotlib.cbook import STEP_LOOKUP_MAP  # matplotlib: loaded only where needed

    out = []
    for line in ax.get_lines():
        xy = np.asarray(line.get_xydata(), float)
        if not line.get_visible() or not len(xy):
            continue
        style = line.get_drawstyle()
        if style in STEP_LOOKUP_MAP and style != "default":
            xy = np.column_stack(STEP_LOOKUP_MAP[style](xy[:, 0], xy[:, 1]))
        p = line.get_transform().transform(xy)
        if line.get_linestyle() in ("None", "none", "", " "):
            out += [p[k:k + 1] for k in range(len(p))]
        else:
            out.append(p)
    for coll in ax.collections:
        offsets = np.asarray(coll.get_offsets(), float)
        if coll.get_visible() and len(offsets) and type(coll).__name__ == "PathCollection":
            p = coll.get_offset_transform().transform(offsets)
            out += [p[k:k + 1] for k in range(len(p))]
    return out


def layout_problems(fig, cut: bool = True) -> list[str]:
    """What is wrong with ``fig``'s layout as drawn: a text outside the figure (``cut``: the figure is saved
    at its own size, not to the tight box of its content), two texts over each other, a legend over a
    data line or marker of any axes (inside that axes' area, where the data is drawn)."""
    texts, legends, renderer = _drawn(fig)
    fig_box = fig.bbox
    boxes = [(t, t.get_window_extent(renderer)) for t in texts]
    problems = []
    if cut:
        problems += [f"text cut off at the figure's edge: {t.get_text()!r}" for t, b in boxes if not _inside(fig_box, b)]
    for i, (t, b) in enumerate(boxes):
        for u, c in boxes[i + 1:]:
            if _overlap(b, c) and not (t.get_rotation() % 180 and u.get_rotation() % 180):
                problems.append(f"texts over each other: {t.get_text()!r} and {u.get_text()!r}")
    for leg in legends:
        lb = leg.get_window_extent(renderer)
        for ax in fig.axes:
            ab = ax.patch.get_window_extent(renderer)
            x0, y0, x1, y1 = max(lb.x0, ab.x0), max(lb.y0, ab.y0), min(lb.x1, ab.x1), min(lb.y1, ab.y1)
            if x1 - x0 <= 2 * TOLERANCE_PX or y1 - y0 <= 2 * TOLERANCE_PX:
                continue
            from matplotlib.transforms import Bbox  # matplotlib: loaded only where needed

            box = Bbox([[x0 + TOLERANCE_PX, y0 + TOLERANCE_PX], [x1 - TOLERANCE_PX, y1 - TOLERANCE_PX]])
            if any(_segments_hit(p, box) for p in _data_paths(ax)):
                title = leg.get_texts()[0].get_text() if leg.get_texts() else ""
                problems.append(f"legend ({title!r}, ...) over the data of the axes {ax.get_ylabel()!r}")
                break
    return problems


@contextlib.contextmanager
def checking_layout():
    """Every figure saved inside the block checked as it is saved (:func:`layout_problems`; a figure saved
    to the tight box of its content is not checked for cut text): {file name: problems}."""
    from matplotlib.figure import Figure  # matplotlib: loaded only where needed

    found: dict[str, list[str]] = {}
    savefig = Figure.savefig

    def checked(self, fname, *args, **kwargs):
        name = "/".join(Path(fname).parts[-2:]) if isinstance(fname, (str, Path)) else str(fname)
        found[name] = found.get(name, []) + layout_problems(self, cut=kwargs.get("bbox_inches") != "tight")
        return savefig(self, fname, *args, **kwargs)

    Figure.savefig = checked
    try:
        yield found
    finally:
        Figure.savefig = savefig
