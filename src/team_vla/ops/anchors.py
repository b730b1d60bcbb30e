"""Stage-1 anchors: for every text token, the patch it is most similar to (team-spec 1-3)."""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from team_vla.ops._checks import check_bool, check_finite, check_float, check_tensor, grid_side

AnchorScope = Literal["per_view", "joint"]
_EPS = 1e-12  # as F.normalize: a zero vector gets cosine 0, not NaN


def _check_similarities(sim: Tensor, image_emb: Tensor, text_emb: Tensor) -> None:
    """NaN/inf in either input reaches every cosine it touches; checking the small
    similarity tensor is far cheaper than scanning the (B, V, P, D) embeddings."""
    if not bool(torch.isfinite(sim).all()):
        check_finite("image_emb", image_emb)
        check_finite("text_emb", text_emb)
        raise ValueError("cosine similarities are not finite; image_emb/text_emb hold extreme values")


def find_anchors(
    image_emb: Tensor,
    text_emb: Tensor,
    text_mask: Tensor | None = None,
    scope: AnchorScope = "per_view",
    validate: bool = True,
) -> Tensor:
    """Boolean anchor mask (B, V, P): the cosine argmax patch of each valid text token.

    With ``scope="per_view"`` each text token marks one patch in every view; with
    ``"joint"`` the argmax runs over all views' patches together. Ties go to the lowest
    index (``torch.argmax``). Cosines are computed in float32 whatever the input dtype.

    Args:
        image_emb: (B, V, P, D) patch embeddings in the text space (P a square number).
        text_emb: (B, L, D) text-token embeddings.
        text_mask: (B, L) bool, True for tokens that vote; None means all.
        scope: "per_view" or "joint".
        validate: check on the device that every sample has a text token and the cosines
            are finite (two device reads); False for a caller that knows the first from its
            host counts and checks the second downstream (the model forward: its actions).
    """
    check_tensor("image_emb", image_emb, 4, "(B, V, P, D)")
    check_tensor("text_emb", text_emb, 3, "(B, L, D)")
    check_float("image_emb", image_emb)
    check_float("text_emb", text_emb)
    b, v, p, d = image_emb.shape
    if b < 1 or v < 1:
        raise ValueError(f"image_emb needs B >= 1 and V >= 1, got shape {tuple(image_emb.shape)}")
    grid_side("image_emb.shape[2] (P, patches per view)", p)
    if text_emb.shape[0] != b:
        raise ValueError(f"text_emb batch size {text_emb.shape[0]} != image_emb batch size {b}")
    if text_emb.shape[2] != d:
        raise ValueError(f"text_emb embedding size D={text_emb.shape[2]} != image_emb D={d}; they must match")
    length = text_emb.shape[1]
    if text_mask is None:
        text_mask = torch.ones(b, length, dtype=torch.bool, device=text_emb.device)
    else:
        check_tensor("text_mask", text_mask, 2, "(B, L)")
        check_bool("text_mask", text_mask)
        if tuple(text_mask.shape) != (b, length):
            raise ValueError(f"text_mask has shape {tuple(text_mask.shape)}, expected {(b, length)}")
    if length == 0 or (validate and not bool(text_mask.any(dim=1).all())):
        raise ValueError("text_emb is empty for at least one sample: every sample needs >= 1 valid text token (L >= 1)")
    if scope not in ("per_view", "joint"):
        raise ValueError(f"scope must be 'per_view' or 'joint', got {scope!r}")

    # Cosines in float32, with one pass over the large image tensor: raw dot products,
    # then divide by the norms (cheaper than normalising every patch vector first).
    img = image_emb.float()
    txt = text_emb.float()
    img_norm = torch.linalg.vector_norm(img, dim=-1).clamp_min(_EPS)  # (B, V, P)
    txt_norm = torch.linalg.vector_norm(txt, dim=-1).clamp_min(_EPS)  # (B, L)
    votes = text_mask.to(torch.float32)
    if scope == "per_view":
        dots = torch.matmul(txt.unsqueeze(1), img.transpose(-1, -2))  # (B, V, L, P)
        sim = dots / img_norm.unsqueeze(2) / txt_norm[:, None, :, None]
        if validate:
            _check_similarities(sim, image_emb, text_emb)
        best = sim.argmax(dim=-1)  # (B, V, L)
        hits = torch.zeros(b, v, p, device=img.device).scatter_add_(2, best, votes.unsqueeze(1).expand(b, v, length))
        return hits > 0
    dots = torch.matmul(txt, img.reshape(b, v * p, d).transpose(-1, -2))  # (B, L, V*P)
    sim = dots / img_norm.reshape(b, 1, v * p) / txt_norm.unsqueeze(-1)
    if validate:
        _check_similarities(sim, image_emb, text_emb)
    best = sim.argmax(dim=-1)  # (B, L)
    hits = torch.zeros(b, v * p, device=img.device).scatter_add_(1, best, votes)
    return (hits > 0).reshape(b, v, p)
