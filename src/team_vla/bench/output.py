"""Writing benchmark results: markdown tables, CSV, JSON, and the plots (matplotlib, no screen)."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Sequence


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub markdown table (cells as given, ``None`` as ``-``)."""

    def cell(v: Any) -> str:
        return "-" if v is None else str(v).replace("|", "\\|")

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(["" if v is None else v for v in r] for r in rows)


def write_json(path: Path, payload: dict[str, Any]) -> None:
    path.write_text(json.dumps(payload, indent=2, sort_keys=True, default=str) + "\n")


def out_dir(path: str | Path) -> Path:
    """``--out DIR``, created; a ValueError naming it if it is a file or cannot be made."""
    folder = Path(path).expanduser()
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"--out {folder}: exists and is not a folder")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ValueError(f"--out {folder}: cannot create the folder ({err.strerror or err})") from err
    return folder


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")  # files only, no screen
    import matplotlib.pyplot as plt

    return plt


#: every figure is written at this size (pixels = inches x dpi)
FIGSIZE_IN = (8.0, 4.5)
DPI = 100


def bar_plot(path: Path, labels: Sequence[str], values: Sequence[float], title: str, ylabel: str,
             reference: float | None = None, reference_label: str = "") -> None:
    """Horizontal-label bar chart (Figure 5: final visual tokens per method)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=FIGSIZE_IN, dpi=DPI)
    colors = ["#c44e52" if lab.startswith(("team", "paper_budget", "preset")) else "#4c72b0" for lab in labels]
    bars = ax.bar(range(len(values)), values, color=colors)
    for b, v in zip(bars, values, strict=True):
        ax.text(b.get_x() + b.get_width() / 2, b.get_height(), f"{v:.0f}", ha="center", va="bottom", fontsize=7)
    if reference is not None:
        ax.axhline(reference, color="gray", linestyle="--", linewidth=1)
        ax.text(len(values) - 0.5, reference, reference_label, ha="right", va="bottom", fontsize=7, color="gray")
    ax.set_xticks(range(len(labels)))
    ax.set_xticklabels(labels, rotation=35, ha="right", fontsize=7)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def scatter_plot(path: Path, xs: Sequence[float], ys: Sequence[float], labels: Sequence[str], title: str,
                 xlabel: str, ylabel: str) -> None:
    """Points with a text label each (ablation: speed-up or FLOPs % against kept tokens)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=FIGSIZE_IN, dpi=DPI)
    ax.scatter(xs, ys, color="#c44e52", zorder=3)
    for i, (x, y, lab) in enumerate(zip(xs, ys, labels, strict=True)):  # alternate sides: fewer overlaps
        ax.annotate(lab, (x, y), textcoords="offset points", xytext=(5, 5 if i % 2 else -10), fontsize=7)
    ax.grid(True, alpha=0.3)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def ideal_speedup(flops_percent: float) -> float:
    """The speed-up a method would have if time were FLOPs: 100 / FLOPs %."""
    if not flops_percent > 0:
        raise ValueError(f"flops_percent must be > 0, got {flops_percent}")
    return 100.0 / flops_percent


def speedup_plot(path: Path, points: Sequence[dict[str, Any]], title: str) -> None:
    """Each configuration's measured speed-up against its FLOPs % of the full model, beside the
    FLOPs-ideal curve ``100 / FLOPs %``: a point on the curve turned every FLOP saved into time.

    ``points``: ``{"label", "method", "flops_percent", "speedup"}`` and optionally
    ``"speedup_backbone"`` (drawn hollow, the backbone alone); one colour per method.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=FIGSIZE_IN, dpi=DPI)
    low = min([p["flops_percent"] for p in points] + [100.0])
    xs = [low * 0.9 + (100.0 - low * 0.9) * i / 200 for i in range(201)]
    ax.plot(xs, [ideal_speedup(x) for x in xs], color="gray", linestyle="--", linewidth=1,
            label="FLOPs-ideal: 100 / FLOPs %", zorder=1)
    methods = list(dict.fromkeys(p["method"] for p in points))
    palette = [plt.get_cmap("tab10")(i) for i in (0, 2, 4, 5, 6, 7, 8, 9, 1)]  # red is TEAM's alone
    others = iter(palette * (1 + len(methods) // len(palette)))
    for method in methods:
        mine = [p for p in points if p["method"] == method]
        color = "#c44e52" if method == "team" else next(others)
        ax.scatter([p["flops_percent"] for p in mine], [p["speedup"] for p in mine], color=color, zorder=3,
                   label=f"{method} (predict_action)")
        backbone = [p for p in mine if p.get("speedup_backbone") is not None]
        if backbone:
            ax.scatter([p["flops_percent"] for p in backbone], [p["speedup_backbone"] for p in backbone],
                       facecolors="none", edgecolors=color, zorder=2)
        for p in mine:
            ax.annotate(p["label"], (p["flops_percent"], p["speedup"]), textcoords="offset points", xytext=(4, -9),
                        fontsize=6)
    ax.scatter([], [], facecolors="none", edgecolors="black", label="hollow: the backbone alone")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("FLOPs % of the full model")
    ax.set_ylabel("measured speed-up (x, full / config, same rounds)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
