"""The figures of ``team-vla viz``: matplotlib on the Agg canvas (no screen, no pyplot state).

:func:`team_figure` is the paper's Figures 3 and 4 for one query, one row per view: (a) the
sparse anchors, (b) the density map F, (c) the expanded mask (anchors white, expansion
red), (d) the context tokens, (e) the kept set after stage 1, (f) the sources after the
merge (each source its own colour, outlined; each merged token tinted with the colour of
the source that takes most of its weight). :func:`method_figure` shows another method's
kept set at each of its pruning points. Every size is fixed (inches x dpi, no tight
bounding box), so a figure's pixel size is known in advance (:func:`figure_size_px`).
"""

from __future__ import annotations

import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from team_vla.compress.wrappers.kept_trace import KeptSet
from team_vla.compress.team_trace import TeamTrace
from team_vla.viz import overlay as ov

__all__ = ["DPI", "Rendered", "figure_size_px", "team_panels", "team_figure", "method_figure", "group_labels",
           "towers_figure"]

DPI = 100
PANEL_IN = 2.4  # width of one panel column
ROW_IN = 2.6  # height of one view row (image + its title)
HEADER_IN = 1.15  # title lines above the rows
HEADER_LINES = 5
LABEL_IN = 0.3  # the view names left of the rows
TEAM_COLUMNS = 6


def figure_size_px(columns: int, rows: int) -> tuple[int, int]:
    """(width, height) in pixels of a figure with ``columns`` panels and ``rows`` views."""
    return round((LABEL_IN + columns * PANEL_IN) * DPI), round((HEADER_IN + rows * ROW_IN) * DPI)


@dataclass(frozen=True)
class Rendered:
    """A saved figure: its file, pixel size and where each panel's image lies in it.

    ``boxes[(view, column)]`` = (left, top, right, bottom) in PNG pixels (origin top left),
    the extent of the S x S frame drawn in that panel.
    """

    path: Path
    size: tuple[int, int]
    boxes: dict[tuple[int, int], tuple[float, float, float, float]]


def _count(mask: np.ndarray | None) -> int:
    return 0 if mask is None else int(np.count_nonzero(mask))


def team_panels(frame: np.ndarray, trace: TeamTrace, view: int) -> list[tuple[np.ndarray, str]]:
    """The six (image, title) panels of one view (pure numpy images)."""
    p = trace.grid * trace.grid
    cfg = trace.config
    panels: list[tuple[np.ndarray, str]] = []
    anchors = None if trace.anchors is None else trace.anchors[view]
    if anchors is None:
        panels.append((ov.dim(frame, 0.35), "(a) anchors: off (use_anchors=False)"))
        panels.append((ov.dim(frame, 0.35), "(b) density F: no anchors"))
    else:
        panels.append((ov.paint_cells(frame, anchors, ov.WHITE, 0.85), f"(a) anchors: {_count(anchors)}"))
        f = trace.density[view]  # type: ignore[index]
        k = cfg.kernel_size
        title = f"(b) density F ({k}x{k}): max {int(f.max())}, >tau={cfg.tau:g}: {int((f > cfg.tau).sum())}"
        panels.append((ov.heat_cells(frame, f), title))
    if trace.expanded is None:
        panels.append((ov.dim(frame, 0.35), "(c) expanded: off"))
    else:
        exp = trace.expanded[view]
        img = ov.paint_cells(frame, exp, ov.RED, 0.6)
        if anchors is not None:
            img = ov.tint(img, anchors, ov.WHITE, 0.85)
        added = _count(exp) - _count(anchors)
        panels.append((img, f"(c) expanded: {_count(exp)} (+{added} red)"))
    ctx = trace.context[view]
    panels.append((ov.paint_cells(frame, ctx, ov.CYAN, 0.7), f"(d) context u={cfg.context_ratio:g}: {_count(ctx)}"))
    kept = trace.kept[view]
    panels.append((ov.keep_cells(frame, kept), f"(e) kept, stage 1: {_count(kept)} of {p}"))
    merge = trace.merge
    if merge is None:
        panels.append((ov.keep_cells(frame, kept), "(f) no merge (merge_budget=None)"))
    else:
        labels = trace.merge_grid()[view]
        sources = np.zeros(trace.kept.shape, dtype=bool).reshape(-1)
        sources[merge.sources] = True
        sources = sources.reshape(trace.kept.shape)[view]
        img = ov.outline_cells(ov.label_cells(frame, labels, ov.PALETTE), sources)
        absorbed = int(np.count_nonzero((labels >= 0) & ~sources))
        verb = "absorb" if merge.mode == "merge" else "keep; dropped"
        panels.append((img, f"(f) merge @ layer {merge.layer}: {_count(sources)} sources {verb} {absorbed}"))
    return panels


def _figure(columns: int, rows: int):  # -> (Figure, canvas)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = figure_size_px(columns, rows)
    fig = Figure(figsize=(w / DPI, h / DPI), dpi=DPI, facecolor="white")
    canvas = FigureCanvasAgg(fig)
    return fig, canvas


def _grid_axes(fig, columns: int, rows: int) -> list[list]:  # type: ignore[no-untyped-def]
    """Axes at fixed positions: one square image per panel, its title above it."""
    w, h = figure_size_px(columns, rows)
    side = 2.05 * DPI  # image side in pixels
    axes = []
    for r in range(rows):
        row = []
        for c in range(columns):
            left = (LABEL_IN * DPI + c * PANEL_IN * DPI + (PANEL_IN * DPI - side) / 2) / w
            top = (HEADER_IN * DPI + r * ROW_IN * DPI + (ROW_IN * DPI - side) * 0.75) / h
            ax = fig.add_axes((left, 1 - top - side / h, side / w, side / h))
            ax.set_axis_off()
            row.append(ax)
        axes.append(row)
    return axes


def _save(fig, canvas, axes, path: Path, frame_size: int) -> Rendered:  # type: ignore[no-untyped-def]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, facecolor="white")  # draws once: the transforms below are final
    w, h = canvas.get_width_height()
    boxes = {}
    for r, row in enumerate(axes):
        for c, ax in enumerate(row):
            (x0, y0), (x1, y1) = ax.transData.transform([(-0.5, frame_size - 0.5), (frame_size - 0.5, -0.5)])
            boxes[(r, c)] = (float(x0), float(h - y1), float(x1), float(h - y0))
    return Rendered(path, (w, h), boxes)


def _draw(ax, image: np.ndarray, title: str) -> None:  # type: ignore[no-untyped-def]
    ax.imshow(image, interpolation="nearest")
    ax.set_title(title, fontsize=7.5, pad=3)


def header_lines(lines: Sequence[str], width_px: int) -> list[tuple[str, float]]:
    """The header's (text, font size) lines: each wrapped to the figure's width, at most
    :data:`HEADER_LINES` in all; when they do not fit, the longest wrapped line loses its
    tail ("...") first, so every given line (the caption too) keeps at least one line."""
    groups: list[list[str]] = []
    sizes: list[float] = []
    for i, line in enumerate(lines[:HEADER_LINES]):
        size = 10.0 if i == 0 else 8.0
        chars = max(20, int(width_px / (size * 0.85)))  # ~0.6 em a character at 100 dpi
        groups.append(textwrap.wrap(line, chars) or [""])
        sizes.append(size)
    while sum(len(g) for g in groups) > HEADER_LINES:
        longest = max(range(len(groups)), key=lambda i: len(groups[i]))
        del groups[longest][-1]
        last = groups[longest][-1]
        groups[longest][-1] = (last[:-3] if last.endswith("...") else last[: max(0, len(last) - 3)]) + "..."
    return [(text, size) for group, size in zip(groups, sizes) for text in group]


def _header(fig, lines: Sequence[str]) -> None:  # type: ignore[no-untyped-def]
    """The header lines, 0.08 inch from the top, 0.2 inch apart."""
    for i, (text, size) in enumerate(header_lines(lines, int(fig.bbox.width))):
        y = 1 - (0.08 + 0.2 * i) * DPI / fig.bbox.height
        fig.text(0.5, y, text, ha="center", va="top", fontsize=size)


def _row_labels(fig, axes, names: Sequence[str]) -> None:  # type: ignore[no-untyped-def]
    for name, row in zip(names, axes):
        box = row[0].get_position()
        fig.text(LABEL_IN / 2 * DPI / fig.bbox.width, (box.y0 + box.y1) / 2, name, rotation=90,
                 ha="center", va="center", fontsize=9)


def _write_counts(ax, counts: np.ndarray, size: int) -> None:  # type: ignore[no-untyped-def]
    """Each non-zero count written in its cell (the density panel's F values)."""
    e = ov.cell_edges(size, counts.shape[0])
    centres = (e[:-1] + e[1:]) / 2 - 0.5
    for r, c in zip(*np.nonzero(counts)):
        ax.text(centres[c], centres[r], str(int(counts[r, c])), ha="center", va="center", fontsize=4.5, color="black")


def team_figure(
    frames: Sequence[np.ndarray], trace: TeamTrace, header: Sequence[str], view_names: Sequence[str], path: Path
) -> Rendered:
    """Save the six-panel TEAM figure (one row per view) to ``path`` (PNG)."""
    if len(frames) != trace.num_views:
        raise ValueError(f"got {len(frames)} frames for a trace of {trace.num_views} views")
    fig, canvas = _figure(TEAM_COLUMNS, trace.num_views)
    axes = _grid_axes(fig, TEAM_COLUMNS, trace.num_views)
    for v, frame in enumerate(frames):
        for ax, (image, title) in zip(axes[v], team_panels(frame, trace, v)):
            _draw(ax, image, title)
        if trace.density is not None:
            _write_counts(axes[v][1], trace.density[v], frame.shape[0])
    _header(fig, header)
    _row_labels(fig, axes, view_names)
    return _save(fig, canvas, axes, path, frames[0].shape[0])


def method_figure(
    frames: Sequence[np.ndarray],
    visual_in: KeptSet,
    points: Sequence[KeptSet],
    header: Sequence[str],
    view_names: Sequence[str],
    path: Path,
) -> Rendered:
    """Save a method's kept set per pruning point (column 0: its visual input) to ``path``."""
    columns = 1 + max(1, len(points))
    views = visual_in.kept.shape[0]
    if len(frames) != views:
        raise ValueError(f"got {len(frames)} frames for a kept set of {views} views")
    fig, canvas = _figure(columns, views)
    axes = _grid_axes(fig, columns, views)
    p = visual_in.kept[0].size
    for v, frame in enumerate(frames):
        _draw(axes[v][0], ov.keep_cells(frame, visual_in.kept[v]), f"input: {_count(visual_in.kept[v])} of {p}")
        if not points:
            _draw(axes[v][1], ov.keep_cells(frame, visual_in.kept[v]), "no pruning point (kept all)")
        for c, point in enumerate(points, start=1):
            extra = int(point.unplaced[v])
            title = f"into layer {point.layer}: {_count(point.kept[v])} kept" + (f" +{extra} recycled" if extra else "")
            _draw(axes[v][c], ov.keep_cells(frame, point.kept[v]), title)
    _header(fig, header)
    _row_labels(fig, axes, view_names)
    return _save(fig, canvas, axes, path, frames[0].shape[0])


def group_labels(source: np.ndarray, prefix: int, grid: int) -> np.ndarray:
    """(grid, grid) labels of one image's patches from a tower's (N0,) source map (the slot
    of each original token, prefix tokens first): one label per merged group of >= 2
    patches, in raster order of the group's first patch; -1 for a patch left alone."""
    slots = np.asarray(source)[prefix:]
    _, first, inverse, counts = np.unique(slots, return_index=True, return_inverse=True, return_counts=True)
    rank = np.argsort(np.argsort(first))  # groups numbered by their first patch
    labels = np.where(counts[inverse] > 1, rank[inverse], -1)
    return labels.reshape(grid, grid)


def towers_figure(
    frames: Sequence[np.ndarray],
    groups: dict[str, np.ndarray],
    prefixes: dict[str, int],
    header: Sequence[str],
    view_names: Sequence[str],
    path: Path,
) -> Rendered:
    """The merged groups of each tower (a column per tower, a row per view): every group of
    two or more patches in its own colour, patches left alone dimmed. ``groups``: tower ->
    (V, N0) source maps of one sample's views."""
    names = list(groups)
    fig, canvas = _figure(len(names), len(frames))
    axes = _grid_axes(fig, len(names), len(frames))
    for v, frame in enumerate(frames):
        for c, name in enumerate(names):
            grid = int(round((groups[name].shape[1] - prefixes[name]) ** 0.5))
            labels = group_labels(groups[name][v], prefixes[name], grid)
            n_groups = len(np.unique(groups[name][v][prefixes[name]:]))
            merged = int((labels >= 0).sum())
            _draw(axes[v][c], ov.label_cells(frame, labels, ov.PALETTE, alpha=0.55, background=0.35),
                  f"{name}: {n_groups} groups, {merged} merged")
    _header(fig, header)
    _row_labels(fig, axes, view_names)
    return _save(fig, canvas, axes, path, frames[0].shape[0])
