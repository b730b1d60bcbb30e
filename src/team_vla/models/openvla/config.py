"""Configuration of the original OpenVLA: OpenVLA-OFT's, read the same way, with one view.

The released ``config.json`` has the same Prismatic fields as OFT's (towers, image sizes,
``text_config`` as a transformers 4.40.1 diff), so parsing is OFT's own
(:meth:`OFTConfig.from_checkpoint_dict`). What differs: one camera view, 7 action *tokens*
decoded one per action dim (``action_dim``), ``n_action_bins`` bins, and the
de-tokenisation vocabulary ``text.vocab_size - pad_to_multiple_of`` (32064 - 64 = 32000).
OFT's proprio, chunk and head fields are unused here (``chunk`` is 1: one action per query).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from team_vla.models.prismatic.config import OFTConfig, _need_int

__all__ = ["OpenVLAConfig"]


@dataclass(frozen=True)
class OpenVLAConfig(OFTConfig):
    """Everything needed to build :class:`team_vla.OpenVLA` (no checkpoint weights)."""

    num_images: int = 1
    chunk: int = 1
    n_action_bins: int = 256
    pad_to_multiple_of: int = 64

    def __post_init__(self) -> None:
        super().__post_init__()
        _need_int("n_action_bins", self.n_action_bins, 2)
        _need_int("pad_to_multiple_of", self.pad_to_multiple_of, 0)
        if self.num_images != 1:
            raise ValueError(f"num_images must be 1 for the original OpenVLA (agent view only), got {self.num_images}")
        if self.token_vocab_size < self.n_action_bins:
            raise ValueError(
                f"text_config.vocab_size - pad_to_multiple_of = {self.token_vocab_size} must be >= "
                f"n_action_bins ({self.n_action_bins})"
            )

    @property
    def token_vocab_size(self) -> int:
        """The tokenizer's vocabulary (the action tokens are its last ``n_action_bins`` ids)."""
        return self.text.vocab_size - self.pad_to_multiple_of

    @classmethod
    def from_checkpoint_dict(cls, d: Mapping[str, Any], num_images: int | None = None) -> "OpenVLAConfig":
        base = super().from_checkpoint_dict(d, num_images=num_images)
        return base.with_(  # type: ignore[return-value]
            n_action_bins=d.get("n_action_bins", 256), pad_to_multiple_of=d.get("pad_to_multiple_of", 64)
        )

    def to_checkpoint_dict(self) -> dict[str, Any]:
        out = super().to_checkpoint_dict()
        out["n_action_bins"] = self.n_action_bins
        out["pad_to_multiple_of"] = self.pad_to_multiple_of
        return out

    def describe(self) -> str:
        return super().describe().replace("OFTConfig", "OpenVLAConfig").replace(
            f"chunk={self.chunk}x{self.action_dim}", f"{self.action_dim} action tokens"
        )
