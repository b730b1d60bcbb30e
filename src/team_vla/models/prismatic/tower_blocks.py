"""A timm ViT's blocks as :class:`team_vla.compress.towers.TowerBlocks` (OFT's and OpenVLA's towers).

``block`` is timm's own ``Block.forward``; the branches repeat its maths (timm 1.0
``Block.forward``: ``x + ls1(attn(norm1(x)))``, ``x + ls2(mlp(norm2(x)))``; ``Attention.forward``:
fused qkv, ``q_norm``/``k_norm``, SDPA, ``norm``, optional gate, ``proj``) with a key bias
added to the logits (SDPA's float ``attn_mask``) and the keys' head mean handed back.
Eval only: attention dropout and drop-path are not run.
"""

from __future__ import annotations

from timm.models.vision_transformer import Attention, Block
from torch import Tensor, nn
from torch.nn import functional as F

__all__ = ["TimmTowerBlocks"]


class TimmTowerBlocks:
    def __init__(self, tower: nn.Module) -> None:
        self.blocks = list(tower.blocks)
        for i, blk in enumerate(self.blocks):
            if type(blk) is not Block or type(blk.attn) is not Attention:
                raise ValueError(
                    f"tower methods need timm's plain Block/Attention; block {i} is "
                    f"{type(blk).__name__}/{type(getattr(blk, 'attn', None)).__name__}"
                )

    @property
    def num_blocks(self) -> int:
        return len(self.blocks)

    def block(self, i: int, x: Tensor) -> Tensor:
        return self.blocks[i](x)

    def norm1(self, i: int, x: Tensor) -> Tensor:
        return self.blocks[i].norm1(x)

    def attention(self, i: int, h: Tensor, key_bias: Tensor | None) -> tuple[Tensor, Tensor]:
        blk = self.blocks[i]
        attn = blk.attn
        b, n, _ = h.shape
        gate = attn.gate(h).sigmoid() if getattr(attn, "gate", None) is not None else None
        qkv = attn.qkv(h).reshape(b, n, 3, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = attn.q_norm(q), attn.k_norm(k)
        mask = None if key_bias is None else key_bias[:, None, None, :].to(q.dtype)
        if attn.fused_attn:
            x = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        else:
            logits = (q * attn.scale) @ k.transpose(-2, -1)
            if mask is not None:
                logits = logits + mask
            x = logits.softmax(dim=-1) @ v
        x = x.transpose(1, 2).reshape(b, n, attn.attn_dim)
        x = attn.norm(x)
        if gate is not None:
            x = x * gate
        x = attn.proj(x)
        return blk.ls1(x), k.mean(dim=1)

    def norm2(self, i: int, x: Tensor) -> Tensor:
        return self.blocks[i].norm2(x)

    def mlp(self, i: int, h: Tensor) -> Tensor:
        blk = self.blocks[i]
        return blk.ls2(blk.mlp(h))
