"""Strict, read-only loading of an official OpenVLA-OFT checkpoint folder.

A folder a user downloaded holds ``config.json``, the VLA weights (``model.safetensors`` or
``model-0000k-of-0000n.safetensors`` + ``model.safetensors.index.json``), the two heads
saved by DDP training (``action_head--<step>_checkpoint.pt``,
``proprio_projector--<step>_checkpoint.pt``, keys prefixed ``module.``) and
``dataset_statistics.json``. Loading is strict: every tensor the model needs must be there
with its exact shape, tensors that cannot affect the actions (``lm_head``, each tower's last
block, final norms, SigLIP's attention pool) are skipped knowingly, and anything else is an
error that names it. Files are only ever opened for reading; nothing is written.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import torch
from safetensors import safe_open
from torch import Tensor, nn

from team_vla.models.prismatic.config import OFTConfig

__all__ = [
    "CheckpointFiles",
    "locate_files",
    "read_config",
    "read_statistics",
    "validate_statistics",
    "unused_pattern",
    "expected_names_shapes",
    "load_weights",
]

HEAD_GROUPS: tuple[str, ...] = ("action_head", "proprio_projector")
_MAX_LISTED = 8


@dataclass(frozen=True)
class CheckpointFiles:
    """Paths of the files of one checkpoint folder."""

    folder: Path
    config: Path
    weights: tuple[Path, ...]
    index: Path | None
    action_head: Path | None  # None for a model without heads (the original OpenVLA)
    proprio_projector: Path | None
    statistics: Path | None


def _listing(names: list[str]) -> str:
    shown = ", ".join(sorted(names)[:_MAX_LISTED])
    more = len(names) - _MAX_LISTED
    return shown + (f" (and {more} more)" if more > 0 else "")


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path.name} in {path.parent} is not valid JSON: {e}") from e


def _one_head_file(folder: Path, prefix: str) -> Path:
    found = sorted(folder.glob(f"{prefix}--*_checkpoint.pt"))
    if not found:
        raise FileNotFoundError(f"{folder}: no {prefix}--<step>_checkpoint.pt file (the {prefix} weights)")
    if len(found) > 1:
        raise ValueError(f"{folder}: several {prefix} files, keep one: {[p.name for p in found]}")
    return found[0]


def locate_files(folder: str | Path, heads: bool = True) -> CheckpointFiles:
    """Find every file of a checkpoint folder; missing ones raise ``FileNotFoundError``.

    ``heads=False``: the folder has no head files (the original OpenVLA's)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"checkpoint folder not found: {folder}")
    config = folder / "config.json"
    if not config.is_file():
        raise FileNotFoundError(f"{folder}: config.json is missing")
    index = folder / "model.safetensors.index.json"
    single = folder / "model.safetensors"
    if index.is_file():
        idx = _read_json(index)
        wmap = idx.get("weight_map") if isinstance(idx, dict) else None
        if not isinstance(wmap, dict) or not wmap:
            raise ValueError(f"{index.name} in {folder} has no 'weight_map' object")
        names = sorted(set(wmap.values()))
        weights = tuple(folder / n for n in names)
        for p in weights:
            if not p.is_file():
                raise FileNotFoundError(f"{folder}: shard {p.name} (listed in {index.name}) is missing")
        index_path: Path | None = index
    elif single.is_file():
        weights, index_path = (single,), None
    else:
        raise FileNotFoundError(f"{folder}: neither model.safetensors nor model.safetensors.index.json found")
    stats = folder / "dataset_statistics.json"
    return CheckpointFiles(
        folder=folder,
        config=config,
        weights=weights,
        index=index_path,
        action_head=_one_head_file(folder, "action_head") if heads else None,
        proprio_projector=_one_head_file(folder, "proprio_projector") if heads else None,
        statistics=stats if stats.is_file() else None,
    )


def read_config(files: CheckpointFiles, num_images: int | None = None) -> OFTConfig:
    return OFTConfig.from_json(files.config, num_images=num_images)


def validate_statistics(stats: Any, config: OFTConfig, source: str, proprio: bool = True) -> dict[str, Any]:
    """Check every key has ``action`` (and with ``proprio``, ``proprio``) ``q01``/``q99`` of
    the right lengths (the original OpenVLA reads no proprio statistics)."""
    if not isinstance(stats, Mapping) or not stats:
        raise ValueError(f"{source}: dataset statistics must be a non-empty JSON object of dataset keys")
    parts = (("action", config.action_dim),) + ((("proprio", config.proprio_dim),) if proprio else ())
    for key, entry in stats.items():
        for part, dim in parts:
            block = entry.get(part) if isinstance(entry, Mapping) else None
            if not isinstance(block, Mapping):
                raise ValueError(f"{source}: statistics[{key!r}] lacks the {part!r} block")
            for field in ("q01", "q99") + (("mask",) if "mask" in block else ()):
                values = block.get(field)
                if not isinstance(values, list) or len(values) != dim:
                    raise ValueError(
                        f"{source}: statistics[{key!r}][{part!r}][{field!r}] must be a list of {dim} values, "
                        f"got {values!r}"
                    )
    return dict(stats)


def read_statistics(files: CheckpointFiles, config: OFTConfig, proprio: bool = True) -> dict[str, Any]:
    """``dataset_statistics.json``, or the ``norm_stats`` embedded in ``config.json``."""
    if files.statistics is not None:
        return validate_statistics(_read_json(files.statistics), config, files.statistics.name, proprio)
    if config.norm_stats:
        return validate_statistics(config.norm_stats, config, "config.json norm_stats", proprio)
    raise FileNotFoundError(
        f"{files.folder}: dataset_statistics.json is missing (and config.json has no norm_stats)"
    )


def unused_pattern(model: nn.Module, lm_head: bool = False) -> re.Pattern[str]:
    """Names of checkpoint tensors that cannot affect the actions for this model
    (``lm_head=True``: the model reads its LM head, as the original OpenVLA does)."""
    parts = []
    for tower_name in ("featurizer", "fused_featurizer"):
        tower = getattr(model.vision_backbone, tower_name)
        last = tower.full_depth - 1
        parts.append(
            rf"vision_backbone\.{tower_name}\.(blocks\.{last}\.|norm\.|fc_norm\.|attn_pool\.|head\.)"
        )
    if not lm_head:
        parts.append(r"language_model\.lm_head\.")
    return re.compile("^(" + "|".join(parts) + ")")


def expected_names_shapes(model: nn.Module) -> dict[str, dict[str, tuple[int, ...]]]:
    """``{"vla" | "action_head" | "proprio_projector": {checkpoint name: shape}}`` of a model.

    Head names are the bare ones (what the ``.pt`` files hold after ``module.``).
    """
    out: dict[str, dict[str, tuple[int, ...]]] = {"vla": {}, "action_head": {}, "proprio_projector": {}}
    for name, t in model.state_dict(keep_vars=True).items():
        group = name.split(".", 1)[0]
        if group in HEAD_GROUPS:
            out[group][name.split(".", 1)[1]] = tuple(t.shape)
        else:
            out["vla"][name] = tuple(t.shape)
    return out


def _read_safetensors(
    files: CheckpointFiles, expected: Mapping[str, tuple[int, ...]], unused: re.Pattern[str],
    dtype: torch.dtype, device: torch.device,
) -> dict[str, Tensor]:
    wmap: dict[str, str] | None = None
    if files.index is not None:
        wmap = _read_json(files.index)["weight_map"]
    seen: dict[str, str] = {}
    extra: list[str] = []
    out: dict[str, Tensor] = {}
    for path in files.weights:
        try:
            handle = safe_open(str(path), framework="pt", device=str(device))
        except Exception as e:  # safetensors raises its own error type for corrupt headers
            raise ValueError(f"{path.name} in {files.folder} is not a readable safetensors file: {e}") from e
        with handle as f:
            for name in f.keys():
                if name in seen:
                    raise ValueError(f"tensor {name!r} appears in both {seen[name]} and {path.name}")
                seen[name] = path.name
                if name not in expected:
                    if not unused.match(name):
                        extra.append(name)
                    continue
                shape = tuple(f.get_slice(name).get_shape())
                if shape != expected[name]:
                    raise ValueError(
                        f"{path.name}: tensor {name!r} has shape {list(shape)}, the model expects {list(expected[name])}"
                    )
                try:
                    t = f.get_tensor(name)
                except Exception as e:
                    raise ValueError(f"{path.name}: cannot read tensor {name!r}: {e}") from e
                out[name] = t.to(device=device, dtype=dtype if t.is_floating_point() else t.dtype)
    if wmap is not None:
        for name, fname in wmap.items():
            if seen.get(name) != fname:
                raise ValueError(
                    f"{files.index.name if files.index else 'index'} maps {name!r} to {fname}, "
                    f"but that file does not hold it"
                )
    if extra:
        raise ValueError(f"{files.folder}: unknown tensors in the VLA weights: {_listing(extra)}")
    missing = [n for n in expected if n not in out]
    if missing:
        where = files.index.name if files.index is not None else files.weights[0].name
        raise ValueError(f"{files.folder} ({where}): missing tensors: {_listing(missing)}")
    return out


def _read_head(
    path: Path, group: str, expected: Mapping[str, tuple[int, ...]], dtype: torch.dtype, device: torch.device
) -> dict[str, Tensor]:
    try:
        raw = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # pickle / zip errors of a corrupt file
        raise ValueError(
            f"{path.name} in {path.parent} is corrupt or not a tensor-only torch checkpoint "
            f"(torch.load(weights_only=True) failed with {type(e).__name__})"
        ) from e
    if not isinstance(raw, Mapping) or not all(isinstance(v, Tensor) for v in raw.values()):
        raise ValueError(f"{path.name}: expected a state dict of tensors, got {type(raw).__name__}")
    sd = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in raw.items()}
    extra = [k for k in sd if k not in expected]
    if extra:
        raise ValueError(f"{path.name}: unknown {group} tensors: {_listing(extra)}")
    missing = [k for k in expected if k not in sd]
    if missing:
        raise ValueError(f"{path.name}: missing {group} tensors: {_listing(missing)}")
    out = {}
    for k, v in sd.items():
        if tuple(v.shape) != expected[k]:
            raise ValueError(f"{path.name}: tensor {k!r} has shape {list(v.shape)}, the model expects {list(expected[k])}")
        out[f"{group}.{k}"] = v.to(device=device, dtype=dtype)
    return out


def load_weights(model: nn.Module, files: CheckpointFiles, dtype: torch.dtype, device: torch.device) -> None:
    """Read every tensor strictly and assign it into ``model`` (built on the meta device)."""
    expected = expected_names_shapes(model)
    lm_head = any(name.startswith("language_model.lm_head.") for name in expected["vla"])
    sd = _read_safetensors(files, expected["vla"], unused_pattern(model, lm_head), dtype, device)
    for group, path in (("action_head", files.action_head), ("proprio_projector", files.proprio_projector)):
        if path is not None:
            sd.update(_read_head(path, group, expected[group], dtype, device))
        elif expected[group]:
            raise ValueError(f"{files.folder}: the model has {group} tensors but no {group} file was located")
    model.load_state_dict(sd, strict=True, assign=True)
    left = [n for n, t in list(model.named_parameters()) + list(model.named_buffers()) if t.is_meta]
    if left:
        raise ValueError(f"{files.folder}: tensors left uninitialised after loading: {_listing(left)}")
