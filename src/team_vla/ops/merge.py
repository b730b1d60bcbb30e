"""Stage-2 action-guided soft bipartite merging (team-spec 11-14).

Pure functions: :func:`rank_by_guidance` scores visual tokens by their best cosine to the
guide tokens (instruction + action placeholders); :func:`soft_bipartite_merge` folds the
targets into the sources with softmax weights over ``rms(T) @ rms(S).T / sqrt(d)``.

Every product here is float32 whatever the model's dtype and device (team-spec 12). Real
mid-layer hidden states share a strong common direction, so their cosines crowd near one
value: rounding the dot products to bfloat16 reorders the top-M sources (and CPU and GPU
would then pick different sources for the same input). The matrices are small (a few
hundred tokens by d), so float32 costs well under a millisecond more.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from team_vla.ops._checks import check_bool, check_finite, check_float, check_tensor

RMS_EPS = 1e-6
_EPS = 1e-12  # as F.normalize: a zero vector has cosine 0, not NaN


def _inv_rms(x: Tensor) -> Tensor:
    """(B, N) float32 ``1 / sqrt(mean(x^2) + eps)``: the parameter-free RMS norm's scale."""
    norm = torch.linalg.vector_norm(x, dim=-1, dtype=torch.float32)
    return torch.rsqrt(norm.square() / x.shape[-1] + RMS_EPS)


def _check_pair(a_name: str, a: Tensor, b_name: str, b: Tensor) -> None:
    check_tensor(a_name, a, 3, "(B, N, D)")
    check_tensor(b_name, b, 3, "(B, N, D)")
    check_float(a_name, a)
    check_float(b_name, b)
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"{b_name} batch size {b.shape[0]} != {a_name} batch size {a.shape[0]}")
    if a.shape[2] != b.shape[2]:
        raise ValueError(f"{b_name} embedding size D={b.shape[2]} != {a_name} D={a.shape[2]}; they must match")


def _check_mask(name: str, mask: Tensor | None, shape: tuple[int, int]) -> None:
    if mask is None:
        return
    check_tensor(name, mask, 2, "(B, N)")
    check_bool(name, mask)
    if tuple(mask.shape) != shape:
        raise ValueError(f"{name} has shape {tuple(mask.shape)}, expected {shape}")


def _check_result(result: Tensor, *inputs: tuple[str, Tensor]) -> None:
    """NaN/inf in an input reaches every similarity it touches: check the small result and
    only scan the large inputs (to name the culprit) when something is wrong."""
    if not bool(torch.isfinite(result).all()):
        for name, x in inputs:
            check_finite(name, x)
        raise ValueError("similarities are not finite; the inputs hold extreme values")


def rank_by_guidance(
    visual: Tensor, guide: Tensor, guide_mask: Tensor | None = None, validate: bool = True
) -> Tensor:
    """(B, N) float32: each visual token's maximum cosine similarity over the valid guides.

    ``validate=False`` skips the two device reads (every row has a guide; the similarities
    are finite) for a caller that knows the first on the host and checks the second downstream.
    """
    _check_pair("visual", visual, "guide", guide)
    _check_mask("guide_mask", guide_mask, tuple(guide.shape[:2]))
    if guide.shape[1] == 0 or (validate and guide_mask is not None and not bool(guide_mask.any(dim=1).all())):
        raise ValueError("guide is empty for at least one sample: every sample needs >= 1 guide token (G >= 1)")
    dots = torch.matmul(visual.float(), guide.float().transpose(1, 2))  # (B, N, G)
    norms = torch.linalg.vector_norm(visual, dim=-1, dtype=torch.float32).clamp_min(_EPS).unsqueeze(-1)
    sim = dots / norms / torch.linalg.vector_norm(guide, dim=-1, dtype=torch.float32).clamp_min(_EPS).unsqueeze(1)
    if validate:
        _check_result(sim, ("visual", visual), ("guide", guide))
    if guide_mask is not None:
        sim = sim.masked_fill(~guide_mask.unsqueeze(1), float("-inf"))
    return sim.amax(dim=-1)


def merge_weights(sources: Tensor, targets: Tensor) -> Tensor:
    """(B, Nt, Ns) float32 ``softmax(rms(T) @ rms(S).T / sqrt(d), dim=-1)``.

    Computed in float32 as ``diag(1/rms_T) (T @ S.T) diag(1/rms_S)``: the same product with
    the RMS scales applied to the small Nt x Ns result instead of to every token.
    """
    d = sources.shape[-1]
    dots = torch.matmul(targets.float(), sources.float().transpose(1, 2))
    sim = dots * (_inv_rms(targets) / math.sqrt(d)).unsqueeze(-1) * _inv_rms(sources).unsqueeze(1)
    return sim.softmax(dim=-1)


def soft_bipartite_merge(
    sources: Tensor, targets: Tensor, target_mask: Tensor | None = None, validate: bool = True
) -> Tensor:
    """Merged sources (B, Ns, D): ``(S + W.T @ T) / (1 + W.T @ 1)``, in the input dtype.

    ``validate=False`` skips the finiteness check of the weights (a device read) for a
    caller that checks its result downstream.

    Each target spreads a unit weight over the sources (softmax over sources); each source
    becomes the weighted mean of itself and the weight it received. ``target_mask`` (B, Nt)
    drops padded targets (weight 0). With no targets the sources come back unchanged.
    """
    _check_pair("sources", sources, "targets", targets)
    _check_mask("target_mask", target_mask, tuple(targets.shape[:2]))
    if sources.shape[1] == 0:
        raise ValueError("sources must hold at least one token (Ns >= 1), got Ns = 0")
    if targets.shape[1] == 0:
        if validate:
            check_finite("sources", sources)
        return sources.clone()
    src32, tgt32 = sources.float(), targets.float()  # one conversion each (no-ops for float32)
    weights = merge_weights(src32, tgt32)  # (B, Nt, Ns)
    if validate:
        _check_result(weights, ("sources", sources), ("targets", targets))
    if target_mask is not None:
        weights = weights * target_mask.unsqueeze(-1).to(weights.dtype)
    absorbed = torch.matmul(weights.transpose(1, 2), tgt32)  # (B, Ns, D)
    mass = weights.sum(dim=1)  # (B, Ns)
    merged = (src32 + absorbed) / (1.0 + mass).unsqueeze(-1)
    return merged.to(sources.dtype)
