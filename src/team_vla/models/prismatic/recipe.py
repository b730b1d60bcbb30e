"""The golden weight recipe and a writer of official-format checkpoint folders.

The recipe (``oft_golden/README.md``) makes every tensor from its name and shape alone, so
the golden vectors can be reproduced without the official code or stored weights. The
writer lays the tensors out exactly as a released OpenVLA-OFT folder does (sharded
safetensors + index, DDP-prefixed ``.pt`` heads, ``config.json``,
``dataset_statistics.json``); tests use it to build good and deliberately broken folders.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import torch
from safetensors.torch import save_file
from torch import Tensor, nn

from team_vla.models.fast_fill import fill_from_pool, normal_pool
from team_vla.models.recipe import recipe_tensor

__all__ = [
    "recipe_tensor",
    "recipe_state_dict",
    "normalize_names_shapes",
    "write_official_checkpoint",
    "GROUPS",
    "random_model",
]

#: the three weight groups of a checkpoint folder
GROUPS: tuple[str, ...] = ("vla", "action_head", "proprio_projector")

NamesShapes = dict[str, list[tuple[str, tuple[int, ...]]]]


# Models with more parameters than this get the fast (pool-tiled) random fill by default.
_FAST_INIT_THRESHOLD = 300_000_000


def random_model(
    make: Callable[[], nn.Module],
    seed: int,
    dtype: torch.dtype,
    device: str | torch.device,
    fast: bool | None,
    recipe_name: Callable[[str], str] = lambda name: name,
) -> nn.Module:
    """``make()`` built on the meta device and filled with recipe weights, in eval mode.

    With ``fast=False`` each tensor follows the golden recipe under ``recipe_name(name)``
    (seed 0 gives exactly the golden weights). ``fast=True`` (the default above 3e8
    parameters) tiles tensors from one shared pool of normal samples with the recipe's
    scales: deterministic and seconds for 7B, good for timing only.
    """
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    with torch.device("meta"):
        model = make()
    model = model.to(dtype=dtype).to_empty(device=torch.device(device))
    n = sum(p.numel() for p in model.parameters())
    use_fast = n > _FAST_INIT_THRESHOLD if fast is None else fast
    pool = normal_pool(seed, torch.device(device)) if use_fast else None
    with torch.no_grad():
        for full_name, p in model.named_parameters():
            name = recipe_name(full_name)
            if pool is None:
                p.copy_(recipe_tensor(name, p.shape, seed))
            else:
                fill_from_pool(p, name, pool)
    buffers = [name for name, _ in model.named_buffers()]
    if buffers:  # to_empty leaves buffers uninitialised; the models are designed to have none
        raise ValueError(f"random init cannot fill buffers {buffers}")
    model.eval().requires_grad_(False)
    return model


def recipe_state_dict(names_shapes: Iterable[tuple[str, Sequence[int]]], seed: int = 0) -> dict[str, Tensor]:
    """``{name: recipe_tensor(name, shape)}`` for ``[(name, shape), ...]``."""
    return {name: recipe_tensor(name, shape, seed) for name, shape in names_shapes}


def normalize_names_shapes(names_shapes: Mapping[str, Any], heads: bool = True) -> NamesShapes:
    """Accept ``config_<case>.json["state_dict"]`` or ``names_shapes_full.json`` layouts.

    Returns ``{"vla": [(name, shape)], "action_head": [...], "proprio_projector": [...]}``
    with the heads' *bare* names (no ``module.`` prefix); ``heads=False``: the VLA group only
    (the original OpenVLA has no heads).
    """
    out: NamesShapes = {}
    for group in GROUPS if heads else GROUPS[:1]:
        if group not in names_shapes:
            raise ValueError(f"names_shapes lacks the group {group!r} (has {sorted(names_shapes)})")
        entries = names_shapes[group]
        if isinstance(entries, Mapping):  # names_shapes_full.json: {"params": [...]}
            entries = entries.get("params", [])
        rows: list[tuple[str, tuple[int, ...]]] = []
        for e in entries:
            if isinstance(e, Mapping):
                name, shape = e["name"], e["shape"]
            else:
                name, shape = e[0], e[1]
            if name.startswith("module."):
                name = name[len("module.") :]
            rows.append((str(name), tuple(int(s) for s in shape)))
        out[group] = rows
    return out


def _split_balanced(rows: list[tuple[str, tuple[int, ...]]], shards: int) -> list[list[tuple[str, tuple[int, ...]]]]:
    total = sum(math.prod(s) for _, s in rows)
    target = total / shards
    parts: list[list[tuple[str, tuple[int, ...]]]] = [[] for _ in range(shards)]
    acc, k = 0, 0
    for row in rows:
        if k < shards - 1 and acc >= target * (k + 1) and parts[k]:
            k += 1
        parts[k].append(row)
        acc += math.prod(row[1])
    return parts


def write_official_checkpoint(
    folder: str | Path,
    names_shapes: Mapping[str, Any],
    checkpoint_config: Mapping[str, Any],
    norm_stats: Mapping[str, Any],
    shards: int = 2,
    *,
    step: int = 150000,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    heads: bool = True,
    adjust: Callable[[str, Tensor], Tensor] | None = None,
) -> Path:
    """Write recipe weights as an official OpenVLA-OFT checkpoint folder; returns the folder.

    ``heads=False`` writes an original-OpenVLA folder (no head files); ``adjust(name,
    tensor)`` may change a recipe tensor before it is saved (a golden case's scaling).

    ``names_shapes``: ``config_<case>.json["state_dict"]``, ``names_shapes_full.json`` or
    :func:`team_vla.models.openvla_oft.model.model_names_shapes`. ``checkpoint_config`` becomes ``config.json`` and
    ``norm_stats`` ``dataset_statistics.json``; no tokenizer files are written.

    ``shards == 1`` writes a single ``model.safetensors`` (no index); otherwise
    ``model-0000k-of-0000n.safetensors`` and ``model.safetensors.index.json``. The heads go
    to ``action_head--{step}_checkpoint.pt`` / ``proprio_projector--{step}_checkpoint.pt``
    with the DDP prefix ``module.``. Tensors are generated one shard at a time to keep the
    peak memory at about one shard.
    """
    if not isinstance(shards, int) or shards < 1:
        raise ValueError(f"shards must be an integer >= 1, got {shards!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ns = normalize_names_shapes(names_shapes, heads)
    vla = ns["vla"]
    if shards > len(vla):
        raise ValueError(f"shards ({shards}) must not exceed the number of tensors ({len(vla)})")

    def make(rows: list[tuple[str, tuple[int, ...]]]) -> dict[str, Tensor]:
        made = recipe_state_dict(rows, seed)
        if adjust is not None:
            made = {n: adjust(n, t) for n, t in made.items()}
        return {n: t.to(dtype).contiguous() for n, t in made.items()}

    if shards == 1:
        save_file(make(vla), str(folder / "model.safetensors"), metadata={"format": "pt"})
    else:
        weight_map: dict[str, str] = {}
        total_size = 0
        for k, part in enumerate(_split_balanced(vla, shards), start=1):
            fname = f"model-{k:05d}-of-{shards:05d}.safetensors"
            tensors = make(part)
            save_file(tensors, str(folder / fname), metadata={"format": "pt"})
            for n, t in tensors.items():
                weight_map[n] = fname
                total_size += t.numel() * t.element_size()
            del tensors
        index = {"metadata": {"total_size": total_size}, "weight_map": weight_map}
        (folder / "model.safetensors.index.json").write_text(json.dumps(index, indent=2))

    for group, prefix in (("action_head", "action_head"), ("proprio_projector", "proprio_projector")):
        if group not in ns:
            continue
        sd = {f"module.{n}": t.to(dtype) for n, t in recipe_state_dict(ns[group], seed).items()}
        torch.save(sd, folder / f"{prefix}--{step}_checkpoint.pt")

    (folder / "config.json").write_text(json.dumps(dict(checkpoint_config), indent=2))
    (folder / "dataset_statistics.json").write_text(json.dumps(dict(norm_stats), indent=2))
    return folder
