"""What a plot drew, for scripts and tests: one dict per panel (not real-time code).

``panel(fig, ax, name)`` after ``fig.canvas.draw()``: title, axis labels, scales, limits, the
number of drawn lines, the legend's texts, the other texts, and the panel's pixel box in the
saved PNG (``[x0, y0, x1, y1]``, origin top left, when saved at the figure's own dpi).
"""

from __future__ import annotations

import math


def panel(fig, ax, name: str) -> dict:
    bb = ax.get_window_extent()
    h = fig.bbox.height
    leg = ax.get_legend()
    return {"name": name, "title": ax.get_title(), "xlabel": ax.get_xlabel(),
            "ylabel": ax.get_ylabel(), "xscale": ax.get_xscale(), "yscale": ax.get_yscale(),
            "xlim": [float(v) for v in ax.get_xlim()], "ylim": [float(v) for v in ax.get_ylim()],
            "lines": sum(1 for ln in ax.get_lines() if len(ln.get_xdata())),
            "legend": [t.get_text() for t in leg.get_texts()] if leg is not None else [],
            "texts": [t.get_text() for t in ax.texts],
            "bbox_px": [int(bb.x0), int(h - bb.y1), int(math.ceil(bb.x1)), int(math.ceil(h - bb.y0))]}


def figure(fig, panels: dict) -> dict:
    """``{"png_size": [w, h], "panels": [...]}`` for ``panels = {name: ax}`` (draws first)."""
    fig.canvas.draw()
    return {"png_size": [int(round(fig.bbox.width)), int(round(fig.bbox.height))],
            "panels": [panel(fig, ax, n) for n, ax in panels.items()]}
