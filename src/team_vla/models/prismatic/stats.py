"""Dataset statistics: proprio normalisation and action un-normalisation (``bounds_q99``).

Both run in float64 numpy, as the official evaluation does: a dim is mapped where its
``mask`` entry is True or where there is no mask; masked-off dims (the gripper action) pass
through unchanged.
"""

from __future__ import annotations

import copy
from typing import Any, Mapping

import numpy as np

__all__ = [
    "LIBERO_KEYS",
    "synthetic_libero_stats",
    "resolve_unnorm_key",
    "suite_unnorm_key",
    "normalize_proprio",
    "unnormalize_actions",
]

LIBERO_KEYS: tuple[str, ...] = (
    "libero_spatial_no_noops",
    "libero_object_no_noops",
    "libero_goal_no_noops",
    "libero_10_no_noops",
)

# Synthetic bounds (the golden norm_stats values), used by random models.
_SYNTHETIC_ENTRY: dict[str, Any] = {
    "action": {
        "q01": [-0.778558, -0.681148, -0.880997, -0.81734, -0.608202, -0.965063, -1.0],
        "q99": [0.71021, 0.951082, 0.681524, 0.760033, 0.62965, 0.983283, 1.0],
        "min": [-0.878558, -0.781148, -0.980997, -0.91734, -0.708202, -1.065063, -1.1],
        "max": [0.81021, 1.051082, 0.781524, 0.860033, 0.72965, 1.083283, 1.1],
        "mean": [-0.034174, 0.134967, -0.099737, -0.028653, 0.010724, 0.00911, 0.0],
        "std": [0.372192, 0.408057, 0.39063, 0.394343, 0.309463, 0.487086, 0.5],
        "mask": [True, True, True, True, True, True, False],
    },
    "proprio": {
        "q01": [-1.769934, -1.175625, -1.08777, -1.048166, -1.417618, -1.888144, -1.042802, -1.295465],
        "q99": [0.992928, 0.737923, 0.777529, 0.775698, 0.421992, 0.646479, 0.279368, 0.588166],
        "min": [-1.869934, -1.275625, -1.18777, -1.148166, -1.517618, -1.988144, -1.142802, -1.395465],
        "max": [1.092928, 0.837923, 0.877529, 0.875698, 0.521992, 0.746479, 0.379368, 0.688166],
        "mean": [-0.388503, -0.218851, -0.15512, -0.136234, -0.497813, -0.620833, -0.381717, -0.35365],
        "std": [0.690716, 0.478387, 0.466325, 0.455966, 0.459902, 0.633656, 0.330543, 0.470908],
    },
}


def synthetic_libero_stats() -> dict[str, Any]:
    """Statistics under the four LIBERO keys (same synthetic bounds for each)."""
    return {k: copy.deepcopy(_SYNTHETIC_ENTRY) for k in LIBERO_KEYS}


def resolve_unnorm_key(stats: Mapping[str, Any], key: str | None) -> str:
    """``key`` if present; ``None`` picks the only key; otherwise a ``ValueError`` listing keys."""
    keys = sorted(stats)
    if key is None:
        if len(keys) == 1:
            return keys[0]
        raise ValueError(f"unnorm_key is required: the statistics hold several keys {keys}")
    if key not in stats:
        raise ValueError(f"unnorm_key {key!r} is not in the dataset statistics; available keys: {keys}")
    return key


def suite_unnorm_key(stats: Mapping[str, Any], suite: str) -> str:
    """The statistics key of a LIBERO suite, resolved as the official eval does.

    The plain suite name when the checkpoint has it (e.g. ``libero_spatial``), else
    ``<suite>_no_noops`` (how the released LIBERO checkpoints name them); neither is a
    ``ValueError`` listing the keys the checkpoint has.
    """
    for key in (suite, f"{suite}_no_noops"):
        if key in stats:
            return key
    raise ValueError(
        f"the dataset statistics have no key for suite {suite!r} (looked for {suite!r} and {suite + '_no_noops'!r}); "
        f"available keys: {sorted(stats)}: pass unnorm_key"
    )


def _bounds(block: Mapping[str, Any], dim: int, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q01 = np.asarray(block["q01"], dtype=np.float64)
    q99 = np.asarray(block["q99"], dtype=np.float64)
    mask = np.asarray(block.get("mask", [True] * dim), dtype=bool)
    if q01.shape != (dim,) or q99.shape != (dim,) or mask.shape != (dim,):
        raise ValueError(f"{what} statistics must have {dim} q01/q99/mask values, got {q01.shape}/{q99.shape}/{mask.shape}")
    return q01, q99, mask


def normalize_proprio(raw: np.ndarray, block: Mapping[str, Any]) -> np.ndarray:
    """``clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)`` on masked dims, float64."""
    x = np.asarray(raw, dtype=np.float64)
    q01, q99, mask = _bounds(block, x.shape[-1], "proprio")
    y = np.clip(2.0 * (x - q01) / (q99 - q01 + 1e-8) - 1.0, -1.0, 1.0)
    return np.where(mask, y, x)


def unnormalize_actions(normalized: np.ndarray, block: Mapping[str, Any], eps: float = 1e-8) -> np.ndarray:
    """``0.5 (a + 1) (q99 - q01 + eps) + q01`` on masked dims, float64; others unchanged.

    ``eps``: OpenVLA-OFT adds 1e-8; the original OpenVLA adds nothing (``eps=0``, exact:
    adding 0.0 changes no bit)."""
    a = np.asarray(normalized, dtype=np.float64)
    q01, q99, mask = _bounds(block, a.shape[-1], "action")
    return np.where(mask, 0.5 * (a + 1.0) * (q99 - q01 + eps) + q01, a)
