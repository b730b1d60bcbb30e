"""Action tokens -> normalised actions, as the official ``predict_action`` de-tokenises them.

``bins = linspace(-1, 1, n_bins)``; the ``n_bins - 1`` bin centres are their midpoints.
Token ``id`` maps to ``bin = clip(vocab - id - 1, 0, n_bins - 2)`` (vocab = 32000): ids
31745..31999 are bins 254..0, 31744 also gives 254 (255, clipped), every text id below it
gives 254 (+0.996) and every padding id >= 32000 gives 0 (-0.996). numpy float64 throughout,
as the official code.
"""

from __future__ import annotations

import numpy as np

__all__ = ["bin_centers", "token_bins", "detokenize"]


def bin_centers(n_bins: int) -> np.ndarray:
    """(n_bins - 1,) float64 midpoints of ``linspace(-1, 1, n_bins)``."""
    bins = np.linspace(-1.0, 1.0, n_bins)
    return (bins[:-1] + bins[1:]) / 2.0


def token_bins(ids: np.ndarray, vocab_size: int, n_bins: int) -> np.ndarray:
    """Bin index of each token id (int64, same shape)."""
    ids = np.asarray(ids, dtype=np.int64)
    return np.clip(vocab_size - ids - 1, 0, n_bins - 2)


def detokenize(ids: np.ndarray, vocab_size: int, n_bins: int) -> tuple[np.ndarray, np.ndarray]:
    """(bins, normalised actions in [-1, 1]) of generated action-token ids."""
    bins = token_bins(ids, vocab_size, n_bins)
    return bins, bin_centers(n_bins)[bins]
