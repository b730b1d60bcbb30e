"""The compression methods, one module each, all on the shared compressor interface.

Importing this package registers them; ``team_vla.compress(model, name, **options)``
attaches one. :func:`available` lists every method with its options and defaults.
"""

from __future__ import annotations

from typing import Any

from team_vla.compress.api import registry
# registration order = listing order
from team_vla.methods import team, random, uniform, fastv, sparsevlm, efficientvla, tome, vla_cache, specprune  # noqa: F401, I001
from team_vla.methods import tower_tome, tower_tomesd  # noqa: F401  (the tower stage's methods)
from team_vla.methods.efficientvla import EfficientVLACompressor, EfficientVLAOptions
from team_vla.methods.fastv import FastVCompressor, FastVOptions
from team_vla.methods.random import RandomCompressor, RandomOptions
from team_vla.methods.sparsevlm import SparseVLMCompressor, SparseVLMOptions
from team_vla.methods.specprune import SpecPruneCompressor, SpecPruneOptions
from team_vla.methods.tome import ToMeCompressor, ToMeOptions
from team_vla.methods.uniform import UniformCompressor, UniformOptions
from team_vla.methods.vla_cache import VLACacheCompressor, VLACacheOptions

__all__ = [
    "available",
    "EfficientVLACompressor",
    "EfficientVLAOptions",
    "FastVCompressor",
    "FastVOptions",
    "RandomCompressor",
    "RandomOptions",
    "SparseVLMCompressor",
    "SparseVLMOptions",
    "SpecPruneCompressor",
    "SpecPruneOptions",
    "ToMeCompressor",
    "ToMeOptions",
    "UniformCompressor",
    "UniformOptions",
    "VLACacheCompressor",
    "VLACacheOptions",
]


def available() -> dict[str, dict[str, Any]]:
    """``{name: {"summary": ..., "options": {option: default}}}`` for every registered method."""
    out: dict[str, dict[str, Any]] = {}
    for name, entry in registry().items():
        options = entry.defaults()
        if entry.preset is not None:
            options = {"preset": None, **options}
        out[name] = {"summary": entry.summary, "options": options}
    return out
