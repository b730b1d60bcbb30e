"""SmolVLM2's vision side: the SigLIP tower (512 px, patch 16) and the pixel-shuffle connector.

The tower reuses pi0's SigLIP modules (same HF names: ``embeddings.patch_embedding``,
``encoder.layers.N.self_attn.q_proj``, ``post_layernorm``; same maths: pre-LN blocks,
tanh-GELU MLP, LayerNorm eps 1e-6). Position ids are ``arange(1024)`` for the full grid
(transformers 5.x; ``smolvla.md``), so the position table is added row for row.

Its forward is an explicit loop over blocks with one hook point, ``block_hook(i, x) -> x``
before block i: a tower-side token-merging stage attaches there (``x`` is (N, patches, D)
with every row still a full grid when it returns). The tower stage of issue 30
(``tower_method``, docs/towers.md) runs the blocks through ``compress.towers.run_tower``
instead, which hands its tokens back on the full grid, so pixel shuffle sees 1024 patches.

The connector (transformers ``SmolVLMConnector``): pixel shuffle with factor f = 4 -- token
(i, j) of the 8 x 8 output grid concatenates the 4 x 4 block of patches rows 4i..4i+3,
columns 4j..4j+3, channels ordered (row offset, column offset, feature) -- then
``Linear(16 D -> text width, bias=False)``.
"""

from __future__ import annotations

from typing import Callable

from torch import Tensor, nn

from team_vla.compress.towers import run_tower
from team_vla.models.pi0.vision import SiglipTowerBlocks, SiglipVisionTower

__all__ = ["SmolVisionTower", "Connector", "pixel_shuffle"]


class SmolVisionTower(SiglipVisionTower):
    """``vision_model``: embeddings, encoder blocks (an explicit loop), post_layernorm."""

    #: called as ``x = block_hook(i, x)`` before encoder block i (None: no hook)
    block_hook: Callable[[int, Tensor], Tensor] | None = None

    def forward(self, pixels: Tensor) -> Tensor:
        """(N, 3, S, S) in [-1, 1] -> (N, patches, hidden) after the final LayerNorm."""
        size = self.cfg.image_size
        if pixels.dim() != 4 or tuple(pixels.shape[1:]) != (3, size, size):
            raise ValueError(f"images must be (N, 3, {size}, {size}), got {tuple(pixels.shape)}")
        x = self.embeddings(pixels)
        if self.tower_method is not None:  # the tower stage (compress.towers): the grid comes back whole
            x = run_tower(x, self.tower_method, SiglipTowerBlocks(self.encoder.layers), 0, self.grid, "siglip")
            return self.post_layernorm(x)
        for i, block in enumerate(self.encoder.layers):
            if self.block_hook is not None:
                x = self.block_hook(i, x)
            x = block(x)
        return self.post_layernorm(x)


def pixel_shuffle(x: Tensor, factor: int) -> Tensor:
    """(N, S*S, D) patches of a square grid -> (N, (S/f)^2, f*f*D) superpatches (row-major)."""
    n, seq, d = x.shape
    side = int(round(seq**0.5))
    if side * side != seq or side % factor:
        raise ValueError(f"pixel shuffle needs a square grid divisible by {factor}, got {seq} patches")
    g = side // factor
    return x.view(n, g, factor, g, factor, d).permute(0, 1, 3, 2, 4, 5).reshape(n, g * g, factor * factor * d)


class _Projection(nn.Module):
    def __init__(self, fan_in: int, width: int) -> None:
        super().__init__()
        self.proj = nn.Linear(fan_in, width, bias=False)


class Connector(nn.Module):
    """``connector``: pixel shuffle, then ``modality_projection.proj``."""

    def __init__(self, vision_width: int, factor: int, text_width: int) -> None:
        super().__init__()
        self.factor = factor
        self.modality_projection = _Projection(vision_width * factor * factor, text_width)

    def forward(self, x: Tensor) -> Tensor:
        return self.modality_projection.proj(pixel_shuffle(x, self.factor))
