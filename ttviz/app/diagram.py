"""A settled rope's crossing diagram as an image (matplotlib, off screen): the knot verdict the app's rollouts show."""

from __future__ import annotations

import numpy as np

from ttviz.palette import ROPE_RGB


def crossing_diagram(nodes: np.ndarray, *, title: str, size_px: tuple[int, int] = (320, 260)) -> np.ndarray:
    """(H, W, 3) uint8 image of the rope (V, 3) seen from above with its crossings (`ttviz.knots.crossings`)
    numbered in the order the rope reaches them; green: positive, red: negative; the under strand is broken."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ttviz.knots import crossings

    found = crossings(nodes)
    dpi = 100
    fig, ax = plt.subplots(figsize=(size_px[0] / dpi, size_px[1] / dpi), dpi=dpi)
    try:
        xy = np.asarray(nodes)[:, :2]
        ax.plot(xy[:, 0], xy[:, 1], color=np.asarray(ROPE_RGB) / 255, lw=2.5, solid_capstyle="round")
        ax.plot(*xy[0], "o", color="k", ms=4)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        arc /= max(arc[-1], 1e-12)
        for n, c in enumerate(found, start=1):
            # The under strand is drawn broken: a white gap around the crossing, then the over strand on top.
            for frac, colour, lw in ((c.under_arc, "white", 6.0), (c.over_arc, np.asarray(ROPE_RGB) / 255, 2.5)):
                near = np.abs(arc - frac) < 0.025
                ax.plot(xy[near, 0], xy[near, 1], color=colour, lw=lw, solid_capstyle="butt")
            ax.annotate(
                str(n),
                c.position[:2],
                color="green" if c.sign > 0 else "red",
                fontsize=8,
                xytext=(4, 4),
                textcoords="offset points",
            )
        ax.set_title(title, fontsize=8)
        ax.set_aspect("equal")
        ax.axis("off")
        fig.tight_layout(pad=0.2)
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    finally:
        plt.close(fig)
