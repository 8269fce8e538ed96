"""Where and how figures are written — the format and resolution every figure uses — without importing
matplotlib (a run with --no-figures does not pay its slow import)."""

from __future__ import annotations

FIGURE_FORMATS = ("png", "svg", "pdf")
FIGURE_DPI = 200  # raster figures for a report or a journal (>= 200 dpi); svg and pdf are vector
OUTPUT = {"format": "png", "dpi": FIGURE_DPI}


def set_output(fmt: str = "png", dpi: int = FIGURE_DPI) -> None:
    """Every figure from here on as ``fmt`` (png, svg, pdf) at ``dpi`` (raster)."""
    if fmt not in FIGURE_FORMATS:
        raise ValueError(f"figure format {fmt!r}: one of {', '.join(FIGURE_FORMATS)}")
    OUTPUT.update(format=fmt, dpi=int(dpi))
