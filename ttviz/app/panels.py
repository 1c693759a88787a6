"""Pure layout of the side-by-side registration view (Fig. 4's panels): the cells, their captions and the content
kept inside its cell as the camera sees it (numpy only; `draw_registration` hands the results to viser).

A cell is a piece of table: a title band at its top, the panel's content in the middle, a caption band at its
bottom. Captions are sized in scene units (they scale with the figure, whatever the camera's distance) and
wrapped to the cell's width. A point of the content appears over the table where the line of sight from the
camera through it meets the table, so content is clipped there: a grid line standing above the table, seen from
the side or off-centre from above, would otherwise be drawn over the neighbouring cell.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ttviz.errors import InvalidInputError

CAPTION_CHARS = 40  # the longest caption line, in characters: a cell is ~300 px wide at 1600 x 1000
CHAR_EM = 0.65  # a caption character's advance over its font height, generous for the system sans-serif
LINE_EM = 1.25  # a caption line's height over its font height (line box and the label's background padding)
GAP = 0.3  # table between two panels' contents (m)


@dataclass(frozen=True)
class Cell:
    """A panel's piece of table in the world frame: the xy rectangle [lo, hi] (z = 0)."""

    lo: tuple[float, float]
    hi: tuple[float, float]


@dataclass(frozen=True)
class PanelGrid:
    """Where the panels go: cells[i] is panel i's piece of table, content[i] where its content's centre goes
    (between its title band and its caption band); titles and captions are the wrapped lines, font_height their
    font size (m); title_at / caption_at the top-left and bottom-left corners their labels hang from."""

    cells: tuple[Cell, ...]
    content: np.ndarray
    titles: tuple[tuple[str, ...], ...]
    captions: tuple[tuple[str, ...], ...]
    font_height: float
    title_at: np.ndarray
    caption_at: np.ndarray

    @property
    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """The corners of the table the panels cover (what the camera frames)."""
        lo = np.min([c.lo for c in self.cells], axis=0)
        hi = np.max([c.hi for c in self.cells], axis=0)
        return np.array([lo[0], lo[1], 0.0]), np.array([hi[0], hi[1], 0.0])


def wrap_caption(text: str, *, width: int = CAPTION_CHARS) -> tuple[str, ...]:
    """`text` in lines of at most `width` characters, broken at its " · " separators (dropped at a break), its
    " → " ones (kept at the line's end) or else at spaces; a word longer than `width` stays whole."""
    lines: list[str] = []
    line = ""
    for part, sep in re.findall(r"(.+?)( · | → |$)", text):
        for word in _split_long(part, width):
            candidate = line + word
            if line and len(candidate) > width:
                lines.append(line.rstrip(" ·"))
                candidate = word.lstrip()
            line = candidate
        line += sep
    if line.strip():
        lines.append(line.rstrip(" ·"))
    return tuple(lines)


def _split_long(part: str, width: int) -> list[str]:
    """A separator-free piece in words no longer than `width` where it can be (a space keeps to the word after)."""
    words = part.split(" ")
    pieces, piece = [], words[0]
    for word in words[1:]:
        if len(piece) + 1 + len(word) > width:
            pieces.append(piece)
            piece = " " + word
        else:
            piece += " " + word
    return [*pieces, piece]


def panel_grid(
    content_size: tuple[float, float],
    titles: tuple[str, ...],
    captions: tuple[str, ...],
    *,
    columns: int = 3,
) -> PanelGrid:
    """Lay `len(titles)` panels out row by row (`columns` per row, rows towards -y, each row centred on x = 0, the
    grid on the origin), each cell fitting content `content_size` (x, y extent, m) between its wrapped title and
    caption."""
    n = len(titles)
    if n == 0 or len(captions) != n or columns < 1:
        raise InvalidInputError(f"panels: expected one caption per title and columns >= 1, got {n}, {len(captions)}")
    wrapped_titles = tuple(wrap_caption(t) for t in titles)
    wrapped_captions = tuple(wrap_caption(c) for c in captions)
    cell_w = content_size[0] + GAP
    font = (cell_w - GAP / 2) / (CAPTION_CHARS * CHAR_EM)
    line = LINE_EM * font
    title_band = line * max(len(t) for t in wrapped_titles)
    caption_band = line * max(len(c) for c in wrapped_captions)
    cell_h = content_size[1] + GAP + title_band + caption_band
    i = np.arange(n)
    col, row = i % columns, i // columns
    n_rows = (n + columns - 1) // columns
    in_row = np.minimum(columns, n - row * columns)  # a last, shorter row is centred under the others
    x = (col - (in_row - 1) / 2) * cell_w
    y = ((n_rows - 1) / 2 - row) * cell_h
    inset = 0.025  # a strip of the room's background between two cells
    half = np.array([cell_w / 2 - inset, cell_h / 2 - inset])
    cells = tuple(Cell((float(cx - half[0]), float(cy - half[1])), (float(cx + half[0]), float(cy + half[1])))
                  for cx, cy in zip(x, y, strict=True))  # fmt: skip
    content = np.stack([x, y + (caption_band - title_band) / 2, np.zeros(n)], axis=1)
    pad = inset + font / 4
    z = np.full(n, 0.01)  # just above the table
    title_at = np.stack([x - half[0] + pad, y + half[1] - pad, z], axis=1)
    caption_at = np.stack([x - half[0] + pad, y - half[1] + pad, z], axis=1)
    return PanelGrid(cells, content, wrapped_titles, wrapped_captions, float(font), title_at, caption_at)


def seen_on_table(points: np.ndarray, eye: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Where the line of sight from `eye` through each (..., 3) point meets the table (z = 0): the table point
    it is drawn over, (..., 2); and each point's height below the eye (..., ), > 0 for a point the eye sees
    from above. eye None: straight down from infinitely far (the table point under it)."""
    p = np.asarray(points, dtype=np.float64)
    if eye is None:
        return p[..., :2].copy(), np.ones(p.shape[:-1])
    e = np.asarray(eye, dtype=np.float64)
    below = e[2] - p[..., 2]
    scale = e[2] / np.where(below > 1e-9, below, np.nan)
    return e[:2] + scale[..., None] * (p[..., :2] - e[:2]), below


def points_in_cell(points: np.ndarray, cell: Cell, *, eye: np.ndarray | None) -> np.ndarray:
    """(N,) bool: which (N, 3) world points `eye` sees over `cell`."""
    xy, below = seen_on_table(points, eye)
    with np.errstate(invalid="ignore"):
        return (below > 1e-9) & np.all((xy >= cell.lo) & (xy <= cell.hi), axis=-1)


@dataclass(frozen=True)
class ClippedSegments:
    """The parts of segments seen over a cell: segments (K', 2, 3), and source (K',) the input segment each
    part is of (to take its colour)."""

    segments: np.ndarray
    source: np.ndarray


def clip_to_cell(segments: np.ndarray, cell: Cell, *, eye: np.ndarray | None) -> ClippedSegments:
    """The part of each (K, 2, 3) world segment that `eye` sees over `cell`: a segment partly outside is cut where
    its line of sight crosses the cell's border (Liang-Barsky on its image on the table, mapped back along it)."""
    s = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 3)
    xy, below = seen_on_table(s, eye)
    a, d = xy[:, 0], xy[:, 1] - xy[:, 0]
    lo, hi = np.asarray(cell.lo), np.asarray(cell.hi)
    u0, u1 = np.zeros(len(s)), np.ones(len(s))
    keep = np.all(below > 1e-9, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for p, q in ((-d, a - lo), (d, hi - a)):
            for k in range(2):
                parallel = p[:, k] == 0
                keep &= ~(parallel & (q[:, k] < 0))
                r = q[:, k] / p[:, k]
                u0 = np.where(~parallel & (p[:, k] < 0), np.maximum(u0, r), u0)
                u1 = np.where(~parallel & (p[:, k] > 0), np.minimum(u1, r), u1)
    keep &= u0 <= u1
    idx = np.flatnonzero(keep)
    # The image on the table of the point at s along a segment is at u = s b1 / ((1 - s) b0 + s b1) along its
    # image (b: heights below the eye), so the point at image parameter u is at s = u b0 / ((1 - u) b1 + u b0).
    b0, b1 = below[idx, 0], below[idx, 1]

    def along(u: np.ndarray) -> np.ndarray:
        return u * b0 / ((1 - u) * b1 + u * b0)

    start, end = s[idx, 0], s[idx, 1]
    ends = [start + along(u)[:, None] * (end - start) for u in (u0[idx], u1[idx])]
    return ClippedSegments(np.stack(ends, axis=1), idx)
