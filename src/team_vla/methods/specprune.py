"""SpecPrune-VLA (Wang et al. 2025): prune static patches early, guided by layers 0 and 1.

From the authors' OpenVLA-OFT code (``alexwhz-sjtu/SpecPrune-VLA`` @d3b06ed, see
``shared/reference/peers-temporal.md`` section 2):

* **Static stage** (``token_prune``, on in the release). Static candidates per view: pixel-patch
  cosine (raw 0-255 values of the processed 224 frame, 14 x 14 x 3 patches) against a
  reference frame >= 0.986, the ``K_s`` most similar (200 coarse, 220 precise). Layer 0 runs
  on every token; its head-mean attention from the prompt rows ``[9:-1]`` (the task words after
  the ~9-token template, last prompt token excluded) ranks each view's patches. Before layer 1
  the kept set is the non-visual tokens + the non-static patches + the top ``3k`` patches per
  view (k = 16 / 12 agent / wrist coarse, 25 / 19 precise). Layer 1's attention from the prompt
  rows ``[10:]`` ranks the patches still there; from layer 2 on the kept set is (kept after
  layer 0) ∩ (non-visual ∪ non-static ∪ top-k of layer 0 ∪ top-k of layer 1). Pruned tokens
  vanish as queries and keys; position ids are kept.
* **Dynamic stage** (``dynamic_prune``, off in the release; ``dynamic=True`` here). A score s
  per token, 0 at the start; after layers 0, 1 and 12 each camera's visual tokens are ranked
  *within that camera* by head-mean attention from every position after the visual block,
  weights ``w = linspace(10, 0.1, n_view)`` by rank times ``sigmoid(10 (L - l))``,
  ``s <- s + 0.2 (w - s)`` (``modeling_llama.py`` L1207-1232, ``high_attn_score`` L1330-1354).
  *After* layers 5, 10, 15, 20, 25 have run (the cut sits in the layer loop after the layer's
  call, L1121-1130 then L1235-1267, so it shortens layer l + 1 on), the non-visual tokens get
  s = +inf and the top ``max(floor(0.8 n), 60 + P + 58)`` of the n current tokens stay (P
  prompt tokens, L1247); once that floor binds, no later cut (L1248-1249). Until 2026-12-17
  the ranking was joint over the cameras and the cut came before those layers.
* **Velocity switch** (``action_adapter``, on in the release): after every executed action a
  (env units), coarse -> precise if ``|a[0:3]| < 0.4`` or (``|a[0:2]| < 0.1`` and ``a[2] < 0.1``
  and ``|a[3:6]| < 0.2``); precise -> coarse if ``a[2] > 0.2`` or (``|a[3:6]| > 0.3`` and the
  queue is empty). :func:`velocity_switch` is that controller; the policy hands the actions
  over through ``observe_actions``.

Choices and deviations, on purpose:

* Reference frame (``reference="step"``, the code's): the code keeps every env step's frame
  (``run_libero_eval.py`` L372-373, appended before the query) and compares with
  ``replay_images[-prev_T]``, ``prev_T = min(int(-16/3 * m / 6 + 22/3) + 3, 6)`` with m = |sum of
  the executed a[0:3] since the last query| (L378-388, the sum reset at each query L410):
  1 to 5 steps back, fewer when the robot moved more; the episode's first query, or one with
  fewer than ``prev_T`` frames so far, compares the frame with itself (L383-385: every patch is
  static, maximal pruning). The frames of the steps between queries come through
  ``observe_step_frames`` (``needs_step_frames``: the LIBERO rollout and ``eval --server`` hand
  them over); a query after several executed steps with none of their frames is an error
  naming the fix. Our clamp at 2 (:func:`reference_prev_t`): the code's formula goes to 1 and
  below for m >= ~10.5, which would compare with the current or the episode's first frames, a
  plain bug (its comment says "prev_T ~ (2, 6)"). ``reference="query"`` compares with the
  previous query's frame instead (before 2026-12-17 the only mode; 8 env steps back under OFT's
  chunking).
* Re-plan (``replan=True``, the code's, L447-454): entering precise mode with actions still
  queued clears the queue, so the policy re-queries at the next step. The velocity switch
  depends on the actions alone, so ``observe_actions`` runs it over the chunk about to be
  executed and returns how many of them to execute; the rollout (and the server, in its
  answer's stats) stops the chunk there. Every other method returns None: their protocol is
  unchanged. ``replan=False`` executes whole chunks (counted in ``info["replans_skipped"]``).
* The code's layer-1 top-k are ranks within the kept subset used as patch ids (its bug); here
  they are the kept patches' real ids. The dynamic scores follow each token (the code indexes
  them by slot) and BOS is protected like every non-visual token.
* Attention probabilities at the scoring layers are computed beside SDPA, so with nothing
  static the output equals the plain model bit for bit.
* Batch: one episode per compressor; a batch > 1 is refused (serve's ``RowwiseCompressor``
  gives each row its own compressor). ``layer_skip`` (off in the release) is not offered.

Host reads (tests/test_host_reads.py): 11 per query on the 8-layer test model. The static and dynamic stages choose their tokens on the host: flags, counts and a prompt-length read per stage.

Compiled forward (``team_vla.compile``, docs/compile.md): these reads keep it from being one fullgraph forward. Its scored layers 0 and 1 and its cuts run eagerly. The towers, projector, head and the layer run after layer 2 (split after each dynamic prune layer) are compiled.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from team_vla.compress.api import register_method
from team_vla.compress.base import SequenceState, Timer
from team_vla.compress.layout import Role
from team_vla.methods.options import (
    MethodOptions,
    check_bool,
    check_choice,
    check_float,
    check_int,
    check_layers,
    coerce_tuple,
    fit_layer,
)
from team_vla.methods import temporal
from team_vla.methods.temporal import FrameDiffCompressor, patch_cosine, static_patches

COARSE, PRECISE = "coarse", "precise"


@dataclass(frozen=True)
class SpecPruneOptions(MethodOptions):
    """Attributes (defaults: the release's code, one set for all suites):
    threshold: pixel-patch cosine at or above which a patch is a static candidate.
    static_coarse / static_precise: at most this many static candidates per view (K_s).
    protect_coarse / protect_precise: k per view (agent, wrist): layer 0 keeps its top 3k,
        layers 0 and 1 each protect their top k from layer 2 on.
    layer0_skip: prompt rows of layer 0 start after this many prompt tokens (the template).
    layer1_skip: prompt rows of layer 1 start after this many prompt tokens.
    dynamic: the dynamic stage (off in the release).
    dynamic_score_layers / dynamic_prune_layers / dynamic_ratio / dynamic_min_visual / dynamic_decay:
        its scoring layers, cut layers (the cut follows each), kept share, visual floor (60) and
        update rate (0.2).
    velocity_switch: the coarse/precise controller (on in the release).
    reference: "step" (the code: an env-step frame 1-5 steps back, by the motion since the
        last query) or "query" (the previous query's frame).
    replan: stop the chunk where precise mode is entered with actions queued (the code).
    """

    threshold: float = 0.986
    static_coarse: int = 200
    static_precise: int = 220
    protect_coarse: tuple[int, int] = (16, 12)
    protect_precise: tuple[int, int] = (25, 19)
    layer0_skip: int = 9
    layer1_skip: int = 10
    dynamic: bool = False
    dynamic_score_layers: tuple[int, ...] = (0, 1, 12)
    dynamic_prune_layers: tuple[int, ...] = (5, 10, 15, 20, 25)
    dynamic_ratio: float = 0.8
    dynamic_min_visual: int = 60
    dynamic_decay: float = 0.2
    velocity_switch: bool = True
    reference: Literal["step", "query"] = "step"
    replan: bool = True

    def __post_init__(self) -> None:
        for name in ("protect_coarse", "protect_precise", "dynamic_score_layers", "dynamic_prune_layers"):
            object.__setattr__(self, name, coerce_tuple(getattr(self, name)))
        check_float("threshold", self.threshold, -1.0, 2.0)
        check_int("static_coarse", self.static_coarse, 0)
        check_int("static_precise", self.static_precise, 0)
        for name in ("protect_coarse", "protect_precise"):
            value = getattr(self, name)
            if not isinstance(value, tuple) or len(value) < 1 or any(
                isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in value
            ):
                raise ValueError(f"{name} must be a tuple of integers >= 0, one per view, got {value!r}")
        check_int("layer0_skip", self.layer0_skip, 0)
        check_int("layer1_skip", self.layer1_skip, 0)
        check_bool("dynamic", self.dynamic)
        check_layers("dynamic_score_layers", self.dynamic_score_layers)
        check_layers("dynamic_prune_layers", self.dynamic_prune_layers)
        check_float("dynamic_ratio", self.dynamic_ratio, 0.0, 1.0)
        check_int("dynamic_min_visual", self.dynamic_min_visual, 0)
        check_float("dynamic_decay", self.dynamic_decay, 0.0, 1.0)
        check_bool("velocity_switch", self.velocity_switch)
        check_choice("reference", self.reference, ("step", "query"))
        check_bool("replan", self.replan)

    def fit_to_depth(self, depth: int) -> "SpecPruneOptions":
        layers = (*self.dynamic_score_layers, *self.dynamic_prune_layers)
        if all(layer < depth for layer in layers):
            return self
        top = max(depth - 1, 0)

        def fit(values: tuple[int, ...], low: int) -> tuple[int, ...]:
            return tuple(sorted({min(top, max(low, fit_layer(v, depth, top))) for v in values}))

        return self.replace(  # type: ignore[return-value]
            dynamic_score_layers=fit(self.dynamic_score_layers, 0), dynamic_prune_layers=fit(self.dynamic_prune_layers, 0)
        )


# ----------------------------------------------------------------------------- pure steps
def velocity_switch(mode: str, action: np.ndarray, queue_empty: bool) -> tuple[str, bool]:
    """One controller step after an executed action: (new mode, re-plan?).

    Re-plan is True when precise mode is entered with actions still queued (the code then
    clears the queue)."""
    a = np.asarray(action, dtype=np.float64)
    v, v_xy, z, w = np.linalg.norm(a[0:3]), np.linalg.norm(a[0:2]), a[2], np.linalg.norm(a[3:6])
    if mode == COARSE:
        if v < 0.4 or (v_xy < 0.1 and z < 0.1 and w < 0.2):
            return PRECISE, not queue_empty
        return COARSE, False
    if mode == PRECISE:
        if z > 0.2 or (w > 0.3 and queue_empty):
            return COARSE, False
        return PRECISE, False
    raise ValueError(f"mode must be {COARSE!r} or {PRECISE!r}, got {mode!r}")


def reference_prev_t(moved: float) -> int:
    """prev_T from m = |sum of translations since the last query|: ``int(22/3 - 8m/9) + 3``,
    at most 6 and (our clamp; the code goes to 1 and below for m >= ~10.5) at least 2. The
    code's reference is ``replay_images[-prev_T]``, i.e. prev_T - 1 env steps back."""
    return max(2, min(int(22 / 3 - 8 * moved / 9) + 3, 6))


def view_scores(probs: Tensor, rows: Tensor, key_positions: Tensor, patch_pos: Tensor) -> Tensor:
    """(V, P) head-mean attention from ``rows`` (slots) to each patch, mean over rows; -inf for a
    patch that is not among the keys. ``key_positions`` (K,) maps keys to sequence positions."""
    m = probs[0].to(torch.float32).mean(dim=0)[rows].mean(dim=0)  # (K,)
    size = max(int(patch_pos.max()), int(key_positions.max())) + 1
    full = torch.full((size,), float("-inf"), device=probs.device)
    full[key_positions] = m
    return full[patch_pos]


def top_k_patches(scores: Tensor, ks: tuple[int, ...]) -> Tensor:
    """(V, P) bool: per view v the ``ks[v]`` best finite scores (stable: lower patch id first)."""
    out = torch.zeros(scores.shape, dtype=torch.bool, device=scores.device)
    for v in range(scores.shape[0]):
        k = ks[min(v, len(ks) - 1)]
        order = torch.argsort(scores[v], descending=True, stable=True)[:k]
        out[v, order] = True
    return out & torch.isfinite(scores)


def dynamic_update(scores: Tensor, attention: Tensor, layer: int, depth: int, decay: float) -> Tensor:
    """s <- s + decay (w - s) for (N,) visual tokens ranked by ``attention`` (N,): the best gets
    w = 10 * sigmoid(10 (depth - layer)), the worst 0.1 * the same (linear in rank)."""
    n = attention.numel()
    if n == 0:
        return scores
    order = torch.argsort(attention, descending=True, stable=True)
    w = torch.empty(n, dtype=torch.float32, device=attention.device)
    w[order] = torch.linspace(10.0, 0.1, n, device=attention.device)
    w = w * torch.sigmoid(torch.tensor(10.0 * (depth - layer)))
    return scores + decay * (w - scores)


def dynamic_update_per_view(
    scores: Tensor, probs: Tensor, state: SequenceState, layer: int, depth: int, decay: float
) -> Tensor:
    """:func:`dynamic_update` for each camera on its own, as the code does (``high_attn_score``
    once per view, ``modeling_llama.py`` L1209-1232 and L1330-1354): view v's current visual
    tokens are ranked among themselves by head-mean attention, mean over the rows after the
    visual block (the code's ``>= 513``), so each view's best gets the top weight. ``scores``
    is indexed by position (one per token of the full sequence)."""
    lay, pos = state.layout, state.position_ids[0]
    vis = lay.visual[0]
    last_visual = int(pos[vis].max()) if bool(vis.any()) else -1
    rows = torch.nonzero(lay.valid[0] & ~vis & (pos > last_visual)).flatten()
    att = probs[0].to(torch.float32).mean(dim=0)[rows].mean(dim=0)  # (S_keys,)
    out = scores.clone()
    for view in range(lay.num_views):
        slots = torch.nonzero(vis & (lay.views[0] == view)).flatten()
        out[pos[slots]] = dynamic_update(scores[pos[slots]], att[slots], layer, depth, decay)
    return out


def dynamic_keep(scores: Tensor, visual: Tensor, ratio: float, floor: int) -> tuple[Tensor, bool]:
    """(N,) bool kept among N current tokens: non-visual always, the top ``max(floor(ratio N),
    floor)`` by score; and whether the floor bound (the stage then stops)."""
    n = scores.numel()
    count = max(math.floor(ratio * n), floor)
    if count >= n:
        return torch.ones(n, dtype=torch.bool, device=scores.device), count == floor
    s = torch.where(visual, scores, torch.full_like(scores, float("inf")))
    order = torch.argsort(s, descending=True, stable=True)[:count]
    keep = torch.zeros(n, dtype=torch.bool, device=scores.device)
    keep[order] = True
    return keep, count == floor


# ----------------------------------------------------------------------------- compressor
class SpecPruneCompressor(FrameDiffCompressor):
    name = "specprune"
    options_type = SpecPruneOptions
    options: SpecPruneOptions
    _depth = 32  # the backbone depth, set by check_model

    def check_model(self, num_layers: int) -> None:
        o = self.options
        if o.dynamic:
            bad = [layer for layer in (*o.dynamic_score_layers, *o.dynamic_prune_layers) if layer >= num_layers]
            if bad:
                raise ValueError(f"dynamic layers must be in [0, {num_layers - 1}], got {bad}")
        self._depth = num_layers

    @property
    def needs_step_frames(self) -> bool:  # type: ignore[override]
        return self.options.reference == "step"

    def reset(self) -> None:
        """Forget the episode: frames, mode, motion since the last query."""
        self._prev_frames: Tensor | None = None
        #: the code's replay_images, the last 6 (prev_T <= 6): every step's frames, queries' too
        self._buffer: deque[Tensor] = deque(maxlen=6)
        self._frames_seen = 0  # frames of this episode so far (len(replay_images))
        self._step_frames = 0  # step frames handed over since the last query
        self.mode = COARSE
        self._moved = np.zeros(3)
        self._steps = 0
        self._replans = 0

    def observe_step_frames(self, frames: Tensor) -> None:
        """One executed env step's frames (no query at that step) into the per-step buffer."""
        self._buffer.append(frames.to(torch.uint8))
        self._frames_seen += 1
        self._step_frames += 1

    def observe_actions(self, actions: object) -> int | None:
        """Run the velocity switch over the chunk about to be executed, one action at a time as
        the code does after each executed step; with ``replan`` the chunk stops where precise
        mode is entered with actions still queued: returns that count (None: all)."""
        chunk = np.asarray(actions, dtype=np.float64).reshape(-1, np.asarray(actions).shape[-1])
        for i, a in enumerate(chunk):
            self._moved += a[0:3]
            self._steps += 1
            if self.options.velocity_switch:
                self.mode, replan = velocity_switch(self.mode, a, queue_empty=i == len(chunk) - 1)
                self._replans += int(replan)
                if replan and self.options.replan:
                    return i + 1
        return None

    def _reference(self, frames: Tensor) -> tuple[Tensor, int]:
        """The frame to compare with and how many env steps back it is (0: the frame itself)."""
        if self.options.reference == "query":
            return (frames, 0) if self._prev_frames is None else (self._prev_frames.to(frames.dtype), self._steps)
        prev_t = reference_prev_t(float(np.linalg.norm(self._moved)))
        if self._prev_frames is not None and self._steps > 1 and self._step_frames == 0:
            raise ValueError(
                f"specprune (reference='step') compares with an env-step frame 1-5 steps back, but none of the "
                f"{self._steps - 1} steps since the last query handed its frames over: call observe_step_frames at "
                "every executed step without a query (the LIBERO rollout and eval --server do), or set reference='query'"
            )
        if self._prev_frames is None or self._frames_seen + 1 < prev_t:  # L383-385
            return frames, 0
        return self._buffer[-(prev_t - 1)].to(frames.dtype), prev_t - 1  # replay_images[-prev_T]

    # ------------------------------------------------------------------ per forward
    def begin(self, state: SequenceState) -> None:
        super().begin(state)
        frames = temporal.frames_of(state, self.name)
        temporal.check_single_sample(state, self.name)
        o = self.options
        layout = state.layout
        self._frames_now = frames.to(torch.uint8)
        precise = self.mode == PRECISE
        cap = o.static_precise if precise else o.static_coarse
        self._k = o.protect_precise if precise else o.protect_coarse
        v, p = layout.num_views, layout.grid * layout.grid
        self._patch_pos = temporal.patch_positions(state, v, p, "specprune")
        with Timer(self.stats, "method.select", state.hidden.device):
            reference, steps_back = self._reference(frames)
            self._static = static_patches(patch_cosine(frames, reference, layout.grid), o.threshold, cap).to(
                state.hidden.device
            )
        prompt = _prompt_slots(state)
        self._rows0, self._rows1 = prompt[o.layer0_skip : -1], prompt[o.layer1_skip :]
        self._prompt_len = int(prompt.numel())
        self._top0 = self._protect0 = self._top1 = None
        active = bool(self._static.any())
        layers = {0, 1} if active else set()
        self._scores: Tensor | None = None
        self._dynamic_done = False
        if o.dynamic:
            layers |= set(o.dynamic_score_layers)
            self._scores = torch.zeros(self._full_len(state), dtype=torch.float32, device=state.hidden.device)
        self.attention_layers = frozenset(layers)
        self.stats.info = {
            "mode": self.mode,
            "static": self._static.sum(dim=1).tolist(),
            "moved": float(np.linalg.norm(self._moved)),
            "reference_prev_t": reference_prev_t(float(np.linalg.norm(self._moved))),
            "reference_steps_back": steps_back,
            "steps_since_query": self._steps,
            ("replans_skipped" if not o.replan else "replans"): self._replans,
        }
        self._moved, self._steps, self._step_frames = np.zeros(3), 0, 0
        self._buffer.append(self._frames_now)
        self._frames_seen += 1

    @staticmethod
    def _full_len(state: SequenceState) -> int:
        return int(state.position_ids[0].max()) + 1

    def after_attention(self, layer: int, probs: Tensor, state: SequenceState) -> None:
        o = self.options
        pos = state.position_ids[0]
        with Timer(self.stats, "method.score", state.hidden.device):
            if layer in (0, 1) and bool(self._static.any()):
                rows = self._rows0 if layer == 0 else _slots_of(pos, self._rows1)
                scores = view_scores(probs, rows, pos, self._patch_pos)
                if layer == 0:
                    self._top0 = top_k_patches(scores, tuple(3 * k for k in self._k))
                    self._protect0 = top_k_patches(scores, self._k)
                else:
                    self._top1 = top_k_patches(scores, self._k)
            if o.dynamic and layer in o.dynamic_score_layers and not self._dynamic_done:
                assert self._scores is not None
                self._scores = dynamic_update_per_view(self._scores, probs, state, layer, self._depth, o.dynamic_decay)

    @property
    def before_layers(self) -> frozenset[int]:  # type: ignore[override]
        """Its static stage cuts before layers 1 and 2, the dynamic one after each prune layer."""
        o = self.options
        return frozenset({1, 2} | ({layer + 1 for layer in o.dynamic_prune_layers} if o.dynamic else set()))

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        o = self.options
        keep_patch: Tensor | None = None
        if layer == 1 and self._top0 is not None:
            keep_patch = ~self._static | self._top0
        elif layer == 2 and self._protect0 is not None:
            keep_patch = ~self._static | self._protect0 | (self._top1 if self._top1 is not None else False)
        if keep_patch is not None:
            with Timer(self.stats, "method.prune", state.hidden.device):
                keep = _keep_mask(state, keep_patch)
                state = state.select(keep)
            if layer == 1:
                self.stats.visual_after_stage1 = [state.layout.visual_per_view()[0].tolist()]
            self.stats.visual_after_stage2 = state.layout.count(Role.VISUAL).tolist()
        if o.dynamic and layer - 1 in o.dynamic_prune_layers and not self._dynamic_done:  # after that layer ran
            assert self._scores is not None
            with Timer(self.stats, "method.dynamic", state.hidden.device):
                pos = state.position_ids[0]
                floor = o.dynamic_min_visual + self._prompt_len + 58
                keep, bound = dynamic_keep(self._scores[pos], state.layout.visual[0], o.dynamic_ratio, floor)
                self._dynamic_done = bound
                state = state.select(keep[None])
            self.stats.visual_after_stage2 = state.layout.count(Role.VISUAL).tolist()
        return state

    def end(self, state: SequenceState) -> None:
        self._prev_frames = self._frames_now
        held = self._prev_frames if self.options.reference == "query" else list(self._buffer)
        self.stats.state_bytes = [temporal.tensor_bytes(held) + self._moved.nbytes]


def _prompt_slots(state: SequenceState) -> Tensor:
    """Slots of the prompt tokens after BOS (template + instruction), in position order."""
    lay = state.layout
    slots = torch.nonzero(lay.mask(Role.TEMPLATE, Role.INSTRUCTION)[0]).flatten()
    return slots[torch.argsort(state.position_ids[0][slots], stable=True)]


def _slots_of(position_ids: Tensor, layer0_slots: Tensor) -> Tensor:
    """Layer-0 slots (prompt tokens are never pruned, so their positions are their identity)
    -> their slots in the current, pruned state."""
    return torch.nonzero(torch.isin(position_ids, layer0_slots)).flatten()


def _keep_mask(state: SequenceState, keep_patch: Tensor) -> Tensor:
    lay = state.layout
    vis = lay.visual[0]
    keep = lay.valid.clone()
    keep[0, vis] = keep_patch[lay.views[0][vis], lay.patches[0][vis]]
    return keep


register_method(
    "specprune", SpecPruneOptions, SpecPruneCompressor,
    "drop static patches after layers 0/1 unless layer-0/1 attention protects them (frame difference, velocity switch)",
)
