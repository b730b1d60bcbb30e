"""The prompt of both Prismatic families (OpenVLA-OFT, OpenVLA): its rows and token roles.

A batch's ``input_ids`` arrive right-padded with an ``attention_mask``; each sample's real
prompt (BOS first, 29871 last) is split out with a role per token (the official template's
words, the task text), checked against the vocabulary and the attached method's needs, and
each family assembles its own layer-0 sequence around it (OFT: ``openvla_oft/sequence.py``,
OpenVLA: ``openvla/sequence.py``), padded at the end by :func:`pad_right`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from team_vla.compress.layout import Role, Segment
from team_vla.models.prismatic.config import PROMPT_END_TOKEN, TEMPLATE_PREFIX, TEMPLATE_SUFFIX

__all__ = [
    "PromptRow",
    "split_prompts",
    "default_prompt_roles",
    "role_runs",
    "pad_right",
    "checked_prompt_rows",
]


@dataclass(frozen=True)
class PromptRow:
    """One sample's real prompt: ids (BOS first, 29871 last) and a role per id after BOS.

    ``roles_known`` is False when the roles are a guess: no ``instruction_mask`` was given
    and the prompt is not the official template, so the task text cannot be told apart
    from other words.
    """

    ids: list[int]
    roles: list[Role]
    roles_known: bool = True


def default_prompt_roles(ids_after_bos: list[int]) -> tuple[list[Role], bool]:
    """Roles when no ``instruction_mask`` is given, and whether they are certain.

    The official prompt ``In: What action should the robot take to {task}?\nOut:`` + 29871
    is recognised by its Llama-2 ids (:data:`TEMPLATE_PREFIX`, :data:`TEMPLATE_SUFFIX`):
    the words around the task are TEMPLATE, the task text INSTRUCTION. Any other prompt
    gets a guess, returned with ``False``: INSTRUCTION on everything but a trailing
    ``?\nOut:`` + 29871 or, failing that, the final 29871 (the empty piece is never task
    text). A method that needs instruction roles must then be given the processor's
    ``instruction_mask``.
    """
    n, head, tail = len(ids_after_bos), len(TEMPLATE_PREFIX), len(TEMPLATE_SUFFIX)
    has_suffix = n >= tail and tuple(ids_after_bos[-tail:]) == TEMPLATE_SUFFIX
    if has_suffix and n >= head + tail and tuple(ids_after_bos[:head]) == TEMPLATE_PREFIX:
        return [Role.TEMPLATE] * head + [Role.INSTRUCTION] * (n - head - tail) + [Role.TEMPLATE] * tail, True
    roles = [Role.INSTRUCTION] * n
    if has_suffix:
        roles[-tail:] = [Role.TEMPLATE] * tail
    elif n and ids_after_bos[-1] == PROMPT_END_TOKEN:
        roles[-1] = Role.TEMPLATE
    return roles, False


def _host_array(t: Tensor, dtype: torch.dtype) -> np.ndarray:
    """A prompt tensor as a numpy array (zero-copy for the CPU tensors the processor makes)."""
    return t.detach().to("cpu", dtype).numpy()


def split_prompts(
    input_ids: Tensor, attention_mask: Tensor | None, instruction_mask: Tensor | None, bos_id: int
) -> list[PromptRow]:
    """Per-sample real prompts (29871 appended where missing) with their roles."""
    if input_ids.dim() != 2 or input_ids.dtype in (torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.bool):
        raise ValueError(f"input_ids must be a (B, T) integer tensor, got {input_ids.dtype} {tuple(input_ids.shape)}")
    b, t = input_ids.shape
    if b < 1 or t < 1:
        raise ValueError(f"input_ids must be non-empty, got shape {(b, t)}")
    # The prompt tensors are host data (the processor's output): read them as numpy arrays,
    # once each; a caller that passes device tensors pays one copy per tensor here.
    if attention_mask is None:
        lengths = [t] * b
    else:
        if tuple(attention_mask.shape) != (b, t):
            raise ValueError(f"attention_mask must have shape {(b, t)}, got {tuple(attention_mask.shape)}")
        am = _host_array(attention_mask, torch.long)
        if ((am != 0) & (am != 1)).any():
            raise ValueError("attention_mask must hold only 0 and 1")
        lengths = [int(n) for n in am.sum(axis=1)]
        for i, n in enumerate(lengths):
            if n < 1 or (am[i, :n] == 0).any() or (am[i, n:] != 0).any():
                raise ValueError(
                    f"attention_mask row {i} must be right-padded (ones, then zeros) with at least one 1, "
                    f"got {am[i].tolist()}"
                )
    if instruction_mask is not None and tuple(instruction_mask.shape) != (b, t):
        raise ValueError(f"instruction_mask must have shape {(b, t)}, got {tuple(instruction_mask.shape)}")
    ids_all = _host_array(input_ids, torch.long).tolist()
    inst_all = _host_array(instruction_mask, torch.bool).tolist() if instruction_mask is not None else None
    rows = []
    for i in range(b):
        ids = ids_all[i][: lengths[i]]
        if ids[0] != bos_id:
            raise ValueError(f"input_ids row {i} must start with the BOS id {bos_id}, got {ids[0]}")
        appended = ids[-1] != PROMPT_END_TOKEN
        if appended:
            ids = ids + [PROMPT_END_TOKEN]
        if inst_all is None:
            roles, known = default_prompt_roles(ids[1:])
        else:
            flags = inst_all[i][1 : lengths[i]] + ([False] if appended else [])
            roles, known = [Role.INSTRUCTION if f else Role.TEMPLATE for f in flags], True
        rows.append(PromptRow(ids=ids, roles=roles, roles_known=known))
    return rows


def role_runs(roles: list[Role]) -> list[Segment]:
    """One segment per run of equal roles, in order."""
    segs, start = [], 0
    for j in range(1, len(roles) + 1):
        if j == len(roles) or roles[j] != roles[start]:
            segs.append(Segment(roles[start], j - start))
            start = j
    return segs


def pad_right(seqs: list[Tensor]) -> tuple[Tensor, Tensor]:
    """Per-sample (S_b, D) sequences -> (B, S, D) right-padded with zeros and (B, S) position
    ids ``0..S_b-1`` (0 on the padding)."""
    width = max(s.shape[0] for s in seqs)
    first = seqs[0]
    hidden = first.new_zeros(len(seqs), width, first.shape[1])
    position_ids = torch.zeros(len(seqs), width, dtype=torch.long, device=first.device)
    for i, s in enumerate(seqs):
        hidden[i, : s.shape[0]] = s
        position_ids[i, : s.shape[0]] = torch.arange(s.shape[0], device=first.device)
    return hidden, position_ids


def checked_prompt_rows(
    input_ids: Tensor,
    attention_mask: Tensor | None,
    instruction_mask: Tensor | None,
    bos_id: int,
    vocab_size: int,
    roles_needed_by: str | None,
    prompt_name: str = "the official prompt",
) -> list[PromptRow]:
    """:func:`split_prompts` plus the checks both Prismatic families make before embedding:
    a method that needs the task text's roles (``roles_needed_by``: its name, None when the
    attached method does not) must get them, and every id must be in the vocabulary."""
    rows = split_prompts(input_ids, attention_mask, instruction_mask, bos_id)
    unknown = [i for i, r in enumerate(rows) if not r.roles_known]
    if unknown and roles_needed_by is not None:
        raise ValueError(
            f"input_ids row(s) {unknown} are not {prompt_name} and no instruction_mask was given, but "
            f"method {roles_needed_by!r} needs to know which tokens are the task text: pass "
            "instruction_mask (B, T) bool, True on the task-text tokens (the processor returns it)"
        )
    for i, r in enumerate(rows):
        bad = [t for t in r.ids if not 0 <= t < vocab_size]
        if bad:
            raise ValueError(f"input_ids row {i} holds ids outside [0, {vocab_size}): {bad[:5]}")
    return rows
