"""SparseVLM (Zhang et al. 2024): text raters score visual tokens at a few layers; pruned
tokens are partly recycled into merged tokens (v1.5).

Both modes of the published code (``Gumpest/SparseVLMs`` main @26a5f48, which holds v1.5 and
v2.0 behind the environment variable ``USE_VERSION``, ``llava/model/language_model/score.py``
L4-5), each with all of its own mechanics, ``version="1.5" | "2.0"``:

* ``version="1.5"`` (the default, as the code's: ``USE_VERSION`` unset is "1_0", so
  ``V2_0`` is False). Counts after layers 2/6/15 of the "192 tokens" setting
  ``[300, 200, 110]`` of LLaVA's 576 (score.py L11), here the same fractions of the 512 visual
  tokens: 267 / 178 / 98. Scores from the mean over *all* heads (score.py L27). Deleted
  tokens recycled (modelling_sparse_llama.py L275-307): the top ``int(0.3 n) + 1`` deleted by
  score, clustered by DPC-kNN (``utils.py::cluster_and_merge``) on the layer's output states
  into ``int(n_r / 10) + 1`` mean tokens inserted right after the kept visual tokens;
  positions re-indexed (L302 and L314: the truncated arange).
* ``version="2.0"``: counts ``[300, 200, 118]`` (score.py L11) -> 267 / 178 / 105; before
  rating, the attention is divided by the RoPE "gravity" of each query-key pair (L242-251:
  ``q = k = 1`` rotated at the tokens' positions, ``q k^T / sqrt(hd)``, i.e.
  ``2 / sqrt(hd) * sum_i cos(theta_i (p_q - p_k))``), then the 14 heads with the largest
  rater-to-visual mass are kept and averaged (``select_attn_head_by_sum``, score.py L48-55,
  called at L256-257); no recycling (L273-274); original position ids (L311-312).

Common to both: raters, once, from the layer-0 input embeddings (L198-204): ``M = softmax
over text of E_v E_t^T`` (no 1/sqrt(d)), rater = text token whose mean over visual tokens of
``M`` exceeds the mean; at pruning layer ``l`` the layer runs on all tokens and its own
attention rates (the cut right after it); score = attention from the raters to each visual
token, averaged over raters (score.py L29-32); keep the top ``min(k, Nv - 1)`` (score.py L41:
a listed layer always drops at least one token; here at least one visual token also stays,
where the code would keep none of a single one); later layers re-score the survivors
(recycled included) with the same raters. ``keep`` sets the count after the *last* pruning
layer; the earlier counts scale with it in the version's proportions. Recycled tokens come
on top of ``keep``. ``keep`` >= the visual count at every layer keeps everything (the
interface's no-op: no probabilities are asked for). The paper's rank-adaptive count (v1
code: keep ``int(rank(P) * scale + bias)``) is ``schedule="rank"`` with ``rank_scale`` /
``rank_bias`` (v1's 192 setting: 13.5, 0).

Choices: text candidates: in OFT "after the image" would include proprio, the 56 zero action
embeddings and the stop token, so raters come from the prompt (``rater_tokens``). Each sample
of a batch gets its own raters, heads and ranking (the reference is batch 1). A recycled token
takes its cluster centre's position with ``positions="original"``. ``recycle``,
``positions``, ``top_heads``, ``rope_correction`` and ``fractions`` default to the version's
values and can be set one by one (ablations).

Host reads (tests/test_host_reads.py): 28 per query on the 8-layer test model. Each pruning layer reads its kept counts, and the recycled tokens' count and clusters for each sample (variable sizes, picked on the host). It also builds its own layout, so it is not padded to buckets.

Compiled forward (``team_vla.compile``, docs/compile.md): these reads keep it from being one fullgraph forward. The towers, projector, head and the layer runs between its scoring layers are compiled and its hooks run eagerly. After its first cut its own layout is off the bucket ladder, so the runs after it stay eager as well.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from team_vla.compress.api import register_method
from team_vla.compress.base import Compressor, SequenceState, Timer
from team_vla.compress.layout import Role, TokenLayout, gather_tokens, pack_positions
from team_vla.methods.common import QUERY_ROLES, check_cut_layers, reads_instruction_only, rank_desc, top_k_mask, visual_slots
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

#: the "192 tokens" schedules (score.py L11), as fractions of LLaVA's 576 visual tokens
V15_FRACTIONS = (300 / 576, 200 / 576, 110 / 576)
V2_FRACTIONS = (300 / 576, 200 / 576, 118 / 576)
VERSIONS = ("1.5", "2.0")
#: each version's own mechanics (the code's ``V2_0`` branches)
VERSION_DEFAULTS: dict[str, dict[str, object]] = {
    "1.5": {"fractions": V15_FRACTIONS, "recycle": True, "positions": "reindex", "top_heads": 0, "rope_correction": False},
    "2.0": {"fractions": V2_FRACTIONS, "recycle": False, "positions": "original", "top_heads": 14, "rope_correction": True},
}


@dataclass(frozen=True)
class SparseVLMOptions(MethodOptions):
    """Attributes (None = the version's value, see the module docstring):
    version: "1.5" (the code's default) or "2.0" (``USE_VERSION=2_0``).
    keep: visual tokens kept after the last pruning layer (before recycled tokens are
        added); >= the visual count keeps everything. None = the fractions below.
    layers: 0-based pruning layers (their attention scores; the cut follows each).
    fractions: with ``keep=None``, the kept share of the input visual tokens after each
        layer (one per layer, non-increasing).
    schedule: "fixed" (v1.5 / v2.0 code) or "rank" (paper / v1: ``int(rank * scale + bias)``).
    rank_scale, rank_bias: the rank schedule's constants.
    recycle: merge part of the deleted tokens into recycled tokens (v1.5: on, v2.0: off).
    rater_tokens: text candidates for raters: "prompt" or "instruction".
    positions: "reindex" (v1.5) or "original" (v2.0) position ids after a cut.
    top_heads: rate with the mean of the heads of largest rater-to-visual mass (v2.0: 14;
        0 = every head, v1.5).
    rope_correction: divide the attention by the RoPE gravity before rating (v2.0).
    rope_theta: RoPE base of the backbone (Llama-2: 10000), for that correction.
    """

    version: Literal["1.5", "2.0"] = "1.5"
    keep: int | None = None
    layers: tuple[int, ...] = (2, 6, 15)
    fractions: tuple[float, ...] | None = None
    schedule: Literal["fixed", "rank"] = "fixed"
    rank_scale: float = 13.5
    rank_bias: float = 0.0
    recycle: bool | None = None
    rater_tokens: Literal["prompt", "instruction"] = "prompt"
    positions: Literal["reindex", "original"] | None = None
    top_heads: int | None = None
    rope_correction: bool | None = None
    rope_theta: float = 10000.0

    def __post_init__(self) -> None:
        check_choice("version", self.version, VERSIONS)
        for name, value in VERSION_DEFAULTS[self.version].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        object.__setattr__(self, "layers", coerce_tuple(self.layers))
        object.__setattr__(self, "fractions", coerce_tuple(self.fractions))
        check_int("top_heads", self.top_heads, 0)
        check_bool("rope_correction", self.rope_correction)
        check_float("rope_theta", self.rope_theta, 1.0, 1e9)
        check_int("keep", self.keep, 1, allow_none=True)
        check_layers("layers", self.layers)
        check_choice("schedule", self.schedule, ("fixed", "rank"))
        if not isinstance(self.fractions, tuple) or len(self.fractions) != len(self.layers):
            raise ValueError(f"fractions must be a tuple with one value per layer ({len(self.layers)}), got {self.fractions!r}")
        for f in self.fractions:
            check_float("fractions", f, 0.0, 1.0)
        if any(b > a for a, b in zip(self.fractions, self.fractions[1:])):
            raise ValueError(f"fractions must be non-increasing, got {self.fractions!r}")
        if self.schedule == "rank" and self.keep is not None:
            raise ValueError("keep applies to schedule='fixed'; the rank schedule sets its own counts")
        check_float("rank_scale", self.rank_scale, 0.0, 1e6)
        check_float("rank_bias", self.rank_bias, -1e6, 1e6)
        check_bool("recycle", self.recycle)
        check_choice("rater_tokens", self.rater_tokens, ("prompt", "instruction"))
        check_choice("positions", self.positions, ("reindex", "original"))

    def fit_to_depth(self, depth: int) -> "SparseVLMOptions":
        if not self.layers or max(self.layers) <= depth - 2:
            return self
        fitted: dict[int, float] = {}
        for layer, frac in zip(self.layers, self.fractions):
            fitted[fit_layer(layer, depth, depth - 2)] = frac  # a merged layer takes the later count
        return self.replace(layers=tuple(fitted), fractions=tuple(fitted.values()))  # type: ignore[return-value]

    def counts(self, visual: int) -> list[int]:
        """Visual tokens to keep after each pruning layer (fixed schedule)."""
        if self.keep is None:
            return [max(1, round(f * visual)) for f in self.fractions]
        last = self.fractions[-1] if self.fractions else 1.0
        return [max(1, round(self.keep * f / last)) for f in self.fractions[:-1]] + [self.keep]


# ----------------------------------------------------------------------------- pure steps
def select_raters(visual: Tensor, text: Tensor, text_mask: Tensor) -> Tensor:
    """(B, T) bool raters: text tokens whose mean over visual tokens of softmax_text(E_v E_t^T)
    exceeds the mean over the valid text tokens (no 1/sqrt(d), as in the code)."""
    logits = torch.einsum("bvd,btd->bvt", visual.float(), text.float())
    logits = logits.masked_fill(~text_mask[:, None, :], float("-inf"))
    relevance = torch.softmax(logits, dim=-1).mean(dim=1)  # (B, T)
    relevance = torch.nan_to_num(relevance, nan=0.0)
    mean = (relevance * text_mask).sum(dim=1, keepdim=True) / text_mask.sum(dim=1, keepdim=True).clamp(min=1)
    raters = (relevance > mean) & text_mask
    none = ~raters.any(dim=1, keepdim=True)
    return torch.where(none, text_mask, raters)  # all equal: every text token rates


def rope_gravity(position_ids: Tensor, head_dim: int, theta: float) -> Tensor:
    """(B, S, S) float32: v2.0's RoPE bias of each query-key pair (modelling_sparse_llama.py
    L243-250): an all-ones query and key rotated at their positions, ``q k^T / sqrt(hd)``."""
    inv_freq = 1.0 / (theta ** (torch.arange(0, head_dim, 2, device=position_ids.device, dtype=torch.float32) / head_dim))
    angles = position_ids.to(torch.float32)[..., None] * inv_freq  # (B, S, hd/2)
    emb = torch.cat([angles, angles], dim=-1)
    ones = torch.ones_like(emb)
    rotated = ones * emb.cos() + torch.cat([-ones[..., head_dim // 2 :], ones[..., : head_dim // 2]], dim=-1) * emb.sin()
    return rotated @ rotated.transpose(1, 2) / math.sqrt(head_dim)


def select_heads(probs: Tensor, raters: Tensor, visual: Tensor, top: int) -> Tensor:
    """(H,) bool: the ``top`` heads of (H, S, S) attention with the largest summed attention
    from the ``raters`` rows to the ``visual`` columns (v2.0's ``select_attn_head_by_sum``,
    score.py L48-55; ties: the lower head). ``top`` 0 or >= H: every head."""
    h = probs.shape[0]
    keep = torch.ones(h, dtype=torch.bool, device=probs.device)
    if top <= 0 or top >= h:
        return keep
    mass = probs[:, raters][:, :, visual].to(torch.float32).sum(dim=(1, 2))
    keep[:] = False
    keep[rank_desc(mass[None])[0, :top]] = True
    return keep


def rank_keep_count(p: Tensor, scale: float, bias: float) -> int:
    """v1's adaptive count: all if rank(P) equals the visual count, else
    ``min(int(rank * scale + bias), Nv - 1)`` (at least 1)."""
    nv = p.shape[1]
    rank = int(torch.linalg.matrix_rank(p.float()).item())
    if rank >= nv:
        return nv
    return max(1, min(int(rank * scale + bias), nv - 1))


def recycle_counts(deleted: int) -> tuple[int, int]:
    """(tokens recycled, clusters) for ``deleted`` pruned tokens: int(0.3 n) + 1, int(n_r / 10) + 1."""
    if deleted <= 0:
        return 0, 0
    n_r = min(deleted, int(0.3 * deleted) + 1)
    return n_r, min(n_r, int(n_r / 10) + 1)


def dpc_knn_merge(x: Tensor, clusters: int) -> tuple[Tensor, Tensor]:
    """Cluster (n, C) states into ``clusters`` groups by DPC-kNN; returns (plain means in
    centre order, centre row of each mean). d = L2 / sqrt(C); density = exp(-mean squared
    distance to the ``clusters`` nearest, self included); delta = distance to the nearest
    denser token (the largest distance for the densest; equal densities: the lower index
    counts as denser, where the reference adds random noise); centres = top density * delta."""
    n, c_dim = x.shape
    xf = x.float()
    dist = torch.cdist(xf, xf) / math.sqrt(c_dim)
    k = min(clusters, n)
    nearest = torch.topk(dist, k, dim=-1, largest=False).values
    density = torch.exp(-(nearest**2).mean(dim=-1))
    # ties (common with duplicates) broken by index, where the reference adds 1e-6 noise
    idx = torch.arange(n, device=x.device)
    denser = (density[None, :] > density[:, None]) | ((density[None, :] == density[:, None]) & (idx[None, :] < idx[:, None]))
    dmax = dist.max()
    delta = torch.where(denser, dist, dmax).min(dim=-1).values
    centres = rank_desc((density * delta)[None])[0, :clusters]
    assign = dist[:, centres].argmin(dim=-1)
    assign[centres] = torch.arange(clusters, device=x.device)
    sums = torch.zeros(clusters, c_dim, dtype=torch.float32, device=x.device).index_add_(0, assign, xf)
    sizes = torch.bincount(assign, minlength=clusters).clamp(min=1).to(torch.float32)
    return (sums / sizes[:, None]).to(x.dtype), centres


# ----------------------------------------------------------------------------- compressor
class SparseVLMCompressor(Compressor):
    name = "sparsevlm"

    def __init__(self, options: SparseVLMOptions) -> None:
        super().__init__()
        if not isinstance(options, SparseVLMOptions):
            raise ValueError(f"options must be SparseVLMOptions, got {type(options).__name__}")
        self.options = options
        self._raters: Tensor | None = None  # (B, S) bool, aligned with the current state
        self._pending: dict[int, tuple[Tensor, list[int]]] = {}
        self._counts: list[int] = []

    @property
    def needs_instruction_roles(self) -> bool:  # type: ignore[override]
        return reads_instruction_only(self.options.rater_tokens)

    def check_model(self, num_layers: int) -> None:
        check_cut_layers("layers", self.options.layers, num_layers)

    def begin(self, state: SequenceState) -> None:
        super().begin(state)
        self._pending, self._raters = {}, None
        visual = int(state.layout.count(Role.VISUAL).max())
        opts = self.options
        if opts.schedule == "fixed":
            self._counts = opts.counts(visual)
            active = [layer for layer, k in zip(opts.layers, self._counts) if k < visual]
            # keep-everything (every count >= the visual tokens) asks for no probabilities
            self.attention_layers = frozenset(opts.layers) if active else frozenset()
        else:
            self.attention_layers = frozenset(opts.layers)

    def _rater_roles(self) -> tuple[Role, ...]:
        return QUERY_ROLES[self.options.rater_tokens]

    def before_backbone(self, state: SequenceState) -> SequenceState:
        if not self.attention_layers:
            return state
        with Timer(self.stats, "method.raters", state.hidden.device):
            layout = state.layout
            vis_pos, vis_valid = visual_slots(layout)
            text_pos, text_valid = pack_positions(layout.mask(*self._rater_roles()))
            raters = select_raters(
                gather_tokens(state.hidden, vis_pos) * vis_valid[..., None],
                gather_tokens(state.hidden, text_pos),
                text_valid,
            )
            flags = torch.zeros_like(layout.valid)
            rows = torch.arange(flags.shape[0], device=flags.device)[:, None].expand_as(text_pos)
            flags[rows[text_valid], text_pos[text_valid]] = raters[text_valid]
            self._raters = flags
        return state

    def after_attention(self, layer: int, probs: Tensor, state: SequenceState) -> None:
        if self._raters is None:
            return
        with Timer(self.stats, "method.score", state.hidden.device):
            vis_pos, vis_valid = visual_slots(state.layout)
            mean_heads = self._rated_attention(probs, state)  # (B, S, S)
            per_vis = torch.gather(mean_heads, 2, vis_pos[:, None, :].expand(-1, mean_heads.shape[1], -1))
            w = self._raters.to(torch.float32)
            scores = torch.einsum("bq,bqv->bv", w, per_vis) / w.sum(dim=1, keepdim=True).clamp(min=1)
            counts = vis_valid.sum(dim=1).tolist()
            if self.options.schedule == "rank":
                keep = []
                for b in range(probs.shape[0]):
                    p = per_vis[b][self._raters[b]][:, : counts[b]]
                    keep.append(rank_keep_count(p, self.options.rank_scale, self.options.rank_bias))
            else:
                k = self._counts[self.options.layers.index(layer)]
                keep = [max(1, min(k, n - 1)) for n in counts]  # score.py L41: at least one dropped
            self._pending[layer + 1] = (scores.masked_fill(~vis_valid, float("-inf")), keep)

    def _rated_attention(self, probs: Tensor, state: SequenceState) -> Tensor:
        """(B, S, S) float32 head mean the raters read: v1.5 every head; v2.0 the attention
        divided by the RoPE gravity, then the mean of the ``top_heads`` heads per sample."""
        o = self.options
        p = probs.to(torch.float32)
        if o.rope_correction:
            head_dim = state.hidden.shape[-1] // p.shape[1]
            p = p / rope_gravity(state.position_ids, head_dim, o.rope_theta)[:, None]
        if not o.top_heads or o.top_heads >= p.shape[1]:
            return p.mean(dim=1)
        assert self._raters is not None
        visual = state.layout.visual
        return torch.stack(
            [p[b, select_heads(p[b], self._raters[b], visual[b], o.top_heads)].mean(dim=0) for b in range(p.shape[0])]
        )

    @property
    def before_layers(self) -> frozenset[int]:  # type: ignore[override]
        """It prunes before the layer after each one it scores (a compiled forward splits there)."""
        return frozenset(layer + 1 for layer in self.attention_layers)

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        pending = self._pending.pop(layer, None)
        if pending is None:
            return state
        scores, keep = pending
        with Timer(self.stats, "method.prune", state.hidden.device):
            out = self._prune(state, scores, keep)
        self.stats.visual_after_stage2 = out.layout.count(Role.VISUAL).tolist()
        return out

    def _prune(self, state: SequenceState, scores: Tensor, keep: list[int]) -> SequenceState:
        layout = state.layout
        vis_pos, vis_valid = visual_slots(layout)
        counts = vis_valid.sum(dim=1).tolist()
        if all(k >= n for k, n in zip(keep, counts)):
            return state
        kept_slots = top_k_mask(scores, vis_valid, torch.tensor(keep, device=scores.device))
        rows = []
        for b in range(layout.batch_size):
            deleted = (vis_valid[b] & ~kept_slots[b]).nonzero(as_tuple=True)[0]
            inserts = None
            n_r, clusters = recycle_counts(int(deleted.numel())) if self.options.recycle else (0, 0)
            if clusters:
                order = rank_desc(scores[b, deleted][None])[0, :n_r]
                chosen = vis_pos[b, deleted[order]]
                merged, centres = dpc_knn_merge(state.hidden[b, chosen], clusters)
                inserts = (merged, chosen[centres])
            keep_pos = (layout.valid[b] & ~layout.visual[b]).clone()
            keep_pos[vis_pos[b][kept_slots[b]]] = True
            rows.append((keep_pos.nonzero(as_tuple=True)[0], inserts))
        return self._rebuild(state, rows)

    def _rebuild(self, state: SequenceState, rows: list[tuple[Tensor, tuple[Tensor, Tensor] | None]]) -> SequenceState:
        """A new state from kept positions per sample, recycled tokens inserted after the
        last kept visual token; rows padded on the right."""
        if state.attention_bias is not None:
            raise ValueError("SparseVLM cannot run on a state with an attention bias")
        layout, raters = state.layout, self._raters
        assert raters is not None
        parts = []
        for b, (idx, inserts) in enumerate(rows):
            vis_kept = layout.visual[b, idx].nonzero(as_tuple=True)[0]
            at = int(vis_kept[-1]) + 1 if vis_kept.numel() else 0
            fields = {
                "hidden": state.hidden[b, idx],
                "pos": state.position_ids[b, idx],
                "roles": layout.roles[b, idx],
                "views": layout.views[b, idx],
                "patches": layout.patches[b, idx],
                "readout": layout.readout[b, idx],
                "raters": raters[b, idx],
            }
            if inserts is not None:
                merged, centre_pos = inserts
                c = merged.shape[0]
                new = {
                    "hidden": merged,
                    "pos": state.position_ids[b, centre_pos],
                    "roles": torch.full((c,), int(Role.VISUAL), dtype=torch.long, device=idx.device),
                    "views": layout.views[b, centre_pos],
                    "patches": torch.full((c,), -1, dtype=torch.long, device=idx.device),
                    "readout": torch.zeros(c, dtype=torch.bool, device=idx.device),
                    "raters": torch.zeros(c, dtype=torch.bool, device=idx.device),
                }
                fields = {k: torch.cat([v[:at], new[k], v[at:]]) for k, v in fields.items()}
            if self.options.positions == "reindex":
                fields["pos"] = torch.arange(fields["pos"].shape[0], device=idx.device)
            parts.append(fields)
        width = max(p["roles"].shape[0] for p in parts)
        fill = {"hidden": 0.0, "pos": 0, "roles": int(Role.PAD), "views": -1, "patches": -1, "readout": False, "raters": False}

        def stack(key: str) -> Tensor:
            out = []
            for p in parts:
                t = p[key]
                pad_shape = (width - t.shape[0],) + tuple(t.shape[1:])
                out.append(torch.cat([t, torch.full(pad_shape, fill[key], dtype=t.dtype, device=t.device)]))
            return torch.stack(out)

        new_layout = TokenLayout(
            stack("roles"), stack("views"), stack("patches"), stack("readout"), layout.num_views, layout.grid
        )
        self._raters = stack("raters")
        return SequenceState(stack("hidden"), stack("pos"), new_layout, state.extras)


register_method(
    "sparsevlm", SparseVLMOptions, SparseVLMCompressor,
    "text raters score visual tokens at layers 2/6/15; deleted tokens partly recycled into merged tokens",
)
