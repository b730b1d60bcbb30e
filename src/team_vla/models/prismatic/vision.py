"""The fused DINOv2 + SigLIP vision backbone of OpenVLA-OFT, built from timm.

Each tower is a stock timm ViT (``pretrained=False``) trimmed to what the policy reads: the
output of block ``depth - 2`` with no final norm and without prefix tokens. The last block,
the final norm and SigLIP's attention-pool head cannot change the features, so they are
removed instead of being run and thrown away (the official code runs them); their checkpoint
tensors are skipped knowingly by the loader. timm's ``LayerScale`` is swapped for a module
whose parameter is called ``scale_factor``, the name the released checkpoint uses, so that
module names equal checkpoint names and loading needs no renaming.
"""

from __future__ import annotations

from typing import Any, Mapping

import timm
import torch
from timm.layers import LayerScale
from torch import Tensor, nn

from team_vla.compress.towers import TowerMethod, run_tower
from team_vla.models.prismatic.config import OFTConfig
from team_vla.models.prismatic.tower_blocks import TimmTowerBlocks

__all__ = ["ScaleFactor", "build_tower", "tower_features", "FusedVisionBackbone", "UNUSED_TOWER_PARTS"]

#: top-level tower submodules that exist in timm (and in checkpoints) but never affect features
UNUSED_TOWER_PARTS: tuple[str, ...] = ("norm", "fc_norm", "attn_pool", "head")


class ScaleFactor(nn.Module):
    """LayerScale (``x * scale_factor``) under the checkpoint's parameter name."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.scale_factor = nn.Parameter(torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.scale_factor


def build_tower(
    timm_id: str, img_size: int, act_layer: str | None = None, kwargs: Mapping[str, Any] | None = None
) -> nn.Module:
    """A timm ViT that returns block ``depth-2``'s tokens (prefix tokens still included)."""
    try:
        tower = timm.create_model(
            timm_id, pretrained=False, num_classes=0, img_size=img_size, act_layer=act_layer, **dict(kwargs or {})
        )
    except (RuntimeError, TypeError, ValueError) as e:  # unknown id or bad kwargs
        raise ValueError(f"timm_model_ids: cannot build timm model {timm_id!r}: {e}") from e
    if not hasattr(tower, "blocks") or not hasattr(tower, "patch_embed"):
        raise ValueError(f"timm_model_ids: {timm_id!r} is not a timm VisionTransformer")
    depth = len(tower.blocks)
    if depth < 2:
        raise ValueError(f"timm tower {timm_id!r} has {depth} blocks; at least 2 are needed")
    tower.blocks = tower.blocks[: depth - 1]
    tower.norm = nn.Identity()
    if hasattr(tower, "fc_norm"):
        tower.fc_norm = nn.Identity()
    if hasattr(tower, "head"):
        tower.head = nn.Identity()
    if getattr(tower, "attn_pool", None) is not None:
        tower.attn_pool = None
    for block in tower.blocks:
        for name in ("ls1", "ls2"):
            ls = getattr(block, name, None)
            if isinstance(ls, LayerScale):
                setattr(block, name, ScaleFactor(ls.gamma.shape[0]).to(device=ls.gamma.device, dtype=ls.gamma.dtype))
    tower.full_depth = depth  # type: ignore[attr-defined]
    return tower


def tower_features(tower: nn.Module, images: Tensor, method: TowerMethod | None = None, label: str = "tower") -> Tensor:
    """(N, 3, H, W) -> (N, patches, dim): trimmed blocks, no norm, prefix tokens dropped.

    With a tower ``method`` the blocks run through :func:`team_vla.compress.towers.run_tower`
    (timm's ``forward_features`` step by step: patch embed, position embedding, patch drop,
    pre-norm, the blocks, norm) and come back on the full grid."""
    if method is None:
        x = tower.forward_features(images)
    else:
        x = tower.norm_pre(tower.patch_drop(tower._pos_embed(tower.patch_embed(images))))
        grid = tuple(int(g) for g in tower.patch_embed.grid_size)
        x = tower.norm(run_tower(x, method, TimmTowerBlocks(tower), tower.num_prefix_tokens, grid, label))
    return x[:, tower.num_prefix_tokens :]


class FusedVisionBackbone(nn.Module):
    """Two towers; per patch ``cat([DINOv2, SigLIP])``; images concatenated on the patch axis."""

    def __init__(self, config: OFTConfig) -> None:
        super().__init__()
        self.num_images = config.num_images
        self.featurizer = build_tower(
            config.timm_model_ids[0], config.image_sizes[0], config.timm_override_act_layers[0], config.timm_kwargs[0]
        )
        self.fused_featurizer = build_tower(
            config.timm_model_ids[1], config.image_sizes[1], config.timm_override_act_layers[1], config.timm_kwargs[1]
        )
        grids = [tuple(t.patch_embed.grid_size) for t in (self.featurizer, self.fused_featurizer)]
        if grids[0] != grids[1] or grids[0][0] != grids[0][1]:
            raise ValueError(f"both towers need the same square patch grid, got {grids}")
        if config.image_sizes[0] != config.image_sizes[1]:
            raise ValueError(f"image_sizes must be equal for both towers, got {config.image_sizes}")
        self.grid = grids[0][0]
        self.image_size = config.image_sizes[0]
        self.embed_dim = self.featurizer.embed_dim + self.fused_featurizer.embed_dim
        self.tower_method: TowerMethod | None = None  # the tower stage (compress.towers); None = stock

    def towers(self) -> dict[str, nn.Module]:
        return {"featurizer": self.featurizer, "fused_featurizer": self.fused_featurizer}

    def check_tower_method(self, method: TowerMethod) -> None:
        """Every tower has timm's plain blocks and the method accepts its shape."""
        for name, tower in self.towers().items():
            blocks = TimmTowerBlocks(tower)
            prefix = tower.num_prefix_tokens
            method.check_tower(blocks.num_blocks, prefix + self.grid * self.grid, prefix, (self.grid, self.grid))

    def tower_lengths(self) -> dict[str, list[tuple[int, int]]]:
        """Per tower, per block, one image's (attention, MLP) token counts under the tower method."""
        method = self.tower_method or TowerMethod()
        return {
            name: method.lengths(len(t.blocks), t.num_prefix_tokens, (self.grid, self.grid))
            for name, t in self.towers().items()
        }

    @property
    def patches_per_image(self) -> int:
        return self.grid * self.grid

    def forward(self, pixel_values: Tensor) -> Tensor:
        """(B, 6 * V, H, W) -> (B, V * grid^2, embed_dim); per image [tower-0 RGB, tower-1 RGB]."""
        if pixel_values.dim() != 4:
            raise ValueError(f"pixel_values must be (B, C, H, W), got shape {tuple(pixel_values.shape)}")
        b, c, h, w = pixel_values.shape
        v = self.num_images
        if c != 6 * v or h != self.image_size or w != self.image_size:
            raise ValueError(
                f"pixel_values must be (B, {6 * v}, {self.image_size}, {self.image_size}) for {v} images, "
                f"got {tuple(pixel_values.shape)}"
            )
        x = pixel_values.reshape(b * v, 6, h, w)
        a = tower_features(self.featurizer, x[:, :3], self.tower_method, "featurizer")
        s = tower_features(self.fused_featurizer, x[:, 3:], self.tower_method, "fused_featurizer")
        feats = torch.cat([a, s], dim=-1)
        return feats.reshape(b, v * feats.shape[1], feats.shape[2])
