"""``PolicySpec``: everything that decides which policy a surface runs, in one frozen value.

Every subcommand parses its flags into one (``cli/``), and ``eval``, ``serve``, the Ray
workers, ``bench``, ``viz`` and ``ablate`` take it: the model (family and source), the
method with its options, and how it runs (dtype, device, compile, buckets). It is plain
data (picklable: a Ray worker gets it as it is); :func:`team_vla.families.build_policy`
turns it into a policy.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from team_vla.families.registry import Family, family_of_random_model, lookup

#: the family a checkpoint folder is read as when none is named
DEFAULT_FAMILY = "oft"


@dataclass(frozen=True)
class PolicySpec:
    """Which policy to build. Exactly one of ``checkpoint`` (a folder) and ``random_model``
    (a registered ``--random-model`` name) is the source.

    Attributes:
        family: a registered family (``team_vla.families.available()``); None: the random
            model's own family, else ``"oft"`` for a checkpoint.
        suite: the LIBERO suite: TEAM's default preset and the default action statistics.
        method, preset, options: a registered method (``team_vla.methods.available()``), TEAM's
            preset (None: the suite's own) and the method's options.
        towers: the tower stage (docs/towers.md), ``(name, {options})``; None: the stock towers.
        dtype: None: the family's default (bfloat16 for a checkpoint, float32 for random weights).
        device, compile, buckets: where it runs; the ``--compile`` mode (None: eager) and the
            compiled graphs' widths (None: the model's default ladder).
        unnorm_key: the action statistics (None: the suite's, as the official eval resolves it).
        model_seed, layers: a random model's seed and backbone depth (None: its own).
        tokenizer, conventions: a tokenizer file for a folder without one, and checkpoint
            conventions the folder does not state (pi0's ``--pi0-option``).
    """

    checkpoint: str | Path | None = None
    random_model: str | None = None
    family: str | None = None
    suite: str = "libero_spatial"
    method: str = "team"
    preset: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    dtype: str | None = None
    device: str = "cpu"
    compile: str | None = None
    buckets: tuple[int, ...] | None = None
    unnorm_key: str | None = None
    model_seed: int = 0
    layers: int | None = None
    tokenizer: str | Path | None = None
    conventions: Mapping[str, Any] = field(default_factory=dict)
    towers: tuple[str, Mapping[str, Any]] | None = None

    def __post_init__(self) -> None:
        if (self.checkpoint is None) == (self.random_model is None):
            raise ValueError("give exactly one of checkpoint (a folder) and random_model (a --random-model name)")
        if self.random_model is not None:
            owner = family_of_random_model(self.random_model)  # ValueError listing every name
            if self.family is not None and lookup(self.family).name != owner.name:
                raise ValueError(f"random model {self.random_model!r} is a {owner.name!r} model, not {self.family!r}: "
                                 f"expected one of {', '.join(lookup(self.family).random_models)}")
            object.__setattr__(self, "family", owner.name)
        elif self.family is None:
            object.__setattr__(self, "family", DEFAULT_FAMILY)
        entry = lookup(str(self.family))
        object.__setattr__(self, "options", dict(self.options or {}))
        object.__setattr__(self, "conventions", dict(self.conventions or {}))
        if self.buckets is not None:
            object.__setattr__(self, "buckets", tuple(self.buckets))
        if self.dtype is not None and self.dtype not in entry.dtypes:
            raise ValueError(f"dtype for {entry.name} must be one of {', '.join(entry.dtypes)}, got {self.dtype!r}")
        if self.layers is not None:
            if isinstance(self.layers, bool) or not isinstance(self.layers, int) or self.layers < 1:
                raise ValueError(f"random_layers must be an integer >= 1, got {self.layers!r}")
            if self.random_model is None:
                raise ValueError("layers (another backbone depth) applies to a random model only")
        for name in ("layers", "tokenizer", "conventions", "unnorm_key"):
            if getattr(self, name) not in (None, {}) and name not in entry.takes:
                raise ValueError(f"{name} does not apply to the {entry.name} family")
        if self.towers is not None:
            from team_vla.compress.towers import make_tower_method

            make_tower_method(self.towers)  # a ValueError naming the tower method or option
            object.__setattr__(self, "towers", (self.towers[0], dict(self.towers[1])))
        if not isinstance(self.model_seed, int) or isinstance(self.model_seed, bool):
            raise ValueError(f"model_seed must be an integer, got {self.model_seed!r}")

    @property
    def entry(self) -> Family:
        """The registered family this spec builds."""
        return lookup(str(self.family))

    @property
    def resolved_dtype(self) -> str:
        """The dtype it runs in: the one asked for, else the family's default for its source."""
        entry = self.entry
        return self.dtype or (entry.checkpoint_dtype if self.checkpoint is not None else entry.random_dtype)

    @property
    def source(self) -> str:
        """The checkpoint folder or the random model's name, as the user gave it."""
        return str(self.checkpoint) if self.checkpoint is not None else str(self.random_model)

    def replace(self, **changes: Any) -> "PolicySpec":
        """A copy with ``changes`` (checked again); another source clears the other one."""
        if "checkpoint" in changes and changes["checkpoint"] is not None:
            changes.setdefault("random_model", None)
        if "random_model" in changes and changes["random_model"] is not None:
            changes.setdefault("checkpoint", None)
            changes.setdefault("family", None)  # the new random model's own family
        return dataclasses.replace(self, **changes)
