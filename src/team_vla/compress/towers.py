"""The tower stage: token merging inside the vision towers, on one interface for every family.

The language-side loop (:func:`team_vla.compress.loop.run_layers`) serves the backbones;
:func:`run_tower` is its counterpart for a ViT tower's blocks. A family hands over its
tower's blocks as :class:`TowerBlocks` (the stock block, and the same block cut into its
pre-norms, attention branch and MLP branch); a :class:`TowerMethod` acts through the hooks
below and knows no model. Each call starts from ``begin`` and ends at ``end``, which returns
the tokens **on the tower's full grid** again (every merged group's feature copied back to
each of its source tokens), so whatever reads the tower (projector, the fused DINOv2+SigLIP
concatenation, pixel shuffle, the language-side method) sees today's shapes.

Hook order per block ``i`` (the loop skips all of them and runs the stock block where
``acts_at(i, state)`` is False, so a method that does nothing is today's tower bit for bit):

``before_block`` -> ``merge_branch("attn", norm1(x))`` -> attention with ``key_bias`` ->
``unmerge_branch("attn", out)`` + residual -> ``after_attention(keys)`` ->
``merge_branch("mlp", norm2(x))`` -> MLP -> ``unmerge_branch("mlp", out)`` + residual.

ToMe (``tome/patch/timm.py`` L34-56) merges in ``after_attention``, from the keys' head mean,
and biases later keys by ``log(size)``; ToMeSD (``tomesd/patch.py`` L58-66) merges a branch's
input and unmerges its output. Tower methods register with :func:`register_tower_method`
and attach with :func:`compress_towers` (or ``team_vla.compress(model, method, towers=...)``).
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from typing import Any, Callable, Literal, Mapping, Protocol, Union

import torch
from torch import Tensor

__all__ = [
    "TowerState",
    "TowerBlocks",
    "TowerMethod",
    "TowerStats",
    "run_tower",
    "register_tower_method",
    "tower_registry",
    "make_tower_method",
    "compress_towers",
    "TowerSpec",
    "KEEP",
    "towers_tag",
    "towers_of",
]

Branch = Literal["attn", "mlp"]


@dataclass
class TowerState:
    """A tower's tokens between blocks.

    hidden: (B, N, D) current tokens (prefix tokens first).
    sizes: (B, N) float32 original tokens each current token stands for (None: all 1).
    source: (B, N0) long, the current slot of every original token (None: the identity).
    prefix: prefix tokens at the front (CLS, registers), never merged.
    grid: (h, w) of the N0 - prefix patch tokens.
    label: which tower (for stats), e.g. ``"featurizer"``.
    num_blocks: blocks the tower runs.
    scratch: a method's per-block working values (e.g. ToMeSD's matching of this block),
        cleared after each block.
    carry: a method's per-call values (e.g. ToMeSD's random generator).
    """

    hidden: Tensor
    prefix: int
    grid: tuple[int, int]
    label: str
    num_blocks: int = 0
    sizes: Tensor | None = None
    source: Tensor | None = None
    scratch: dict[str, Any] = field(default_factory=dict)
    carry: dict[str, Any] = field(default_factory=dict)

    @property
    def num_original(self) -> int:
        return self.prefix + self.grid[0] * self.grid[1]

    def unmerged(self) -> Tensor:
        """(B, N0, D): every original token carries its current group's feature."""
        if self.source is None:
            return self.hidden
        index = self.source[..., None].expand(-1, -1, self.hidden.shape[-1])
        return torch.gather(self.hidden, 1, index)


class TowerBlocks(Protocol):
    """A family's tower blocks, stock and cut into branches (eval mode: no drop-path)."""

    @property
    def num_blocks(self) -> int: ...

    def block(self, i: int, x: Tensor) -> Tensor:
        """The stock block ``i`` (exactly what the tower runs with no method)."""
        ...

    def norm1(self, i: int, x: Tensor) -> Tensor: ...

    def attention(self, i: int, h: Tensor, key_bias: Tensor | None) -> tuple[Tensor, Tensor]:
        """Block ``i``'s attention branch on normed ``h`` (B, N, D) (layer scale included):
        (branch output, the keys' head mean (B, N, head_dim)). ``key_bias`` (B, N) is added
        to every query's logit of each key (None: no bias, the stock kernel)."""
        ...

    def norm2(self, i: int, x: Tensor) -> Tensor: ...

    def mlp(self, i: int, h: Tensor) -> Tensor:
        """Block ``i``'s MLP branch on normed ``h`` (layer scale included)."""
        ...


@dataclass
class TowerStats:
    """Token counts per block of the last call, per tower label: ``attn`` and ``mlp`` lengths."""

    lengths: dict[str, dict[str, list[int]]] = field(default_factory=dict)

    def start(self, label: str) -> None:
        self.lengths[label] = {"attn": [], "mlp": []}

    def record(self, label: str, attn: int, mlp: int) -> None:
        entry = self.lengths.setdefault(label, {"attn": [], "mlp": []})
        entry["attn"].append(attn)
        entry["mlp"].append(mlp)

    def as_dict(self) -> dict[str, dict[str, list[int]]]:
        return {k: {kk: list(vv) for kk, vv in v.items()} for k, v in self.lengths.items()}


class TowerMethod:
    """The identity tower method; subclasses override the hooks they need.

    A method is stateless across calls except for ``stats`` and what ``begin`` resets, so
    the same object serves every tower of a model (each call gets its own :class:`TowerState`).
    """

    name = "none"
    options: Any = None

    def __init__(self) -> None:
        self.stats = TowerStats()
        self.groups: dict[str, Tensor] = {}  # label -> (B, N0) source map of the last call (viz)

    def reset(self) -> None:
        self.stats = TowerStats()
        self.groups = {}

    def check_tower(self, num_blocks: int, num_tokens: int, prefix: int, grid: tuple[int, int]) -> None:
        """Raise a ValueError if this method cannot run on such a tower."""

    def lengths(self, num_blocks: int, prefix: int, grid: tuple[int, int]) -> list[tuple[int, int]]:
        """Per block, the (attention, MLP) token counts of one image: what the FLOPs models
        count. Fixed by the options and the tower's shape (no data dependence)."""
        n = prefix + grid[0] * grid[1]
        return [(n, n)] * num_blocks

    def matching_flops(self, num_blocks: int, prefix: int, grid: tuple[int, int], head_dim: int, width: int) -> float:
        """The method's own matmuls on one image (its similarity products), for the FLOPs models."""
        return 0.0

    def begin(self, state: TowerState) -> TowerState:
        return state

    def acts_at(self, i: int, state: TowerState) -> bool:
        return False

    def before_block(self, i: int, state: TowerState) -> TowerState:
        return state

    def merge_branch(self, i: int, branch: Branch, h: Tensor, state: TowerState) -> Tensor:
        return h

    def key_bias(self, i: int, state: TowerState) -> Tensor | None:
        return None

    def unmerge_branch(self, i: int, branch: Branch, out: Tensor, state: TowerState) -> Tensor:
        return out

    def after_attention(self, i: int, state: TowerState, keys: Tensor) -> TowerState:
        return state

    def end(self, state: TowerState) -> Tensor:
        """(B, N0, D) tokens on the original grid."""
        if state.source is not None:
            self.groups[state.label] = state.source
        return state.unmerged()


def run_tower(
    x: Tensor, method: TowerMethod, blocks: TowerBlocks, prefix: int, grid: tuple[int, int], label: str
) -> Tensor:
    """Run ``blocks`` on (B, N0, D) embedded tokens under ``method``; (B, N0, D) out."""
    n0 = prefix + grid[0] * grid[1]
    if x.dim() != 3 or x.shape[1] != n0:
        raise ValueError(f"tower {label!r}: tokens must be (B, {n0}, D) ({prefix} prefix + {grid[0]}x{grid[1]}), "
                         f"got {tuple(x.shape)}")
    method.stats.start(label)
    state = method.begin(TowerState(x, prefix, grid, label, blocks.num_blocks))
    for i in range(blocks.num_blocks):
        n_attn = state.hidden.shape[1]
        if not method.acts_at(i, state):
            state.hidden = blocks.block(i, state.hidden)
            method.stats.record(label, n_attn, n_attn)
            continue
        state = method.before_block(i, state)
        h = method.merge_branch(i, "attn", blocks.norm1(i, state.hidden), state)
        n_attn = h.shape[1]
        out, keys = blocks.attention(i, h, method.key_bias(i, state))
        state.hidden = state.hidden + method.unmerge_branch(i, "attn", out, state)
        state = method.after_attention(i, state, keys)
        h = method.merge_branch(i, "mlp", blocks.norm2(i, state.hidden), state)
        method.stats.record(label, n_attn, h.shape[1])
        state.hidden = state.hidden + method.unmerge_branch(i, "mlp", blocks.mlp(i, h), state)
        state.scratch.clear()
    return method.end(state)


# ---------------------------------------------------------------------------- registry

@dataclass(frozen=True)
class TowerEntry:
    name: str
    options: type
    build: Callable[[Any], TowerMethod]
    summary: str


_TOWER_REGISTRY: dict[str, TowerEntry] = {}
_LOADED = False

#: ``compress(..., towers=KEEP)`` (the default): leave the tower stage as it is
KEEP: Any = type("Keep", (), {"__repr__": lambda self: "KEEP"})()

#: what ``towers=`` takes: a name, ``(name, {options})``, an options object, a method, or None
TowerSpec = Union[str, "tuple[str, Mapping[str, Any]]", TowerMethod, None, Any]


def register_tower_method(name: str, options: type, build: Callable[[Any], TowerMethod], summary: str) -> None:
    """Make ``name`` available to ``towers=`` and ``--towers``."""
    if name in _TOWER_REGISTRY and _TOWER_REGISTRY[name].build is not build:
        raise ValueError(f"a tower method named {name!r} is already registered")
    _TOWER_REGISTRY[name] = TowerEntry(name, options, build, summary)


def load_builtin_methods() -> None:
    """Import ``team_vla.methods`` once: it registers the built-in methods of both stages
    (the language side's and the towers'), whichever registry is asked first."""
    global _LOADED
    if not _LOADED:
        importlib.import_module("team_vla.methods")
        _LOADED = True


def tower_registry() -> dict[str, TowerEntry]:
    """All registered tower methods (importing ``team_vla.methods`` registers the built-in ones)."""
    load_builtin_methods()
    return dict(_TOWER_REGISTRY)


def make_tower_method(spec: TowerSpec) -> TowerMethod | None:
    """A tower method from a name, ``(name, {options})``, an options object or a method; None -> None."""
    if spec is None or isinstance(spec, TowerMethod):
        return spec
    methods = tower_registry()
    if isinstance(spec, str):
        spec = (spec, {})
    if isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[0], str) and isinstance(spec[1], Mapping):
        name, options = spec
        if name not in methods:
            raise ValueError(f"towers: unknown tower method {name!r}; registered: {', '.join(methods)}")
        entry = methods[name]
        known = {f.name for f in dataclasses.fields(entry.options)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"towers: unknown option(s) {unknown} for tower method {name!r}; "
                             f"valid options: {', '.join(sorted(known))}")
        return entry.build(entry.options(**dict(options)))
    for entry in methods.values():
        if type(spec) is entry.options:
            return entry.build(spec)
    raise ValueError("towers must be None, a tower method name, (name, {options}), a tower options object "
                     f"or a TowerMethod; got {spec!r}")


def towers_tag(towers: Any) -> str:
    """A model id's tag for a tower spec ``(name, {options})`` (other towers, other run):
    ``[towers=tome:{"r": 16}]``; "" for None. :func:`towers_of` reads it back."""
    if towers is None:
        return ""
    import json

    name, options = towers
    return f"[towers={name}:{json.dumps(dict(options), sort_keys=True, default=list)}]"


def towers_of(model_id: str) -> tuple[str, dict[str, Any]] | None:
    """The tower spec a model id's ``[towers=...]`` tag names (lists as they were stored:
    ToMe's ``(r, inflection)`` comes back as a 2-tuple); None without one."""
    import json

    start = model_id.find("[towers=")
    if start < 0:
        return None
    name, _, rest = model_id[start + len("[towers="):].partition(":")
    options, _ = json.JSONDecoder().raw_decode(rest)
    return name, {k: tuple(v) if isinstance(v, list) else v for k, v in options.items()}


def compress_towers(model: Any, spec: TowerSpec) -> Any:
    """Attach a tower method to ``model`` in place (None detaches); the model is returned.

    The model exposes its towers through a ``tower_method`` attribute and checks the method
    against each tower's shape in ``check_tower_method`` (both families do)."""
    method = make_tower_method(spec)
    if not hasattr(model, "tower_method"):
        if method is None:
            return model
        raise ValueError(f"{type(model).__name__} does not support tower methods (no `tower_method` attribute)")
    if method is not None:
        model.check_tower_method(method)
        method.reset()
    model.tower_method = method
    return model


class TowerHost:
    """Mixin for a model with vision towers: ``model.tower_method`` reads and sets the tower
    stage of the module :meth:`tower_module` returns (it holds ``tower_method`` and defines
    ``check_tower_method(method)`` and ``tower_lengths()``)."""

    def tower_module(self) -> Any:
        raise NotImplementedError

    @property
    def tower_method(self) -> TowerMethod | None:
        return self.tower_module().tower_method

    @tower_method.setter
    def tower_method(self, method: TowerMethod | None) -> None:
        if method is not None and not isinstance(method, TowerMethod):
            raise ValueError(f"tower_method must be a TowerMethod or None, got {type(method).__name__}")
        self.tower_module().tower_method = method

    def check_tower_method(self, method: TowerMethod) -> None:
        self.tower_module().check_tower_method(method)

    def tower_lengths(self) -> dict[str, list[tuple[int, int]]]:
        """Per tower, per block, one image's (attention, MLP) token counts."""
        return self.tower_module().tower_lengths()
