"""The SigLIP vision tower of PaliGemma and its one-layer projector, under openpi's names.

Our own modules rather than timm's: timm's SigLIP fuses q/k/v into one ``qkv`` weight and
names the patch embedding ``patch_embed.proj``, while openpi checkpoints store HF names
(``embeddings.patch_embedding``, ``encoder.layers.N.self_attn.q_proj``, ``post_layernorm``).
Matching the names lets a checkpoint load without renaming or re-packing tensors.

Maths (HF ``modeling_siglip`` as openpi patches it): a stride-14 conv patch embedding plus a
learned position embedding, both kept float32 in a bfloat16 model (the sum is cast to the
encoder's dtype), pre-norm encoder layers with LayerNorm (eps 1e-6), softmax attention
(float32 softmax), a tanh-GELU MLP, and a final LayerNorm; no pooling head. The projector
is ``Linear(hidden, vlm_width)`` and its output is **not** divided by sqrt(width).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from team_vla.compress.towers import TowerMethod, run_tower
from team_vla.models.pi0.config import SiglipConfig

__all__ = ["SiglipVisionTower", "VisionModel", "Projector"]


class SiglipEmbeddings(nn.Module):
    def __init__(self, cfg: SiglipConfig) -> None:
        super().__init__()
        self.patch_embedding = nn.Conv2d(3, cfg.hidden_size, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.position_embedding = nn.Embedding(cfg.num_patches, cfg.hidden_size)

    def forward(self, pixels: Tensor) -> Tensor:
        w = self.patch_embedding.weight
        x = self.patch_embedding(pixels.to(w.dtype)).flatten(2).transpose(1, 2)
        return x + self.position_embedding.weight.unsqueeze(0)


class SiglipAttention(nn.Module):
    def __init__(self, cfg: SiglipConfig) -> None:
        super().__init__()
        d = cfg.hidden_size
        self.num_heads, self.head_dim = cfg.num_attention_heads, d // cfg.num_attention_heads
        self.k_proj = nn.Linear(d, d)
        self.v_proj = nn.Linear(d, d)
        self.q_proj = nn.Linear(d, d)
        self.out_proj = nn.Linear(d, d)

    def forward(self, x: Tensor) -> Tensor:
        return self._attend(x, None)[0]

    def with_keys(self, x: Tensor, key_bias: Tensor | None) -> tuple[Tensor, Tensor]:
        """The attention output and the keys' head mean (B, S, head_dim); ``key_bias`` (B, S)
        is added to every query's logit of each key (the tower stage's proportional attention)."""
        out, k = self._attend(x, key_bias)
        return out, k.mean(dim=1)

    def _attend(self, x: Tensor, key_bias: Tensor | None) -> tuple[Tensor, Tensor]:
        b, s, d = x.shape
        q = self.q_proj(x).view(b, s, self.num_heads, self.head_dim).transpose(1, 2)
        k = self.k_proj(x).view(b, s, self.num_heads, self.head_dim).transpose(1, 2)
        v = self.v_proj(x).view(b, s, self.num_heads, self.head_dim).transpose(1, 2)
        mask = None if key_bias is None else key_bias[:, None, None, :].to(q.dtype)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out_proj(out.transpose(1, 2).reshape(b, s, d)), k


class SiglipMLP(nn.Module):
    def __init__(self, cfg: SiglipConfig) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cfg.hidden_size, cfg.intermediate_size)
        self.fc2 = nn.Linear(cfg.intermediate_size, cfg.hidden_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SiglipEncoderLayer(nn.Module):
    def __init__(self, cfg: SiglipConfig) -> None:
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(cfg.hidden_size, eps=cfg.layer_norm_eps)
        self.self_attn = SiglipAttention(cfg)
        self.layer_norm2 = nn.LayerNorm(cfg.hidden_size, eps=cfg.layer_norm_eps)
        self.mlp = SiglipMLP(cfg)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.self_attn(self.layer_norm1(x))
        return x + self.mlp(self.layer_norm2(x))


class SiglipEncoder(nn.Module):
    def __init__(self, cfg: SiglipConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList([SiglipEncoderLayer(cfg) for _ in range(cfg.num_hidden_layers)])


class SiglipTowerBlocks:
    """The encoder layers as :class:`team_vla.compress.towers.TowerBlocks` (the stock layer,
    and its pre-norms / attention / MLP branches, the same maths)."""

    def __init__(self, layers: nn.ModuleList) -> None:
        self.layers = layers

    @property
    def num_blocks(self) -> int:
        return len(self.layers)

    def block(self, i: int, x: Tensor) -> Tensor:
        return self.layers[i](x)

    def norm1(self, i: int, x: Tensor) -> Tensor:
        return self.layers[i].layer_norm1(x)

    def attention(self, i: int, h: Tensor, key_bias: Tensor | None) -> tuple[Tensor, Tensor]:
        return self.layers[i].self_attn.with_keys(h, key_bias)

    def norm2(self, i: int, x: Tensor) -> Tensor:
        return self.layers[i].layer_norm2(x)

    def mlp(self, i: int, h: Tensor) -> Tensor:
        return self.layers[i].mlp(h)


class SiglipVisionTower(nn.Module):
    """``vision_model``: embeddings, encoder, post_layernorm."""

    def __init__(self, cfg: SiglipConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.embeddings = SiglipEmbeddings(cfg)
        self.encoder = SiglipEncoder(cfg)
        self.post_layernorm = nn.LayerNorm(cfg.hidden_size, eps=cfg.layer_norm_eps)
        self.tower_method: TowerMethod | None = None  # the tower stage (compress.towers); None = stock

    @property
    def grid(self) -> tuple[int, int]:
        g = self.cfg.image_size // self.cfg.patch_size
        return g, g

    def check_tower_method(self, method: TowerMethod) -> None:
        method.check_tower(len(self.encoder.layers), self.cfg.num_patches, 0, self.grid)

    def tower_lengths(self) -> dict[str, list[tuple[int, int]]]:
        """One image's (attention, MLP) token counts per layer under the tower method."""
        return {"siglip": (self.tower_method or TowerMethod()).lengths(len(self.encoder.layers), 0, self.grid)}

    def forward(self, pixels: Tensor) -> Tensor:
        """(N, 3, S, S) in [-1, 1] -> (N, patches, hidden) after the final LayerNorm."""
        size = self.cfg.image_size
        if pixels.dim() != 4 or tuple(pixels.shape[1:]) != (3, size, size):
            raise ValueError(f"images must be (N, 3, {size}, {size}), got {tuple(pixels.shape)}")
        x = self.embeddings(pixels)
        x = x.to(self.encoder.layers[0].self_attn.q_proj.weight.dtype) if len(self.encoder.layers) else x
        if self.tower_method is not None:
            x = run_tower(x, self.tower_method, SiglipTowerBlocks(self.encoder.layers), 0, self.grid, "siglip")
        else:
            for layer in self.encoder.layers:
                x = layer(x)
        return self.post_layernorm(x)


class VisionModel(nn.Module):
    """Container so that names read ``vision_tower.vision_model.*``."""

    def __init__(self, cfg: SiglipConfig) -> None:
        super().__init__()
        self.vision_model = SiglipVisionTower(cfg)

    def forward(self, pixels: Tensor) -> Tensor:
        return self.vision_model(pixels)


class Projector(nn.Module):
    """``multi_modal_projector.linear``: SigLIP width -> VLM width, no scaling."""

    def __init__(self, vision_width: int, vlm_width: int) -> None:
        super().__init__()
        self.linear = nn.Linear(vision_width, vlm_width)

    def forward(self, x: Tensor) -> Tensor:
        return self.linear(x.to(self.linear.weight.dtype))

