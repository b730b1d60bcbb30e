"""One call to apply a method to a model, and the registry of methods by name.

``team_vla.compress(model, "fastv", keep=196)`` attaches any registered method with its
options; ``team_vla.compress(model, "libero_goal")`` and a :class:`TeamConfig` keep meaning
TEAM (``team_vla.compress(model, "team", preset="libero_goal", tau=2)`` too). A new method
is one file in ``team_vla/methods/`` that calls :func:`register_method`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Protocol, Union

from team_vla.compress.base import Compressor
from team_vla.compress.team import TeamCompressor
from team_vla.compress.towers import TowerSpec, compress_towers
from team_vla.config import TeamConfig

MethodSpec = Union[TeamConfig, str, Compressor, None, Any]


class Compressible(Protocol):
    """A model whose backbone loop calls ``self.compressor`` (see compress/base.py)."""

    compressor: Compressor

    @property
    def num_backbone_layers(self) -> int: ...


@dataclass(frozen=True)
class MethodEntry:
    """A registered method: its options dataclass and how to build its compressor."""

    name: str
    options: type | None  # a frozen dataclass; None for a method without options
    build: Callable[[Any], Compressor]
    summary: str

    def defaults(self) -> dict[str, Any]:
        if self.options is None:
            return {}
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self.options):
            if f.default is not dataclasses.MISSING:
                out[f.name] = f.default
            elif f.default_factory is not dataclasses.MISSING:
                out[f.name] = f.default_factory()
        return out


_REGISTRY: dict[str, MethodEntry] = {}
_LOADED = False


def register_method(name: str, options: type | None, build: Callable[[Any], Compressor], summary: str) -> None:
    """Make ``name`` available to :func:`compress`, the CLI and ``team_vla.methods.available()``."""
    if name in _REGISTRY and _REGISTRY[name].build is not build:
        raise ValueError(f"a method named {name!r} is already registered")
    _REGISTRY[name] = MethodEntry(name, options, build, summary)


def registry() -> dict[str, MethodEntry]:
    """All registered methods (importing ``team_vla.methods`` registers the built-in ones)."""
    global _LOADED
    if not _LOADED:
        importlib.import_module("team_vla.methods")
        _LOADED = True
    return dict(_REGISTRY)


def _entry(name: str) -> MethodEntry:
    methods = registry()
    if name not in methods:
        presets = ", ".join(TeamConfig.preset_names())
        raise ValueError(
            f"unknown method {name!r}; registered methods: {', '.join(methods)}; "
            f"or a TEAM preset name (preset must be one of {presets})"
        )
    return methods[name]


def make_options(name: str, **options: Any) -> Any:
    """The validated options object of method ``name`` (``None`` for option-less methods).

    TEAM also takes ``preset=`` (a suite name): its values, then the other options on top.
    """
    entry = _entry(name)
    if entry.options is None:
        if options:
            raise ValueError(f"method {name!r} takes no options, got {sorted(options)}")
        return None
    preset = options.pop("preset", None) if entry.options is TeamConfig else None
    known = {f.name for f in dataclasses.fields(entry.options)}
    unknown = sorted(set(options) - known)
    if unknown:
        extra = ["preset"] if entry.options is TeamConfig else []
        raise ValueError(
            f"unknown option(s) {unknown} for method {name!r}; valid options: {', '.join(sorted(known) + extra)}"
        )
    options = {k: tuple(v) if isinstance(v, list) else v for k, v in options.items()}
    if preset is not None:
        return TeamConfig.preset(preset, **options)
    return entry.options(**options)


def _entry_for_options(options: Any) -> MethodEntry | None:
    for entry in registry().values():
        if entry.options is not None and type(options) is entry.options:
            return entry
    return None


def make_compressor(method: MethodSpec, **options: Any) -> Compressor:
    """A compressor from a method name (+ options), a TEAM preset name, a TeamConfig or other
    registered options object, a ready compressor, or None (identity)."""
    if method is None:
        if options:
            raise ValueError(f"options {sorted(options)} need a method name")
        return Compressor()
    if isinstance(method, Compressor):
        if options:
            raise ValueError("options cannot be combined with a ready Compressor")
        return method
    if isinstance(method, TeamConfig):
        return TeamCompressor(method.replace(**options) if options else method)
    if isinstance(method, str):
        if method in TeamConfig.preset_names() and method not in registry():
            return TeamCompressor(TeamConfig.preset(method, **options))
        entry = _entry(method)
        return entry.build(make_options(method, **options))
    entry = _entry_for_options(method)
    if entry is not None:
        return entry.build(method.replace(**options) if options else method)
    raise ValueError(
        "method must be a method name, a TEAM preset name, an options object (TeamConfig, FastVOptions, ...), "
        f"a Compressor or None; got {type(method).__name__}"
    )


def backbone_depth(model: object) -> int:
    """Decoder layers of a compressible model (``num_backbone_layers``), or a ValueError."""
    depth = getattr(model, "num_backbone_layers", None)
    if not isinstance(depth, int):
        raise ValueError(
            f"{type(model).__name__} does not support compression: it needs a `compressor` attribute "
            "and an integer `num_backbone_layers`"
        )
    return depth


def compress(model: Compressible, method: MethodSpec, *, towers: TowerSpec = None, **options: Any) -> Compressible:
    """Attach a compression method to ``model`` (in place) and return the model.

    ``towers``: the tower stage (docs/towers.md), e.g. ``("tome", {"r": 16})``: a method
    merging tokens inside the vision towers, which composes with any language-side method.
    ``None`` (the default) is the stock towers: one call sets both stages, so a call
    without ``towers`` never inherits an earlier call's (``team_vla.compress_towers`` sets
    the tower stage alone).

    ``method`` is a registered name (``"fastv"``, ``"tome"``, ``"team"``, ...; see
    ``team_vla.methods.available()``) with its options as keywords, a TEAM preset name
    (``"libero_spatial"``, ...), a :class:`TeamConfig` or another method's options object,
    any :class:`Compressor`, or ``None`` to detach. The method is checked against the model
    (e.g. layer indices below the backbone's depth) before it is attached.
    """
    if hasattr(model, "team_preset") and isinstance(method, str):  # a model with its own merge layer (pi0: 9 of 18)
        preset = method if method in TeamConfig.preset_names() else options.pop("preset", None) if method == "team" else None
        if preset is not None:
            method, options = model.team_preset(preset).replace(**options), {}
    compressor = make_compressor(method, **options)
    compressor.check_model(backbone_depth(model))
    compress_towers(model, towers)  # checked against the towers before anything is attached
    compressor.reset()
    model.compressor = compressor
    return model


@contextlib.contextmanager
def compressed(model: Compressible, method: MethodSpec, **options: Any) -> Iterator[Compressible]:
    """Context manager form of :func:`compress`; restores the previous method (and tower
    method) on exit."""
    previous = getattr(model, "compressor", None)
    previous_towers = getattr(model, "tower_method", None)
    compress(model, method, **options)
    try:
        yield model
    finally:
        model.compressor = previous if previous is not None else Compressor()
        if hasattr(model, "tower_method"):
            model.tower_method = previous_towers
