"""The pi0 prefix as a token layout: camera slots, prompt slots, and which of them are live.

openpi's prefix is ``[view 0 (P) | view 1 (P) | view 2 (P) | prompt (L)]`` with a pad mask
(``image_masks`` per view, ``token_masks`` per prompt slot), RoPE positions
``cumsum(pad) - 1`` and bidirectional attention over valid keys. Here every slot gets a
:class:`~team_vla.compress.layout.Role`: valid patches are ``VISUAL`` (views numbered among
the sample's *valid* views, so a masked slot is simply absent), masked patches and prompt
padding are ``PAD`` (the backbone masks them as keys), BOS is ``BOS``, the closing ``"\\n"``
(id 108) that openpi's tokenizer appends is ``TEMPLATE``, and the task text is
``INSTRUCTION``. There are no action tokens in the prefix.
"""

from __future__ import annotations

import torch
from torch import Tensor

from team_vla.compress.layout import Role, Segment, TokenLayout

__all__ = ["BOS_ID", "PROMPT_END_ID", "prefix_layout", "prefix_position_ids", "text_roles"]

#: PaliGemma BOS; openpi encodes the prompt with ``add_bos=True``.
BOS_ID = 2
#: the ``"\n"`` token openpi's pi0 tokenizer appends after the prompt (golden README).
PROMPT_END_ID = 108


def text_roles(tokens: list[int], valid: list[bool], instruction: list[bool] | None = None) -> list[Role]:
    """Role of each prompt slot of one sample.

    Without ``instruction``: BOS at the first valid slot if it is id 2, ``TEMPLATE`` for a
    last valid id 108, every other valid slot ``INSTRUCTION`` (openpi's pi0 prompt is exactly
    ``BOS + task text + "\\n"``). With ``instruction`` (bool per slot) those slots are the task
    text and the other valid slots ``TEMPLATE`` (``BOS`` for a leading id 2).
    """
    live = [i for i, ok in enumerate(valid) if ok]
    roles = [Role.PAD] * len(tokens)
    for j, i in enumerate(live):
        if j == 0 and tokens[i] == BOS_ID:
            roles[i] = Role.BOS
        elif instruction is not None:
            roles[i] = Role.INSTRUCTION if instruction[i] else Role.TEMPLATE
        elif j == len(live) - 1 and tokens[i] == PROMPT_END_ID:
            roles[i] = Role.TEMPLATE
        else:
            roles[i] = Role.INSTRUCTION
    return roles


def prefix_layout(
    image_masks: Tensor,
    tokens: Tensor,
    token_masks: Tensor,
    grid: int,
    instruction_mask: Tensor | None = None,
    device: torch.device | str | None = None,
) -> TokenLayout:
    """Layout of the full (undropped) prefix: (B, V * grid^2 + L), built from the masks and ids
    as host lists (free for the processor's host tensors) on ``device`` (default: the ids')."""
    p = grid * grid
    rows: list[list[Segment]] = []
    ims = image_masks.tolist()
    toks = tokens.tolist()
    tms = token_masks.tolist()
    ins = instruction_mask.tolist() if instruction_mask is not None else None
    for b in range(tokens.shape[0]):
        segs: list[Segment] = []
        view = 0
        for ok in ims[b]:
            if ok:
                segs.append(Segment(Role.VISUAL, p, view=view))
                view += 1
            else:
                segs.append(Segment(Role.PAD, p))
        for role in text_roles(toks[b], tms[b], ins[b] if ins is not None else None):
            segs.append(Segment(role, 1))
        rows.append(segs)
    return TokenLayout.from_segments(rows, grid, device=tokens.device if device is None else device)


def prefix_position_ids(image_masks: Tensor, token_masks: Tensor, patches: int) -> Tensor:
    """openpi's ``cumsum(pad) - 1`` over the full prefix: (B, V * patches + L) long."""
    pad = torch.cat([image_masks.repeat_interleave(patches, dim=1), token_masks], dim=1).long()
    return torch.cumsum(pad, dim=1) - 1
