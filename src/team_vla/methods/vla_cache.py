"""VLA-Cache (Xu et al. 2025): reuse the keys/values of visual tokens whose pixels did not change.

From the authors' OpenVLA-OFT code (``siyuhsu/vla-cache``, see
``shared/reference/peers-temporal.md`` section 1), per query t >= 2 of an episode:

1. *Static patches* per view: 14 x 14 x 3 pixel patches of the processed 224 x 224 frame (raw
   0-255 values, float32) against the previous query's frame; cosine >= 0.996, most similar
   first, at most 150 per view.
2. *Task relevance* from the previous query: its layer-15 attention, head mean in float32,
   rows = the 34 positions after the visual tokens (proprio + the first 33 prompt tokens;
   action slots too for a shorter prompt), keys = each view's patches, mean over rows; the
   top 100 per view are task-relevant.
3. Reusable set R = static minus relevant, as positions in ascending order (agent view, then
   wrist).
4. *Layer schedule* from the previous query's attention entropies (all layers: head-mean map,
   mean over rows of -sum p log(p + 1e-10)): r_l = 1 - (e_l - min e) / (max e - min e + 1e-10),
   then for l = 1..L-1, if r_l > r_{l-1}: r_l = r_{l-1} + 0.55 (r_l - r_{l-1}).
5. Before layers 2, 6, 9 and 11, k = max(1, floor(r_l |R|)); if k grows, the first k entries of
   R (lowest positions) stop being computed for this and all later layers (running maximum).
6. Every layer writes the computed tokens' keys/values into the cache at their positions and
   its queries attend to all S cached slots: a token not computed at a layer keeps the K/V of
   the last query that computed it there (maybe several queries old). Position ids never change.

The first query of an episode (after ``reset()``), and any query whose prompt or sequence
differs from the cached one, is computed in full and fills a fresh cache. Layers 0 and 1
always compute every token.

**Which reused keys/values are exact.** OFT's backbone is bidirectional (no causal mask:
``LlamaAttention`` runs SDPA with ``is_causal=False``; action and proprio tokens attend to
every patch and every patch to them). A token's layer-0 K/V depend only on its own input
embedding and position; at layer l >= 1 they depend on every token's layer-(l-1) state, so on
the whole input (other patches, proprio, prompt, and through the bidirectional ViT towers, on
the whole image). Hence:

* the very same input twice (frames, proprio, prompt): every reused K/V, at every layer, is
  exactly what a recompute gives (bit for bit when the cached entry came from a full
  forward, e.g. the episode's first query); this is what the reuse is an approximation of;
* the same frames but anything else changed (the robot state moves between queries): only
  layer-0 K/V of the visual tokens would be exact, and VLA-Cache never reuses layer 0; every
  reused K/V at layers >= 2 is stale. The method accepts that error by design.

Choices (peers-temporal.md 1(c), (f)):

* The previous *query's* frame is the reference (the authors' intent and their OpenVLA
  script); their OFT eval compares the current frame with itself (``compare_to="current"``
  reproduces that alias as a compat flag).
* The action read-out is the official OFT span (the repos read one slot later).
* The attention probabilities the next query needs come from a softmax computed beside SDPA
  (``probs_beside_sdpa``), so the output of a query with nothing reusable equals the plain
  model bit for bit; the repo runs eager attention in its baseline too, which hides this cost.
* Batch: one episode per compressor; a batch > 1 is refused (serve's ``RowwiseCompressor``
  gives each row its own compressor).

Host reads (tests/test_host_reads.py): 6 per query on the 8-layer test model. Static-patch detection and relevance ranking run on the input's device (issue 27: they mixed a device mask with a host relevance map, which raises on CUDA); the reusable positions come to the host once, and the reduced sequence is checked against the cache. It is never padded to buckets, because the cache is indexed by the unpadded sequence.

Compiled forward (``team_vla.compile``, docs/compile.md): these reads keep it from being one fullgraph forward. Every layer scores its attention and writes the cache, so the whole backbone runs eagerly. Only the towers, the projector and the head are compiled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from team_vla.compress.api import register_method
from team_vla.compress.base import SequenceState, Timer
from team_vla.compress.layout import Role
from team_vla.methods.options import MethodOptions, check_choice, check_float, check_int, check_layers, coerce_tuple, fit_layer
from team_vla.methods.temporal import (
    FrameDiffCompressor,
    check_single_sample,
    frames_of,
    patch_cosine,
    patch_positions,
    static_patches,
    tensor_bytes,
    top_per_view,
)


@dataclass(frozen=True)
class VLACacheOptions(MethodOptions):
    """Attributes (defaults: the authors' OFT code, one setting for all suites):
    threshold: pixel-patch cosine at or above which a patch is static.
    max_static: at most this many static patches per view (the most similar).
    relevance_layer: layer whose attention (previous query) ranks task relevance.
    relevance_rows: query rows of that map: this many positions right after the visual tokens.
    relevant: the top this-many patches per view by relevance are always recomputed.
    reuse_layers: layers before which the reused set may grow (the fork's ``pruning_loc``).
    smoothing: the schedule's damping of upward steps (0.55).
    compare_to: "previous" (the previous query's frame) or "current" (the OFT eval's alias).
    """

    threshold: float = 0.996
    max_static: int = 150
    relevance_layer: int = 15
    relevance_rows: int = 34
    relevant: int = 100
    reuse_layers: tuple[int, ...] = (2, 6, 9, 11)
    smoothing: float = 0.55
    compare_to: Literal["previous", "current"] = "previous"

    def __post_init__(self) -> None:
        object.__setattr__(self, "reuse_layers", coerce_tuple(self.reuse_layers))
        check_float("threshold", self.threshold, -1.0, 2.0)
        check_int("max_static", self.max_static, 0)
        check_int("relevance_layer", self.relevance_layer, 0)
        check_int("relevance_rows", self.relevance_rows, 1)
        check_int("relevant", self.relevant, 0)
        check_layers("reuse_layers", self.reuse_layers)
        check_float("smoothing", self.smoothing, 0.0, 1.0)
        check_choice("compare_to", self.compare_to, ("previous", "current"))

    def fit_to_depth(self, depth: int) -> "VLACacheOptions":
        if self.relevance_layer < depth and all(1 <= layer < depth for layer in self.reuse_layers):
            return self
        top = max(depth - 1, 0)
        layers = tuple(sorted({min(top, max(1, fit_layer(layer, depth, top))) for layer in self.reuse_layers}))
        return self.replace(relevance_layer=fit_layer(self.relevance_layer, depth, top), reuse_layers=layers)  # type: ignore[return-value]


# ----------------------------------------------------------------------------- pure steps
def attention_entropy(probs: Tensor) -> float:
    """Mean over query rows of the entropy of the head-mean map of (H, Q, K) probabilities."""
    m = probs.to(torch.float32).mean(dim=0)
    return float((-(m * torch.log(m + 1e-10)).sum(dim=-1)).mean())


def layer_reuse_ratios(entropies: list[float], smoothing: float = 0.55) -> list[float]:
    """The per-layer reuse ratio in [0, 1]: low attention entropy -> high ratio, upward steps
    damped by ``smoothing`` (so a layer's ratio never exceeds its unsmoothed value)."""
    e = torch.tensor(entropies, dtype=torch.float64)
    r = (1.0 - (e - e.min()) / (e.max() - e.min() + 1e-10)).tolist()
    for layer in range(1, len(r)):
        if r[layer] > r[layer - 1]:
            r[layer] = r[layer - 1] + smoothing * (r[layer] - r[layer - 1])
    return r


def removal_counts(ratios: list[float], reuse_layers: tuple[int, ...], reusable: int) -> dict[int, int]:
    """Tokens not computed from each reuse layer on: k = max(1, floor(r_l |R|)) where k grows
    (the running maximum), capped at |R|; nothing for an empty R."""
    out: dict[int, int] = {}
    removed = 0
    if reusable == 0:
        return out
    for layer in reuse_layers:
        k = min(reusable, max(1, math.floor(ratios[layer] * reusable)))
        if k > removed:
            removed = k
            out[layer] = k
    return out


def reusable_positions(static: Tensor, relevant: Tensor, positions: Tensor) -> Tensor:
    """Ascending sequence positions of the (V, P) patches static and not relevant."""
    return torch.sort(positions[static & ~relevant]).values


# ----------------------------------------------------------------------------- compressor
class VLACacheCompressor(FrameDiffCompressor):
    name = "vla_cache"
    options_type = VLACacheOptions
    options: VLACacheOptions
    #: its KV cache is indexed by the unpadded sequence's positions, and it tells a full forward
    #: from a reduced one by the key count: no bucket padding while it is attached
    pads_to_buckets = False

    def check_model(self, num_layers: int) -> None:
        o = self.options
        if not o.relevance_layer < num_layers:
            raise ValueError(f"relevance_layer must be in [0, {num_layers - 1}], got {o.relevance_layer}")
        bad = [layer for layer in o.reuse_layers if not 1 <= layer < num_layers]
        if bad:
            raise ValueError(f"reuse_layers must be in [1, {num_layers - 1}] (layer 0 is always computed), got {list(o.reuse_layers)}")
        self.attention_layers = frozenset(range(num_layers))  # the next query's entropies and relevance
        self.kv_layers = frozenset(range(num_layers))  # every layer feeds the cache
        self._depth = num_layers

    def reset(self) -> None:
        """Forget the episode: frames, cache, attention summaries (the next query runs in full)."""
        self._prev_frames: Tensor | None = None
        self._signature: tuple[Tensor, Tensor] | None = None
        self._cache: list[tuple[Tensor, Tensor] | None] = []
        self._entropies: list[float] = []
        self._relevance: Tensor | None = None
        self._next_entropies: dict[int, float] = {}
        self._next_relevance: Tensor | None = None
        self._removal: dict[int, int] = {}
        self._reusable: Tensor = torch.zeros(0, dtype=torch.long)
        self._removed = 0
        self._extended: set[int] = set()
        self._complete = False  # the last forward reached end(): its cache and maps are whole

    @property
    def holds_episode_state(self) -> bool:
        return self._prev_frames is not None

    # ------------------------------------------------------------------ per forward
    def begin(self, state: SequenceState) -> None:
        super().begin(state)
        frames = frames_of(state, self.name)
        check_single_sample(state, self.name)
        o = self.options
        layout = state.layout
        self._full_len = int(layout.lengths()[0])
        self._frames_now = frames.to(torch.uint8)
        self._next_entropies, self._next_relevance, self._extended = {}, None, set()
        self._removal, self._removed = {}, 0
        self._reusable = torch.zeros(0, dtype=torch.long)
        prompt = layout.mask(Role.TEMPLATE, Role.INSTRUCTION)[0]
        signature = (layout.roles[0].clone(), state.hidden[0, prompt].clone())  # same roles and prompt words
        fresh = not (self._complete and self._same_sequence(signature))
        self._signature, self._complete = signature, False
        v, p = layout.num_views, layout.grid * layout.grid
        self._patch_pos = patch_positions(state, v, p, "vla_cache")
        info: dict[str, object] = {"fresh": fresh}
        if not fresh:
            with Timer(self.stats, "method.select", state.hidden.device):
                reference = frames if o.compare_to == "current" else self._prev_frames
                cosine = patch_cosine(frames, reference.to(frames.dtype), layout.grid)  # type: ignore[union-attr]
                static = static_patches(cosine, o.threshold, o.max_static)
                relevant = top_per_view(self._relevance, o.relevant)  # type: ignore[arg-type]
                # on the input's device (the relevance map stays there), then to the host once: the removal
                # counts and each layer's slice are host work
                self._reusable = reusable_positions(static, relevant, self._patch_pos).cpu()
                ratios = layer_reuse_ratios(self._entropies, o.smoothing)
                self._removal = removal_counts(ratios, o.reuse_layers, int(self._reusable.numel()))
            info.update(
                static=static.sum(dim=1).tolist(),
                reusable=int(self._reusable.numel()),
                removed_at={str(k): n for k, n in self._removal.items()},
            )
        else:
            self._cache = [None] * self._depth
        self.stats.info = info

    def _same_sequence(self, signature: tuple[Tensor, Tensor]) -> bool:
        if self._signature is None or self._prev_frames is None:
            return False
        roles, prompt = self._signature
        return (
            roles.shape == signature[0].shape
            and bool(torch.equal(roles, signature[0]))
            and prompt.shape == signature[1].shape
            and bool(torch.equal(prompt, signature[1]))
        )

    @property
    def before_layers(self) -> frozenset[int]:  # type: ignore[override]
        """The layers this query removes reusable tokens at (every layer is a hook layer anyway)."""
        return frozenset(self._removal)

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        k = self._removal.get(layer)
        if k is None:
            return state
        with Timer(self.stats, "method.remove", state.hidden.device):
            gone = self._reusable[:k].to(state.position_ids.device)
            keep = ~torch.isin(state.position_ids, gone)
            self._removed = k
            out = state.select(keep)
        self.stats.visual_after_stage2 = out.layout.count(Role.VISUAL).tolist()
        return out

    def transform_kv(
        self, layer: int, key: Tensor, value: Tensor, state: SequenceState
    ) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
        n = key.shape[2]
        self.stats.kv_reused_per_layer.append([self._full_len - n])
        if n == self._full_len:  # every token computed here: the fresh K/V are the cache
            self._cache[layer] = (key, value)
            return key, value
        with Timer(self.stats, "method.cache", state.hidden.device):
            cached = self._cache[layer]
            assert cached is not None  # a reduced set only follows a full forward of this sequence
            ck, cv = cached
            pos = state.position_ids[0]
            ck[:, :, pos] = key[0:1]
            cv[:, :, pos] = value[0:1]
            self._extended.add(layer)
            valid = torch.ones(1, self._full_len, dtype=torch.bool, device=key.device)
        return ck, cv, valid

    def after_attention(self, layer: int, probs: Tensor, state: SequenceState) -> None:
        o = self.options
        with Timer(self.stats, "method.attention", state.hidden.device):
            self._next_entropies[layer] = attention_entropy(probs[0])
            if layer != o.relevance_layer:
                return
            key_pos = (
                torch.arange(self._full_len, device=probs.device) if layer in self._extended else state.position_ids[0]
            )
            slot_of = torch.full((self._full_len,), -1, dtype=torch.long, device=probs.device)
            slot_of[key_pos] = torch.arange(key_pos.numel(), device=probs.device)
            rows = _relevance_rows(state, o.relevance_rows)
            m = probs[0].to(torch.float32).mean(dim=0)[rows].mean(dim=0)  # (K,)
            self._next_relevance = m[slot_of[self._patch_pos]]  # (V, P) on the input's device; every patch is a key

    def end(self, state: SequenceState) -> None:
        self._complete = True
        self._prev_frames = self._frames_now
        self._entropies = [self._next_entropies[i] for i in range(self._depth)]
        self._relevance = self._next_relevance
        self.stats.state_bytes = [
            tensor_bytes(self._cache, self._prev_frames, self._relevance, list(self._signature or ()))
            + 8 * len(self._entropies)
        ]


def _relevance_rows(state: SequenceState, count: int) -> Tensor:
    """Slots of the first ``count`` real positions after the last visual token."""
    lay = state.layout
    pos = state.position_ids[0]
    last_visual = int(pos[lay.visual[0]].max()) if bool(lay.visual[0].any()) else -1
    after = lay.valid[0] & ~lay.visual[0] & (pos > last_visual)
    slots = torch.nonzero(after).flatten()
    order = torch.argsort(pos[slots], stable=True)
    return slots[order][:count]


register_method(
    "vla_cache", VLACacheOptions, VLACacheCompressor,
    "reuse last query's keys/values of static, task-irrelevant patches (per-episode cache, entropy layer schedule)",
)
