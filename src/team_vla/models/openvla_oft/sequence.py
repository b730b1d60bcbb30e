"""The layer-0 multimodal sequence of OpenVLA-OFT and its token layout.

Per sample, in order (official layout, LIBERO: 1 + 512 + 1 + P + 56 + 1 positions)::

    BOS | view-0 patches | view-1 patches | proprio | prompt after BOS (ends in 29871)
        | chunk*action_dim action placeholders (exact zero embeddings) | stop token (id 2)

The action head reads ``chunk * action_dim`` final hidden states starting one position left
of the placeholders: the last prompt token plus all placeholders but the last. The layout
marks exactly those positions as read-out, so pruning can never shift them.

Batches with different prompt lengths arrive right-padded with an ``attention_mask``; each
sample's sequence is built from its own real tokens (:mod:`team_vla.models.prismatic.sequence`)
and padded at the end (``Role.PAD``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from team_vla.compress.layout import Role, Segment, TokenLayout
from team_vla.models.prismatic.sequence import PromptRow, pad_right, role_runs

__all__ = ["row_segments", "assemble_sequence"]


def row_segments(prompt_roles: list[Role], num_images: int, grid: int, num_readout: int) -> list[Segment]:
    """Segments of one sample; read-out = last prompt token + first ``num_readout - 1`` placeholders."""
    segs = [Segment(Role.BOS, 1)]
    segs += [Segment(Role.VISUAL, grid * grid, view=v) for v in range(num_images)]
    segs.append(Segment(Role.PROPRIO, 1))
    segs += role_runs(prompt_roles[:-1])
    segs.append(Segment(prompt_roles[-1], 1, readout=True))
    segs.append(Segment(Role.ACTION, num_readout - 1, readout=True))
    segs.append(Segment(Role.ACTION, 1))
    segs.append(Segment(Role.STOP, 1))
    return segs


def assemble_sequence(
    rows: list[PromptRow],
    token_embeddings: list[Tensor],
    patches: Tensor,
    proprio: Tensor,
    stop_embedding: Tensor,
    num_readout: int,
    grid: int,
) -> tuple[Tensor, Tensor, TokenLayout]:
    """Layer-0 hidden states (B, S, D), position ids (B, S) and the layout.

    ``token_embeddings[b]`` holds the embeddings of ``rows[b].ids`` (BOS first);
    ``patches`` is (B, V * grid^2, D), ``proprio`` (B, D), ``stop_embedding`` (D,).
    """
    d = patches.shape[2]
    num_images = patches.shape[1] // (grid * grid)
    zeros = torch.zeros(num_readout, d, dtype=patches.dtype, device=patches.device)
    seqs = []
    for i, row in enumerate(rows):
        emb = token_embeddings[i]
        seqs.append(torch.cat([emb[:1], patches[i], proprio[i : i + 1], emb[1:], zeros, stop_embedding[None]], dim=0))
    hidden, position_ids = pad_right(seqs)
    layout = TokenLayout.from_segments(
        [row_segments(r.roles, num_images, grid, num_readout) for r in rows], grid=grid, device=patches.device
    )
    return hidden, position_ids, layout
