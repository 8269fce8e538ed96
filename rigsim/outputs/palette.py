"""The colours of a run's outputs, defined once: each EMA's colour (the Rerun viewer's 3D rig and plots,
the Foxglove scene, the matplotlib figures), the colours of the rig-wide signal groups, and the style of
each kind of quantity within a plot (true, measured, reference, estimate).

The EMA colours are matplotlib's first four (tab10 C0..C3: blue, orange, green, red); the rig-wide groups
take tab10's others, so no group shares a hue with an EMA.
"""

from __future__ import annotations

RGB = tuple[int, int, int]

# EMA 1..4 (8-bit RGB): matplotlib's tab10 C0..C3
EMA_RGB: tuple[RGB, ...] = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40))
# the rig-wide signals by their first path part (tab10 C4..C9; grey for the injected truth)
GROUP_RGB: dict[str, RGB] = {
    "force_fight": (148, 103, 189),  # C4 purple
    "surface": (227, 119, 194),      # C6 pink
    "truth": (170, 170, 170),        # C7 grey, lightened for the viewer's dark background
    "feedback": (23, 190, 207),      # C9 cyan
    "feedforward": (188, 189, 34),   # C8 olive
    "monitor": (196, 156, 148),      # C5 brown, lightened
}
OTHER_RGB: RGB = (200, 200, 200)

# a quantity's kind -> (the base colour's blend, line width in points): a blend > 0 mixes toward white
# (lighter), < 0 toward black (darker). Rerun's series lines are solid (no dashes in SeriesLines), so the
# kind is told by lightness and width: the measured value in the base colour, the reference or demand
# lighter and thin, the true value darker and wide (it stays visible under a measured line on top of it),
# an estimate half-light.
KIND_STYLE: dict[str, tuple[float, float]] = {
    "measured": (0.0, 1.5),
    "reference": (0.55, 1.0),
    "true": (-0.35, 2.75),
    "estimate": (0.3, 1.0),
    "plain": (0.0, 1.5),
}


def ema_rgb(k: int) -> RGB:
    """EMA ``k``'s colour (1-based, as ``ema1``); a fifth EMA takes the first's again."""
    return EMA_RGB[(k - 1) % len(EMA_RGB)]


def ema_hex(k: int) -> str:
    """EMA ``k``'s colour as matplotlib's ``#rrggbb``."""
    return "#%02x%02x%02x" % ema_rgb(k)


def blend(rgb: RGB, f: float) -> RGB:
    """``rgb`` mixed with white (``f`` > 0) or black (``f`` < 0) by ``|f|``."""
    target = 255 if f > 0 else 0
    return tuple(int(round(c + abs(f) * (target - c))) for c in rgb)  # type: ignore[return-value]


def styled(rgb: RGB, kind: str) -> tuple[RGB, float]:
    """The colour and line width of a quantity of ``kind`` (:data:`KIND_STYLE`) drawn in ``rgb``."""
    f, width = KIND_STYLE[kind]
    return blend(rgb, f), width
