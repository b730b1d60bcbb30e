"""One call to apply a method to a model, and the registry of methods by name.

``team_vla.compress(model, "fastv", keep=196)`` attaches any registered method with its
options; ``team_vla.compress(model, "libero_goal")`` and a :class:`TeamConfig` keep meaning
TEAM (``team_vla.compress(model, "team", preset="libero_goal", tau=2)`` too). A new method
is one file in ``team_vla/methods/`` that calls :func:`register_method`.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Protocol, Union

from team_vla.compress.base import Compressor
from team_vla.compress.towers import KEEP, TowerSpec, compress_towers, load_builtin_methods

#: a registered name, a preset name, an options object, a ready compressor, or None
MethodSpec = Union[str, Compressor, None, Any]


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
    #: ``preset(name, **overrides) -> options``: the method's named presets (TEAM: the paper's
    #: per-suite values), taken as ``preset=`` among its options; None: it has none
    preset: Callable[..., Any] | None = None
    #: the names ``preset`` takes (a preset name alone also names the method: "libero_goal")
    preset_names: tuple[str, ...] = ()
    #: where the method's stage 2 cuts, for pricing a run from its two stored counts:
    #: (the option naming the layer, offset: the first layer that sees the cut is layer + offset)
    cut_layer: tuple[str, int] | None = None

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


def register_method(
    name: str, options: type | None, build: Callable[[Any], Compressor], summary: str, *,
    preset: Callable[..., Any] | None = None, preset_names: tuple[str, ...] = (), cut_layer: tuple[str, int] | None = None,
) -> None:
    """Make ``name`` available to :func:`compress`, the CLI and ``team_vla.methods.available()``
    (``preset``, ``preset_names``, ``cut_layer``: see :class:`MethodEntry`)."""
    if name in _REGISTRY and _REGISTRY[name].build is not build:
        raise ValueError(f"a method named {name!r} is already registered")
    if bool(preset) != bool(preset_names):
        raise ValueError(f"method {name!r}: preset and preset_names come together")
    _REGISTRY[name] = MethodEntry(name, options, build, summary, preset, tuple(preset_names), cut_layer)


def registry() -> dict[str, MethodEntry]:
    """All registered methods (importing ``team_vla.methods`` registers the built-in ones)."""
    load_builtin_methods()
    return dict(_REGISTRY)


def preset_owner(name: str) -> MethodEntry | None:
    """The registered method one of whose presets is called ``name`` (None: no such preset)."""
    for entry in registry().values():
        if name in entry.preset_names:
            return entry
    return None


def _entry(name: str) -> MethodEntry:
    methods = registry()
    if name not in methods:
        presets = ", ".join(p for e in methods.values() for p in e.preset_names)
        raise ValueError(
            f"unknown method {name!r}; registered methods: {', '.join(methods)}; "
            f"or a preset name (preset must be one of {presets})"
        )
    return methods[name]


def make_options(name: str, **options: Any) -> Any:
    """The validated options object of method ``name`` (``None`` for option-less methods).

    A method with presets (TEAM) also takes ``preset=`` (a suite name): its values, then the
    other options on top.
    """
    entry = _entry(name)
    if entry.options is None:
        if options:
            raise ValueError(f"method {name!r} takes no options, got {sorted(options)}")
        return None
    preset = options.pop("preset", None) if entry.preset is not None else None
    known = {f.name for f in dataclasses.fields(entry.options)}
    unknown = sorted(set(options) - known)
    if unknown:
        extra = ["preset"] if entry.preset is not None else []
        raise ValueError(
            f"unknown option(s) {unknown} for method {name!r}; valid options: {', '.join(sorted(known) + extra)}"
        )
    options = {k: tuple(v) if isinstance(v, list) else v for k, v in options.items()}
    if preset is not None:
        assert entry.preset is not None
        return entry.preset(preset, **options)
    return entry.options(**options)


def _entry_for_options(options: Any) -> MethodEntry | None:
    for entry in registry().values():
        if entry.options is not None and type(options) is entry.options:
            return entry
    return None


def make_compressor(method: MethodSpec, **options: Any) -> Compressor:
    """A compressor from a method name (+ options), a method's preset name, a registered
    options object (TeamConfig, FastVOptions, ...), a ready compressor, or None (identity)."""
    if method is None:
        if options:
            raise ValueError(f"options {sorted(options)} need a method name")
        return Compressor()
    if isinstance(method, Compressor):
        if options:
            raise ValueError("options cannot be combined with a ready Compressor")
        return method
    if isinstance(method, str):
        owner = preset_owner(method) if method not in registry() else None
        if owner is not None and owner.preset is not None:
            return owner.build(owner.preset(method, **options))
        entry = _entry(method)
        return entry.build(make_options(method, **options))
    entry = _entry_for_options(method)
    if entry is not None:
        return entry.build(method.replace(**options) if options else method)
    raise ValueError(
        "method must be a method name, a preset name, an options object (TeamConfig, FastVOptions, ...), "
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


def compress(model: Compressible, method: MethodSpec, *, towers: TowerSpec = KEEP, **options: Any) -> Compressible:
    """Attach a compression method to ``model`` (in place) and return the model.

    ``towers``: the tower stage (docs/towers.md), e.g. ``("tome", {"r": 16})``: a method
    merging tokens inside the vision towers, which composes with any language-side method;
    ``None``: the stock towers; left out: the tower stage stays as it is (so a helper that
    swaps the language-side method, e.g. a tracer, keeps the towers the caller set).

    ``method`` is a registered name (``"fastv"``, ``"tome"``, ``"team"``, ...; see
    ``team_vla.methods.available()``) with its options as keywords, a TEAM preset name
    (``"libero_spatial"``, ...), a :class:`TeamConfig` or another method's options object,
    any :class:`Compressor`, or ``None`` to detach. The method is checked against the model
    (e.g. layer indices below the backbone's depth) before it is attached.
    """
    if isinstance(method, str):  # a model with its own values of a method's preset (pi0: TEAM merges at 9 of 18)
        owner = registry().get(method) or preset_owner(method)
        hook = getattr(model, f"{owner.name}_preset", None) if owner is not None and owner.preset else None
        preset = None if hook is None else method if method in owner.preset_names else options.pop("preset", None)
        if preset is not None:
            method, options = hook(preset).replace(**options), {}
    compressor = make_compressor(method, **options)
    compressor.check_model(backbone_depth(model))
    if towers is not KEEP:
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
