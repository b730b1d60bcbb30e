"""The policy a rollout queries: a thin, timed adapter around ``OpenVLAOFT.predict_action``.

A rollout only needs ``reset()`` at an episode start and ``query(inputs, instruction)``
returning an action chunk with its wall time and kept-token counts, so any model (or a
test double) that offers that can be evaluated. ``team_vla.families.build_policy(spec)``
makes the real one of any family (its entry names the adapter here or in
:mod:`team_vla.eval.pi0_policy`), with a compression method attached.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Protocol

import numpy as np

from team_vla.eval.protocol import PolicyInput, check_chunk

log = logging.getLogger(__name__)

#: (tokens entering each backbone layer, keys each layer's queries attended to, tokens each
#: layer's MLP ran on); zeros for a layer the method skipped
LayerLengths = tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]

#: the backbone depth the paper's presets were tuned for (Llama-2-7B)
PRESET_DEPTH = 32


@dataclass(frozen=True)
class QueryResult:
    """One policy query: the raw action chunk and what it cost."""

    actions: np.ndarray  # (K, 7) un-normalised, gripper in [0, 1] (before the transform)
    latency_ms: float  # wall time of the whole query (pre-processing + forward + un-norm)
    kept_stage1: float | None = None  # visual tokens entering layer 0 (all views)
    kept_stage2: float | None = None  # visual tokens after the mid-backbone merge
    timings_ms: dict[str, float] = field(default_factory=dict)
    #: (tokens entering each backbone layer, keys each layer attended to), this query's row;
    #: what ``team-vla report`` prices any method's FLOPs from (see :func:`layer_lengths`)
    layer_lengths: LayerLengths | None = None
    visual_in: float | None = None  # visual tokens the model produced (all views), before any method


class Policy(Protocol):
    """What :func:`team_vla.eval.rollout.run_episode` needs from a policy."""

    def reset(self) -> None: ...

    def query(self, inputs: PolicyInput, instruction: str) -> QueryResult: ...


@dataclass(frozen=True)
class PolicyInfo:
    """How a policy identifies itself in the results (and in the run key)."""

    model_id: str  # e.g. "random:tiny:seed=0" or "<folder name>@<fingerprint>"
    method: str  # a registered method name ("team", "none", "fastv", ...)
    preset: str | None  # TEAM preset the config came from (a label; the config is the truth)
    config: dict[str, Any]  # the method's full options (``dataclasses.asdict``), {} for none
    device: str
    dtype: str
    compile: str | None = None  # the ``--compile`` mode (None: eager); the model id carries it too

    @property
    def config_json(self) -> str:
        return json.dumps(self.config, sort_keys=True)


def kept_tokens(stats: Any, row: int = 0) -> tuple[float | None, float | None]:
    """(after stage 1, after stage 2) visual tokens of sample ``row`` from a ``CompressionStats``.

    A method that leaves a stage untouched reports nothing for it: stage 1 then falls back
    to the model's visual input count and stage 2 to stage 1.
    """
    if stats is None:
        return None, None
    after1 = getattr(stats, "visual_after_stage1", None) or []
    visual_in = getattr(stats, "visual_in", None) or []
    after2 = getattr(stats, "visual_after_stage2", None) or []
    s1: float | None = None
    if len(after1) > row:
        s1 = float(sum(after1[row]))
    elif len(visual_in) > row:
        s1 = float(visual_in[row])
    s2 = float(after2[row]) if len(after2) > row else s1
    return s1, s2


def visual_tokens_in(stats: Any, row: int = 0) -> float | None:
    """Visual tokens the model produced for sample ``row`` (all views), before any method."""
    visual_in = getattr(stats, "visual_in", None) or []
    return float(visual_in[row]) if len(visual_in) > row else None


def layer_lengths(stats: Any, row: int = 0) -> LayerLengths | None:
    """Sample ``row``'s per-layer sequence, key and MLP lengths from a ``CompressionStats``
    (None when the forward recorded none, e.g. a model whose loop does not trace them; keys
    and MLP default to the sequence lengths where a loop recorded no series of its own)."""
    seq = getattr(stats, "seq_len_per_layer", None) or []
    if not seq or any(len(layer) <= row for layer in seq):
        return None
    lengths = tuple(int(layer[row]) for layer in seq)

    def series(name: str) -> tuple[int, ...]:
        values = getattr(stats, name, None) or []
        if len(values) == len(seq) and all(len(v) > row for v in values):
            return tuple(int(v[row]) for v in values)
        return lengths

    return lengths, series("kv_len_per_layer"), series("mlp_len_per_layer")


class OFTPolicy:
    """An ``OpenVLAOFT``-like model behind the :class:`Policy` interface."""

    def __init__(self, model: Any, unnorm_key: str, info: PolicyInfo) -> None:
        self.model = model
        self.unnorm_key = unnorm_key
        self.info = info
        #: the compiled model's warm-up (``compile_and_warm_up``'s report), None when eager
        self.warmup: dict[str, Any] | None = None

    def reset(self) -> None:
        compressor = getattr(self.model, "compressor", None)
        if compressor is not None:
            compressor.reset()

    @property
    def needs_step_frames(self) -> bool:
        """Whether the method wants the frames of the env steps between queries."""
        return bool(getattr(getattr(self.model, "compressor", None), "needs_step_frames", False))

    def observe_frame(self, inputs: PolicyInput) -> None:
        """An executed env step without a query: its frames to the method (``needs_step_frames``)."""
        self.model.observe_step(inputs.images)

    def observe_chunk(self, actions: np.ndarray) -> int | None:
        """The actions the rollout is about to execute, to methods that follow the robot's motion
        (SpecPrune-VLA's velocity switch); returns how many to execute before re-querying (its
        re-plan), None for all."""
        observe = getattr(getattr(self.model, "compressor", None), "observe_actions", None)
        return observe(actions) if observe is not None else None

    def predict(self, inputs: PolicyInput, instruction: str) -> np.ndarray:
        """The model's un-normalised (K, 7) actions for one observation."""
        return self.model.predict_action(
            images=inputs.images, instruction=instruction, proprio=inputs.proprio, unnorm_key=self.unnorm_key
        )

    def query(self, inputs: PolicyInput, instruction: str) -> QueryResult:
        t0 = time.perf_counter()
        actions = self.predict(inputs, instruction)
        # predict_action returns numpy, so the device has finished by now (no sync needed)
        latency = (time.perf_counter() - t0) * 1e3
        stats = getattr(self.model, "last_stats", None)
        s1, s2 = kept_tokens(stats)
        timings = dict(getattr(stats, "timings_ms", {}) or {})
        chunk = check_chunk(actions)
        return QueryResult(chunk, latency, s1, s2, timings, layer_lengths(stats), visual_tokens_in(stats))


class OpenVLAPolicy(OFTPolicy):
    """The original OpenVLA under the official ``run_libero_eval.py`` protocol: the agent view
    only (no wrist image, no proprio), one action per query, executed at once; the gripper
    post-processing (2x - 1, sign, negation), the wait steps and the step caps are OFT's."""

    def observe_frame(self, inputs: PolicyInput) -> None:
        self.model.observe_step([inputs.agent_frame])  # the agent view is all the model sees

    def predict(self, inputs: PolicyInput, instruction: str) -> np.ndarray:
        action = self.model.predict_action(inputs.agent_frame, instruction, unnorm_key=self.unnorm_key)
        return np.asarray(action, dtype=np.float64).reshape(1, -1)


# ---------------------------------------------------------------------- construction
def checkpoint_fingerprint(folder: Path) -> str:
    """``<folder name>@<12 hex>``: hashes config/statistics bytes and every file's name + size.

    Cheap (no weight bytes read) and stable when the folder is moved, so a resumed run on
    another machine finds its results; a different checkpoint gets a different id.
    """
    h = hashlib.sha256()
    for name in ("config.json", "dataset_statistics.json"):
        p = folder / name
        if p.is_file():
            h.update(name.encode() + b"\0" + p.read_bytes() + b"\0")
    for p in sorted(folder.iterdir()):
        if p.is_file():
            h.update(f"{p.name}:{p.stat().st_size}\n".encode())
    return f"{folder.resolve().name}@{h.hexdigest()[:12]}"


def fit_to_depth(config: Any, depth: int) -> Any:
    """A method's options moved to the same relative depth on a backbone of ``depth`` layers.

    The TEAM presets merge before layer 16 of 32; a 2-layer random test model merges before
    layer 1. Other methods' options fit themselves (``MethodOptions.fit_to_depth``).
    Options whose layers fit are returned unchanged.
    """
    if hasattr(config, "fit_to_depth"):
        return config.fit_to_depth(depth)
    layer = getattr(config, "merge_layer", None)
    if layer is None or depth == PRESET_DEPTH or layer < depth:
        return config
    scaled = min(depth - 1, max(0, round(layer * depth / PRESET_DEPTH)))
    return dataclasses.replace(config, merge_layer=scaled)


def fit_changes(before: Any, after: Any) -> dict[str, tuple[Any, Any]]:
    """``{option: (value before, value after)}`` for every option a depth fit changed."""
    if before is after or not dataclasses.is_dataclass(before):
        return {}
    return {
        f.name: (getattr(before, f.name), getattr(after, f.name))
        for f in dataclasses.fields(before)
        if getattr(before, f.name) != getattr(after, f.name)
    }


def fit_explicitly(config: Any, depth: int, given: Iterable[str] = ()) -> tuple[Any, dict[str, tuple[Any, Any]]]:
    """Fit ``config`` to a backbone of ``depth`` layers and say what changed.

    An option the user set (``given``) is never moved: if it does not fit, that is a
    ``ValueError`` naming the option and the depth (``--option skip_layers=32`` on a
    2-layer model used to run silently without layer skipping). Published defaults that do
    not fit a shallow test model move to the same relative depth; the changes are returned
    (and logged by ``team_vla.families.build_policy``) so a run never differs from what was asked unseen.
    """
    fitted = fit_to_depth(config, depth)
    changes = fit_changes(config, fitted)
    moved = sorted(set(changes) & set(given))
    if moved:
        name = moved[0]
        raise ValueError(
            f"option {name}={changes[name][0]!r} does not fit a backbone of {depth} layers "
            f"(layers 0..{depth - 1}); fitting would change it to {changes[name][1]!r}"
        )
    return fitted, changes


def method_options(suite: str, method: str, preset: str | None, options: Mapping[str, Any] | None) -> Any:
    """A registered method's checked options for a suite (every family's policy).

    TEAM's ``preset`` defaults to the suite's own; the suite, method and options are
    checked before any model loads (each a ValueError naming what is allowed).
    """
    from team_vla.compress.api import make_options, registry
    from team_vla.eval.protocol import get_suite

    get_suite(suite)  # a ValueError naming the suites
    if method not in registry():
        raise ValueError(f"method must be one of {', '.join(registry())}, got {method!r}")
    if preset is not None and method != "team":
        raise ValueError("--preset only applies to --method team")
    return make_options(method, **dict(options or {}), **({"preset": preset or suite} if method == "team" else {}))
