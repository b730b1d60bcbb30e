"""Per-patch overlays on a frame, as plain numpy (no matplotlib): what each figure panel shows.

A frame is the uint8 S x S x 3 image the vision towers read (224 x 224 for OpenVLA-OFT),
cut into a p x p grid of patches in row-major order, the order of the model's visual
tokens. Cell (r, c) covers rows ``edges[r]:edges[r + 1]`` and columns
``edges[c]:edges[c + 1]`` with ``edges = round(i * S / p)`` (14-pixel cells for 224 / 16).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "cell_edges",
    "cell_box",
    "upsample",
    "dim",
    "tint",
    "paint_cells",
    "keep_cells",
    "heat_cells",
    "label_cells",
    "outline_cells",
    "PALETTE",
]

#: colours of the figures (RGB 0..255)
WHITE = (255, 255, 255)
RED = (230, 40, 40)
CYAN = (40, 220, 230)
HEAT_STOPS = ((60, 80, 255), (230, 40, 120), (255, 235, 30))  # F = 1 (blue) .. max F (yellow)


def _check(frame: np.ndarray, grid: int, mask_shape: tuple[int, ...] | None = None) -> None:
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"frame must be a uint8 (S, S, 3) array, got {getattr(frame, 'dtype', type(frame))} "
                         f"{getattr(frame, 'shape', '')}")
    if frame.shape[0] != frame.shape[1]:
        raise ValueError(f"frame must be square (the towers' S x S input), got {frame.shape[:2]}")
    if isinstance(grid, bool) or not isinstance(grid, (int, np.integer)) or not 1 <= grid <= frame.shape[0]:
        raise ValueError(f"grid must be an int in [1, {frame.shape[0]}] (patches per side), got {grid!r}")
    if mask_shape is not None and mask_shape != (grid, grid):
        raise ValueError(f"the per-patch values must have shape ({grid}, {grid}), got {mask_shape}")


def cell_edges(size: int, grid: int) -> np.ndarray:
    """(grid + 1,) pixel edges of the cells along one side."""
    return np.round(np.arange(grid + 1) * size / grid).astype(np.int64)


def cell_box(size: int, grid: int, row: int, col: int) -> tuple[int, int, int, int]:
    """(top, bottom, left, right) pixel bounds (bottom/right exclusive) of cell (row, col)."""
    if not (0 <= row < grid and 0 <= col < grid):
        raise ValueError(f"cell ({row}, {col}) is outside the {grid} x {grid} grid")
    e = cell_edges(size, grid)
    return int(e[row]), int(e[row + 1]), int(e[col]), int(e[col + 1])


def upsample(values: np.ndarray, size: int) -> np.ndarray:
    """(p, p, ...) per-patch values -> (size, size, ...) per pixel (each cell filled)."""
    grid = values.shape[0]
    e = cell_edges(size, grid)
    index = np.repeat(np.arange(grid), np.diff(e))
    return values[index][:, index]


def dim(frame: np.ndarray, factor: float) -> np.ndarray:
    """The frame with every pixel scaled by ``factor`` in [0, 1] (a background for overlays)."""
    return (frame.astype(np.float32) * np.float32(factor)).round().astype(np.uint8)


def _blend(base: np.ndarray, where: np.ndarray, color: np.ndarray, alpha: float) -> np.ndarray:
    out = base.astype(np.float32)
    w = where.astype(np.float32)[..., None] * np.float32(alpha)
    out = out * (1 - w) + color.astype(np.float32) * w
    return out.round().clip(0, 255).astype(np.uint8)


def tint(image: np.ndarray, mask: np.ndarray, color: tuple[int, int, int], alpha: float) -> np.ndarray:
    """Cells where ``mask`` (p, p) is True blended towards ``color`` by ``alpha``; others unchanged."""
    mask = np.asarray(mask, dtype=bool)
    _check(image, mask.shape[0], mask.shape)
    return _blend(image, upsample(mask, image.shape[0]), np.asarray(color), alpha)


def paint_cells(
    frame: np.ndarray, mask: np.ndarray, color: tuple[int, int, int], alpha: float = 1.0, background: float = 0.35
) -> np.ndarray:
    """Cells where ``mask`` (p, p) is True painted ``color`` (``alpha`` over the frame); the
    frame dimmed to ``background`` elsewhere."""
    return tint(keep_cells(frame, mask, background), mask, color, alpha)


def keep_cells(frame: np.ndarray, mask: np.ndarray, background: float = 0.12) -> np.ndarray:
    """The frame as-is where ``mask`` is True, nearly black elsewhere (a kept set)."""
    mask = np.asarray(mask, dtype=bool)
    _check(frame, mask.shape[0], mask.shape)
    on = upsample(mask, frame.shape[0])
    return np.where(on[..., None], frame, dim(frame, background))


def heat_cells(frame: np.ndarray, values: np.ndarray, vmax: float | None = None, alpha: float = 0.75) -> np.ndarray:
    """A per-patch heat map of counts: 0 leaves the dimmed frame, 1 is the low colour,
    ``vmax`` (default: the largest value) the hottest."""
    values = np.asarray(values, dtype=np.float32)
    _check(frame, values.shape[0], values.shape)
    top = float(values.max()) if vmax is None else float(vmax)
    t = (values - 1) / (top - 1) if top > 1 else np.ones_like(values)  # the lowest count (1) is the low colour
    t = t.clip(0, 1)
    stops = np.asarray(HEAT_STOPS, np.float32)  # piecewise linear through the stops
    x = t * (len(stops) - 1)
    i = np.minimum(x.astype(np.int64), len(stops) - 2)
    frac = (x - i)[..., None]
    colors = stops[i] * (1 - frac) + stops[i + 1] * frac  # (p, p, 3)
    size = frame.shape[0]
    base = dim(frame, 0.35).astype(np.float32)
    w = upsample((values > 0).astype(np.float32) * np.float32(alpha), size)[..., None]
    out = base * (1 - w) + upsample(colors, size) * w
    return out.round().clip(0, 255).astype(np.uint8)


def label_cells(
    frame: np.ndarray, labels: np.ndarray, palette: np.ndarray, alpha: float = 0.6, background: float = 0.12
) -> np.ndarray:
    """Cells coloured by an integer label (p, p): ``palette[label % len(palette)]`` at
    ``alpha`` over the frame; label -1 leaves the frame nearly black."""
    labels = np.asarray(labels)
    _check(frame, labels.shape[0], labels.shape)
    size = frame.shape[0]
    on = labels >= 0
    colors = np.asarray(palette, dtype=np.float32)[np.where(on, labels, 0) % len(palette)]
    base = np.where(upsample(on, size)[..., None], frame, dim(frame, background)).astype(np.float32)
    w = upsample(on.astype(np.float32) * np.float32(alpha), size)[..., None]
    out = base * (1 - w) + upsample(colors, size) * w
    return out.round().clip(0, 255).astype(np.uint8)


def outline_cells(image: np.ndarray, mask: np.ndarray, color: tuple[int, int, int] = WHITE, width: int = 1) -> np.ndarray:
    """A copy of ``image`` with a ``width``-pixel border drawn inside each True cell."""
    mask = np.asarray(mask, dtype=bool)
    _check(image, mask.shape[0], mask.shape)
    out = image.copy()
    e = cell_edges(image.shape[0], mask.shape[0])
    for r, c in zip(*np.nonzero(mask)):
        t, b, left, right = e[r], e[r + 1], e[c], e[c + 1]
        out[t : t + width, left:right] = color
        out[b - width : b, left:right] = color
        out[t:b, left : left + width] = color
        out[t:b, right - width : right] = color
    return out


def _palette(n: int = 20) -> np.ndarray:
    """``n`` distinct, saturated colours (evenly spaced hues), uint8 (n, 3)."""
    hues = (np.arange(n) * 0.618034) % 1.0  # golden-ratio steps: neighbours differ
    out = []
    for h in hues:
        i = int(h * 6) % 6
        f = h * 6 - int(h * 6)
        v, s = 1.0, 0.85
        p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
        rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
        out.append([round(255 * x) for x in rgb])
    return np.asarray(out, dtype=np.uint8)


#: the merge panel's colours, one per source (cycled)
PALETTE = _palette()
