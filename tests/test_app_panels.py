"""The side-by-side layout (Fig. 4's panels): captions wrapped to their cell, content clipped to its cell as the
camera sees it (no viser, no browser)."""

from __future__ import annotations

import numpy as np
import pytest

from ttviz.app import panels, scene
from ttviz.app.panels import Cell
from ttviz.errors import InvalidInputError

TITLE = "(e) Rope-aware (arc length) · cost 7.67 · stretch p95 8.87× · grasps ≤ 3 mm off the rope"
CHAIN = "demo00.step1 → demo00.step1+halfway → test (derived state made in simulation)"


def test_captions_wrap_at_their_separators() -> None:
    title = panels.wrap_caption(TITLE)
    assert title == ("(e) Rope-aware (arc length) · cost 7.67", "stretch p95 8.87×", "grasps ≤ 3 mm off the rope")
    assert " · ".join(title) == TITLE  # a break drops the separator only
    chain = panels.wrap_caption(CHAIN)
    assert chain == ("demo00.step1 → demo00.step1+halfway →", "test (derived state made in simulation)")
    assert panels.wrap_caption("(a) demonstration") == ("(a) demonstration",)
    assert all(len(line) <= panels.CAPTION_CHARS for line in (*title, *chain))
    assert panels.wrap_caption("x" * 50) == ("x" * 50,)  # a word longer than a line stays whole


def test_panel_grid_fits_captions_and_content_in_each_cell() -> None:
    grid = panels.panel_grid((1.0, 0.4), ("(a) demonstration", *[TITLE] * 4), ("state d0", *[CHAIN] * 4))
    assert len(grid.cells) == 5 and grid.titles[1] == panels.wrap_caption(TITLE)
    widths = {round(c.hi[0] - c.lo[0], 9) for c in grid.cells}
    (width,) = widths
    # The longest caption line at the generous character width fits the cell (its width, less the padding).
    longest = max(len(line) for lines in (*grid.titles, *grid.captions) for line in lines)
    assert longest * panels.CHAR_EM * grid.font_height < width - 2 * (grid.title_at[0, 0] - grid.cells[0].lo[0])
    for i, cell in enumerate(grid.cells):
        lo, hi = np.array(cell.lo), np.array(cell.hi)
        # The content's box (1.0 x 0.4 about its centre) is in the cell, below the title band, above the caption.
        c, half = grid.content[i, :2], np.array([0.5, 0.2])
        assert np.all(c - half >= lo) and np.all(c + half <= hi)
        title_bottom = grid.title_at[i, 1] - panels.LINE_EM * grid.font_height * len(grid.titles[i])
        caption_top = grid.caption_at[i, 1] + panels.LINE_EM * grid.font_height * len(grid.captions[i])
        assert c[1] + 0.2 <= title_bottom and c[1] - 0.2 >= caption_top
        assert np.all(grid.title_at[i, :2] > lo) and np.all(grid.title_at[i, :2] < hi)
    # Three to a row, no two cells overlapping.
    for a in range(5):
        for b in range(a + 1, 5):
            ca, cb = grid.cells[a], grid.cells[b]
            apart = ca.hi[0] <= cb.lo[0] or cb.hi[0] <= ca.lo[0] or ca.hi[1] <= cb.lo[1] or cb.hi[1] <= ca.lo[1]
            assert apart, (a, b)
    # Symmetric about both axes: the last row's two panels centred under the three (the camera frames it centred).
    centres = np.array([[(c.lo[0] + c.hi[0]) / 2, (c.lo[1] + c.hi[1]) / 2] for c in grid.cells])
    np.testing.assert_allclose(centres[3:, 0], [-width / 2 - 0.025, width / 2 + 0.025], atol=1e-9)
    lo, hi = grid.box
    np.testing.assert_allclose(lo[:2], -hi[:2], atol=1e-9)
    assert lo[0] == min(c.lo[0] for c in grid.cells) and hi[1] == max(c.hi[1] for c in grid.cells)
    with pytest.raises(InvalidInputError):
        panels.panel_grid((1.0, 0.4), ("a", "b"), ("c",))


def test_content_is_clipped_where_the_camera_sees_it_over_its_cell() -> None:
    cell = Cell((-0.5, -0.5), (0.5, 0.5))
    eye = np.array([0.0, 0.0, 2.0])
    # A segment at height 1 m from x = 0 to 0.4: seen from 2 m above the origin it covers x = 0 .. 0.8 on the table.
    seg = np.array([[[0.0, 0.0, 1.0], [0.4, 0.0, 1.0]]])
    cut = panels.clip_to_cell(seg, cell, eye=eye)
    np.testing.assert_allclose(cut.segments, [[[0.0, 0.0, 1.0], [0.25, 0.0, 1.0]]], atol=1e-12)
    # Straight down (no eye) it is inside whole; a segment wholly outside goes, one crossing is cut at the border.
    np.testing.assert_allclose(panels.clip_to_cell(seg, cell, eye=None).segments, seg)
    segs = np.array([[[0.6, 0.0, 0.0], [0.9, 0.0, 0.0]], [[-0.9, 0.1, 0.0], [0.0, 0.1, 0.0]]])
    cut = panels.clip_to_cell(segs, cell, eye=eye)
    assert list(cut.source) == [1]
    np.testing.assert_allclose(cut.segments, [[[-0.5, 0.1, 0.0], [0.0, 0.1, 0.0]]], atol=1e-12)
    # A sloping segment is cut where its line of sight crosses the border, not where its foot does.
    slope = np.array([[[0.0, 0.0, 0.0], [0.5, 0.0, 1.0]]])  # seen at x = 0 .. 1.0 on the table
    (cut_end,) = panels.clip_to_cell(slope, cell, eye=eye).segments[:, 1]
    seen, _ = panels.seen_on_table(cut_end, eye)
    assert seen[0] == pytest.approx(0.5) and 0 < cut_end[0] < 0.5
    # Every camera: the clipped parts are seen inside the cell, from the side too.
    rng = np.random.default_rng(0)
    many = rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 0.2], size=(400, 2, 3))
    for preset in ("top", "side"):
        pose = scene.camera_framing(np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 0.0]), preset, fov=0.9,
                                    aspect=1.5, covered=0.2)  # fmt: skip
        cut = panels.clip_to_cell(many, cell, eye=pose.position)
        seen, below = panels.seen_on_table(cut.segments, pose.position)
        assert len(cut.segments) > 50 and np.all(below > 0)
        assert np.all(seen >= np.array(cell.lo) - 1e-9) and np.all(seen <= np.array(cell.hi) + 1e-9)
        inside = panels.points_in_cell(many[:, 0], cell, eye=pose.position)
        seen0, _ = panels.seen_on_table(many[inside, 0], pose.position)
        assert np.all(np.abs(seen0) <= 0.5 + 1e-9)
