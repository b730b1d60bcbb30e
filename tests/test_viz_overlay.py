"""Overlays light the cells of the patch grid they are given, in the numpy images and in the
saved figures (both views), and bad input is refused with the field named."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from team_vla.compress.team_trace import MergeTrace, TeamTrace
from team_vla.config import TeamConfig
from team_vla.ops import density
from team_vla.viz import overlay as ov
from team_vla.viz.figures import TEAM_COLUMNS, figure_size_px, header_lines, team_figure

S, G = 224, 16  # OpenVLA-OFT: 224 x 224 frames, 16 x 16 patches of 14 pixels


def grey(level: int = 100) -> np.ndarray:
    return np.full((S, S, 3), level, dtype=np.uint8)


def one_cell(r: int, c: int) -> np.ndarray:
    m = np.zeros((G, G), dtype=bool)
    m[r, c] = True
    return m


def test_cells_are_the_towers_patches():
    assert ov.cell_edges(S, G).tolist() == list(range(0, 225, 14))
    assert ov.cell_box(S, G, 3, 5) == (42, 56, 70, 84)
    values = np.arange(G * G).reshape(G, G)
    up = ov.upsample(values, S)
    assert up.shape == (S, S)
    assert (up[42:56, 70:84] == 3 * G + 5).all() and up[41, 70] == 2 * G + 5 and up[42, 84] == 3 * G + 6
    with pytest.raises(ValueError, match="outside the 16 x 16 grid"):
        ov.cell_box(S, G, 16, 0)


def test_paint_cells_lights_exactly_the_masked_cell():
    out = ov.paint_cells(grey(100), one_cell(3, 5), (255, 0, 0), alpha=1.0, background=0.5)
    t, b, left, right = ov.cell_box(S, G, 3, 5)
    assert (out[t:b, left:right] == [255, 0, 0]).all()
    rest = np.ones((S, S), dtype=bool)
    rest[t:b, left:right] = False
    assert (out[rest] == 50).all()


def test_keep_label_heat_and_outline():
    frame = grey(200)
    kept = ov.keep_cells(frame, one_cell(0, 15), background=0.1)
    assert (kept[0:14, 210:224] == 200).all() and (kept[14:, :] == 20).all()
    labels = np.full((G, G), -1)
    labels[5, 5] = 0
    labels[5, 6] = 21  # cycles: palette[21 % 20] = palette[1]
    lab = ov.label_cells(frame, labels, ov.PALETTE, alpha=1.0)
    assert (lab[70:84, 70:84] == ov.PALETTE[0]).all() and (lab[70:84, 84:98] == ov.PALETTE[1]).all()
    assert (lab[0:14, 0:14] == 24).all()  # round(200 * 0.12)
    counts = np.zeros((G, G), dtype=np.int64)
    counts[2, 2], counts[2, 3] = 1, 4
    heat = ov.heat_cells(frame, counts, alpha=1.0)
    assert (heat[28:42, 28:42] == ov.HEAT_STOPS[0]).all() and (heat[28:42, 42:56] == ov.HEAT_STOPS[-1]).all()
    assert (heat[0:14, 0:14] == 70).all()  # no count: the dimmed frame
    box = ov.outline_cells(frame, one_cell(1, 1), (0, 255, 0))
    assert (box[14, 14:28] == [0, 255, 0]).all() and (box[27, 14:28] == [0, 255, 0]).all()
    assert (box[15:27, 15:27] == 200).all() and (box[0:14] == 200).all()


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: ov.paint_cells(grey(), np.zeros((8, 4), bool), (1, 2, 3)), r"shape \(8, 8\), got \(8, 4\)"),
        (lambda: ov.keep_cells(grey().astype(np.float32), one_cell(0, 0)), "uint8"),
        (lambda: ov.keep_cells(np.zeros((224, 200, 3), np.uint8), one_cell(0, 0)), "square"),
        (lambda: ov.heat_cells(grey(), np.zeros((300, 300))), "grid must be an int in"),
    ],
)
def test_bad_overlay_input_names_the_field(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def _hand_trace(cells: list[tuple[int, int]]) -> TeamTrace:
    """One anchor per view at ``cells[v]``; it is also that view's only kept token and the
    only merge source; the context is empty."""
    anchors = np.stack([one_cell(*rc) for rc in cells])
    import torch

    f = density(torch.from_numpy(anchors)[None], 3)[0].numpy()
    ids = np.array([v * G * G + r * G + c for v, (r, c) in enumerate(cells)])
    merge = MergeTrace(layer=1, mode="merge", sources=ids, targets=np.zeros(0, np.int64), weights=np.zeros((0, 2), np.float32))
    return TeamTrace(TeamConfig(), G, anchors, f, anchors.copy(), np.zeros_like(anchors), anchors.copy(), merge)


def _cell_pixels(png: np.ndarray, box: tuple[float, float, float, float], r: int, c: int) -> np.ndarray:
    """The middle half of cell (r, c) of a panel whose frame is drawn in ``box``."""
    left, top, right, bottom = box
    sx, sy = (right - left) / S, (bottom - top) / S
    t, b, lo, hi = ov.cell_box(S, G, r, c)
    y0, y1 = top + (t + 3.5) * sy, top + (b - 3.5) * sy
    x0, x1 = left + (lo + 3.5) * sx, left + (hi - 3.5) * sx
    return png[int(np.ceil(y0)) : int(np.floor(y1)), int(np.ceil(x0)) : int(np.floor(x1))].astype(np.float32)


def test_team_figure_lights_the_right_cell_in_both_views(tmp_path):
    """Anchor at (3, 12) in the agent view and (11, 4) in the wrist view: in the saved PNG,
    panel (a) is near-white there and dim at the neighbours and at the other view's cell;
    panel (e) shows the frame's grey there and near-black elsewhere."""
    cells = [(3, 12), (11, 4)]
    rendered = team_figure([grey(100), grey(100)], _hand_trace(cells), ["title", "caption"], ["agent", "wrist"],
                           tmp_path / "team.png")
    png = np.asarray(Image.open(rendered.path).convert("RGB"))
    assert png.shape[1::-1] == figure_size_px(TEAM_COLUMNS, 2) == rendered.size
    for v, (r, c) in enumerate(cells):
        anchors_box, kept_box = rendered.boxes[(v, 0)], rendered.boxes[(v, 4)]
        lit = _cell_pixels(png, anchors_box, r, c)
        assert lit.size and lit.min() > 220  # 0.85 white over grey 100: 232
        other_r, other_c = cells[1 - v]
        for rr, cc in [(r, c - 1), (r + 1, c), (r - 1, c), (other_r, other_c)]:
            assert _cell_pixels(png, anchors_box, rr, cc).max() < 45  # 0.35 x 100
        assert abs(_cell_pixels(png, kept_box, r, c).mean() - 100) < 3
        assert _cell_pixels(png, kept_box, r, c + 1).max() < 20  # 0.12 x 100


def test_header_wraps_to_the_figure_width():
    """Lines wrap to the width; when too many, the long one is cut and the caption stays."""
    lines = header_lines(["word " * 20, "caption"], 500)
    assert [size for _, size in lines] == [10.0, 10.0, 8.0] and lines[-1][0] == "caption"
    assert all(len(text) <= 500 / (size * 0.85) for text, size in lines)
    cut = header_lines(["x " * 400, "caption", "details"], 500)
    assert len(cut) == 5 and cut[2][0].endswith("...") and [t for t, _ in cut[3:]] == ["caption", "details"]
