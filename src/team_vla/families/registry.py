"""The family registry: one :class:`Family` entry per model family, looked up by name.

A family entry says, for every surface (``eval``, ``serve``, ``bench``, ``viz``, ``ablate``),
what is particular to that family: how a checkpoint folder loads, which random-weight
models it builds (the ``--random-model`` names, the same on every subcommand), how its
policy wraps the model (pre-processing, protocol, post-processing), its default TEAM
preset, its FLOPs model, its camera views and its wire payload. Everything else is shared.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

#: what an entry's ``forward_flops`` gets: (tokens entering each backbone layer, keys each
#: layer attended to, tokens each layer's MLP ran on), one query's row
Lengths = tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]


@dataclass(frozen=True)
class Family:
    """What a surface needs to know of one model family (see the package docstring:
    "Adding a family"). Hooks are plain functions; the entry holds no state.

    Attributes:
        name: the ``--model`` name (``"oft"``, ``"openvla"``, ``"pi0"``, ``"pi05"``).
        title: how people call it (tables, banners).
        models: the family's own folder (``team_vla.models.<family>``), for the docs.
        random_models: ``--random-model`` names it builds; the first is its tiny model.
        views: the camera views its model reads, in the model's order (``viz`` draws each).
        wire: the ``serve`` payload its server speaks (a key of ``team_vla.serve.payloads``).
        load: ``(folder, spec, torch dtype) -> model``: a checkpoint folder, ready to query
            (a missing tokenizer or statistics file raises ``FileNotFoundError`` here).
        random: ``(spec, torch dtype) -> model``: ``spec.random_model`` with random weights
            (seed ``spec.model_seed``; ``spec.layers`` another backbone depth where allowed).
        model_tag: ``(model) -> str`` appended to the model id (the run key): what tells this
            family's runs from another's built on the same folder name ("" for none).
        make_policy: ``(model, unnorm key or None, PolicyInfo) -> Policy``: its protocol.
        team_preset: ``(model, preset, options) -> options``: TEAM's preset on this model
            (where the paper's 32-layer, two-view numbers go on another layout).
        unnorm_key: ``(model, suite) -> str | None``: the action statistics a suite uses by
            default (None: the family has one set; it then does not take ``"unnorm_key"``).
        forward_flops: ``(model, lengths, views) -> float``: FLOPs of one query at the model's
            own shape, priced from its traced per-layer lengths (the method's own matmuls aside).
        dtypes: the dtypes it runs in; ``checkpoint_dtype`` / ``random_dtype`` the defaults.
        takes: the optional :class:`~team_vla.families.PolicySpec` fields it understands
            (``"layers"``, ``"tokenizer"``, ``"conventions"``, ``"unnorm_key"``); another one set
            is refused.
        studies: the ``team-vla ablate`` studies that apply to it (None: every study).
    """

    name: str
    title: str
    models: str
    random_models: tuple[str, ...]
    views: tuple[str, ...]
    wire: str
    load: Callable[[Path, Any, Any], Any]
    random: Callable[[Any, Any], Any]
    model_tag: Callable[[Any], str]
    make_policy: Callable[[Any, str | None, Any], Any]
    team_preset: Callable[[Any, str, Mapping[str, Any]], Any]
    unnorm_key: Callable[[Any, str], str | None]
    forward_flops: Callable[[Any, Lengths, int], float]
    prompt_room: Callable[[Any], int]
    view_pixels: Callable[[Any, Any], list[Any]]
    one_query: Callable[[Any, Any, str, Any, str | None], Callable[[], Any]]
    dtypes: tuple[str, ...] = ("bfloat16", "float32", "float16")
    checkpoint_dtype: str = "bfloat16"
    random_dtype: str = "float32"
    takes: frozenset[str] = field(default_factory=frozenset)
    studies: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if not self.random_models:
            raise ValueError(f"family {self.name!r}: give at least one random model (its tiny one)")
        for name in (self.checkpoint_dtype, self.random_dtype):
            if name not in self.dtypes:
                raise ValueError(f"family {self.name!r}: default dtype {name!r} is not one of {self.dtypes}")

    @property
    def tiny(self) -> str:
        """The family's tiny random model (the cheapest one every surface runs)."""
        return self.random_models[0]


_FAMILIES: dict[str, Family] = {}


def register(family: Family) -> Family:
    """Make ``family`` available to every surface; its random-model names must be new."""
    if family.name in _FAMILIES and _FAMILIES[family.name] != family:
        raise ValueError(f"family {family.name!r} is registered already")
    taken = {m: f.name for f in _FAMILIES.values() if f.name != family.name for m in f.random_models}
    clash = sorted(set(family.random_models) & set(taken))
    if clash:
        raise ValueError(f"family {family.name!r}: random model {clash[0]!r} belongs to {taken[clash[0]]!r}")
    _FAMILIES[family.name] = family
    return family


def registered() -> dict[str, Family]:
    """Every registered family by name, in registration order."""
    return dict(_FAMILIES)


def names() -> tuple[str, ...]:
    return tuple(_FAMILIES)


def lookup(name: str) -> Family:
    """The family ``name``, or a ValueError naming the registered ones."""
    try:
        return _FAMILIES[name]
    except KeyError:
        raise ValueError(f"model family must be one of {', '.join(_FAMILIES)}, got {name!r}") from None


def random_model_names() -> tuple[str, ...]:
    """Every family's ``--random-model`` names, in registration order."""
    return tuple(m for f in _FAMILIES.values() for m in f.random_models)


def family_of_random_model(name: str) -> Family:
    """The family that builds random model ``name``, or a ValueError listing every name."""
    for family in _FAMILIES.values():
        if name in family.random_models:
            return family
    raise ValueError(f"random model must be one of {', '.join(random_model_names())}, got {name!r}")
