"""A checkpoint's ``preprocessor_config.json``: read the image settings, refuse a mismatch.

The released OpenVLA-OFT folders carry the HF image processor's settings
(``PrismaticImageProcessor``): per tower a torchvision resize, a centre crop and a
normalisation (``tvf_*_params``). Our pipeline implements exactly one of them (naive resize
to the towers' size, no letterbox, DINOv2 then SigLIP statistics). Rather than silently use
built-in constants for a folder that says otherwise, the folder's normalisation is read and
used, and every setting our pipeline cannot honour is an error naming the field.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from team_vla.models.prismatic.image import TOWER_NORMS, TowerNorm

FILE_NAME = "preprocessor_config.json"
_TOL = 1e-6


def _fail(path: Path, field: str, found: Any, expected: str) -> ValueError:
    return ValueError(f"{path}: {field} is {found!r}, but this model expects {expected}")


def _vector(path: Path, field: str, value: Any) -> tuple[float, float, float]:
    if not (isinstance(value, list) and len(value) == 3 and all(isinstance(v, (int, float)) for v in value)):
        raise _fail(path, field, value, "a list of 3 numbers")
    return (float(value[0]), float(value[1]), float(value[2]))


def _side(size: Any) -> int | None:
    """``224`` or ``[224, 224]`` -> 224; anything else -> None."""
    if isinstance(size, int) and not isinstance(size, bool):
        return size
    if isinstance(size, list) and len(size) == 2 and size[0] == size[1] and isinstance(size[0], int):
        return size[0]
    return None


def read_tower_norms(path: str | Path, image_size: int, expected: tuple[TowerNorm, ...] = TOWER_NORMS) -> tuple[TowerNorm, ...]:
    """(mean, std) per tower from ``path``, checked against the model's towers and image size."""
    path = Path(path)
    try:
        config = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not a readable JSON file: {err}") from err
    if not isinstance(config, dict):
        raise ValueError(f"{path} must hold a JSON object, got {type(config).__name__}")
    towers = len(expected)
    if config.get("use_fused_vision_backbone", True) is not (towers == 2):
        raise _fail(path, "use_fused_vision_backbone", config.get("use_fused_vision_backbone"), str(towers == 2).lower())
    strategy = config.get("image_resize_strategy", "resize-naive")
    if strategy != "resize-naive":
        raise _fail(path, "image_resize_strategy", strategy, "'resize-naive' (the only strategy implemented)")
    if config.get("tvf_do_letterbox", False):
        raise _fail(path, "tvf_do_letterbox", config["tvf_do_letterbox"], "false (letterbox padding is not implemented)")
    for field, key in (("tvf_resize_params", "size"), ("tvf_crop_params", "output_size")):
        entries = config.get(field)
        if entries is None:
            continue
        if not isinstance(entries, list) or len(entries) != towers:
            raise _fail(path, field, entries, f"a list of {towers} entries (one per tower)")
        for i, entry in enumerate(entries):
            side = _side(entry.get(key) if isinstance(entry, dict) else None)
            if side != image_size:
                raise _fail(path, f"{field}[{i}].{key}", entry, f"{image_size} x {image_size} (the towers' input size)")
    params = config.get("tvf_normalize_params")
    if params is None:
        return tuple(expected)
    if not isinstance(params, list) or len(params) != towers:
        raise _fail(path, "tvf_normalize_params", params, f"a list of {towers} entries (DINOv2, then SigLIP)")
    norms = []
    for i, (entry, (mean_exp, std_exp)) in enumerate(zip(params, expected, strict=True)):
        if not isinstance(entry, dict):
            raise _fail(path, f"tvf_normalize_params[{i}]", entry, "an object with 'mean' and 'std'")
        mean = _vector(path, f"tvf_normalize_params[{i}].mean", entry.get("mean"))
        std = _vector(path, f"tvf_normalize_params[{i}].std", entry.get("std"))
        for name, got, want in (("mean", mean, mean_exp), ("std", std, std_exp)):
            if any(abs(a - b) > _TOL for a, b in zip(got, want, strict=True)):
                raise _fail(path, f"tvf_normalize_params[{i}].{name}", list(got), f"{list(want)} (tower {i})")
        norms.append((mean, std))
    return tuple(norms)
