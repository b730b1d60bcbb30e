"""The original OpenVLA's prefill sequence and its token layout.

Per sample (official ``PrismaticForConditionalGeneration.forward``)::

    BOS | 256 patches of the one image | prompt ids after BOS (ending in 29871)

with positions ``0..L-1``: no proprio, no placeholders, no stop token. The last prompt token
is the read-out: its final hidden state gives the first action token's logits, so a
compressor can never remove it. Rows are right-padded like OFT's.
"""

from __future__ import annotations

import torch
from torch import Tensor

from team_vla.compress.layout import Role, Segment, TokenLayout
from team_vla.models.prismatic.sequence import PromptRow, pad_right, role_runs

__all__ = ["prefill_segments", "assemble_prefill"]


def prefill_segments(prompt_roles: list[Role], grid: int) -> list[Segment]:
    """Segments of one sample: BOS, the view's patches, the prompt; the last token read out."""
    segs = [Segment(Role.BOS, 1), Segment(Role.VISUAL, grid * grid, view=0)]
    segs += role_runs(prompt_roles[:-1])
    segs.append(Segment(prompt_roles[-1], 1, readout=True))
    return segs


def assemble_prefill(
    rows: list[PromptRow], token_embeddings: list[Tensor], patches: Tensor, grid: int
) -> tuple[Tensor, Tensor, TokenLayout]:
    """Layer-0 hidden states (B, S, D), position ids (B, S) and the layout.

    ``token_embeddings[b]`` holds the embeddings of ``rows[b].ids`` (BOS first); ``patches``
    is (B, grid^2, D).
    """
    seqs = [torch.cat([emb[:1], patches[i], emb[1:]], dim=0) for i, emb in enumerate(token_embeddings)]
    hidden, position_ids = pad_right(seqs)
    layout = TokenLayout.from_segments([prefill_segments(r.roles, grid) for r in rows], grid=grid, device=patches.device)
    return hidden, position_ids, layout

