"""TEAM's configuration: one validated dataclass, with the paper's per-suite presets."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

AnchorTokens = Literal["instruction", "prompt"]
AnchorScope = Literal["per_view", "joint"]
MergeMode = Literal["merge", "prune"]

#: team-spec "Presets": (u, M, k, tau, merge_layer). tau = 1 per the paper's ablation; the
#: paper's implementation details say tau = 2, available as ``replace(cfg, tau=2)``.
_PRESETS: dict[str, dict[str, Any]] = {
    "libero_spatial": dict(context_ratio=0.10, merge_budget=50, kernel_size=3, tau=1, merge_layer=16),
    "libero_object": dict(context_ratio=0.35, merge_budget=130, kernel_size=3, tau=1, merge_layer=16),
    "libero_goal": dict(context_ratio=0.25, merge_budget=80, kernel_size=3, tau=1, merge_layer=16),
    "libero_10": dict(context_ratio=0.25, merge_budget=80, kernel_size=3, tau=1, merge_layer=16),
}


@dataclass(frozen=True)
class TeamConfig:
    """Settings of TEAM (Token Expand-And-Merge); validated on construction.

    Attributes:
        context_ratio: u in [0, 1], share of all visual tokens kept as evenly spaced context;
            1.0 keeps every visual token in stage 1.
        merge_budget: M >= 1, visual tokens left after the stage-2 merge (over all views);
            None disables stage 2.
        kernel_size: odd k >= 1 of the density window.
        tau: density threshold >= 0 (dense if F > tau, sparse if 0 < F < tau).
        merge_layer: 0-based decoder layer whose input is merged (checked against the model).
        anchor_tokens: text tokens that vote for anchors and guide the merge: the task
            ``"instruction"`` only, or the whole ``"prompt"`` (template words included).
        anchor_scope: anchor argmax ``"per_view"`` or ``"joint"`` over all views.
        use_anchors: False gives the context-only ablation (no similarity sampling).
        use_expansion: False keeps the raw anchors (no density expansion).
        merge_mode: ``"merge"`` (soft bipartite merge) or ``"prune"`` (drop the targets),
            the paper's merging-vs-pruning ablation.
        merge_guides: the stage-2 guides besides the text tokens: ``"actions"`` (the paper's
            OFT action placeholders; a layout without them, pi0's, uses the text alone) or
            ``"readout"`` (the positions whose hidden states produce the actions: OFT's 56
            read-out positions, the original OpenVLA's last prompt token, the query of its
            first action token; the autoregressive model has no action tokens at prefill).
        seed: seed of the compressor's generator (sparse expansion).
    """

    context_ratio: float = 0.25
    merge_budget: int | None = 80
    kernel_size: int = 3
    tau: float = 1
    merge_layer: int = 16
    anchor_tokens: AnchorTokens = "instruction"
    anchor_scope: AnchorScope = "per_view"
    use_anchors: bool = True
    use_expansion: bool = True
    merge_mode: MergeMode = "merge"
    merge_guides: str = "actions"
    seed: int = 0

    def __post_init__(self) -> None:
        u = self.context_ratio
        if isinstance(u, bool) or not isinstance(u, (int, float)) or not (0.0 <= u <= 1.0):
            raise ValueError(f"context_ratio must be a number in [0, 1], got {u!r}")
        m = self.merge_budget
        if m is not None and (isinstance(m, bool) or not isinstance(m, int) or m < 1):
            raise ValueError(f"merge_budget must be an integer >= 1 or None (no merge), got {m!r}")
        k = self.kernel_size
        if isinstance(k, bool) or not isinstance(k, int) or k < 1 or k % 2 == 0:
            raise ValueError(f"kernel_size must be an odd integer >= 1 (1, 3, 5, ...), got {k!r}")
        t = self.tau
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t < 0:
            raise ValueError(f"tau must be a finite number >= 0, got {t!r}")
        layer = self.merge_layer
        if isinstance(layer, bool) or not isinstance(layer, int) or layer < 0:
            raise ValueError(f"merge_layer must be an integer >= 0 (below the model's depth), got {layer!r}")
        if self.anchor_tokens not in ("instruction", "prompt"):
            raise ValueError(f"anchor_tokens must be 'instruction' or 'prompt', got {self.anchor_tokens!r}")
        if self.anchor_scope not in ("per_view", "joint"):
            raise ValueError(f"anchor_scope must be 'per_view' or 'joint', got {self.anchor_scope!r}")
        if self.merge_mode not in ("merge", "prune"):
            raise ValueError(f"merge_mode must be 'merge' or 'prune', got {self.merge_mode!r}")
        if self.merge_guides not in ("actions", "readout"):
            raise ValueError(f"merge_guides must be 'actions' or 'readout', got {self.merge_guides!r}")
        for name in ("use_anchors", "use_expansion"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        s = self.seed
        if isinstance(s, bool) or not isinstance(s, int) or not (0 <= s < 2**63):
            raise ValueError(f"seed must be an integer in [0, 2**63), got {s!r}")

    # ------------------------------------------------------------------ presets
    @staticmethod
    def preset_names() -> tuple[str, ...]:
        return tuple(_PRESETS)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "TeamConfig":
        """The paper's setting for a LIBERO suite (``libero_spatial``, ``libero_object``,
        ``libero_goal``, ``libero_10``), with optional field overrides."""
        if name not in _PRESETS:
            raise ValueError(f"preset must be one of {', '.join(_PRESETS)}; got {name!r}")
        return cls(**{**_PRESETS[name], **overrides})

    @classmethod
    def keep_all(cls) -> "TeamConfig":
        """A config that keeps every token and merges none (equals the plain model)."""
        return cls(context_ratio=1.0, merge_budget=None)

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TeamConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown TeamConfig field(s) {unknown}; known fields: {sorted(known)}")
        return cls(**data)

    def replace(self, **changes: Any) -> "TeamConfig":
        return replace(self, **changes)
