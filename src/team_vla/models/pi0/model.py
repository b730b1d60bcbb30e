"""pi0 / pi0.5 as one ``nn.Module``: the prefix on the compressor contract, then flow matching.

* :meth:`Pi0.sample_actions`: tensors in (images in [-1, 1], masks, prompt ids, padded
  normalised state), normalised actions ``(B, H, action_dim)`` out, as openpi's
  ``PI0Pytorch.sample_actions``.
* :meth:`Pi0.predict_action`: raw LIBERO frames, task text and raw state in, LIBERO actions
  out, with pi0_libero's / pi05_libero's transforms (:mod:`.protocol`).

Parameter names equal openpi's state_dict names (``paligemma_with_expert.paligemma.model.
vision_tower.vision_model.*``, ``...language_model.*``, ``...gemma_expert.model.*``,
``action_in_proj``, ...), so an openpi ``model.safetensors`` loads without renaming.

The prefix (SigLIP tokens of the valid views, then the scaled prompt embeddings) runs once per
call through the PaliGemma Gemma as an explicit layer loop that calls ``self.compressor``
(identity by default); each of the ``num_steps`` Euler steps runs only the expert, which
attends over whatever K/V each prefix layer ended with. RoPE positions are openpi's
``cumsum(pad) - 1`` of the *full* prefix and never renumbered, so dropping or merging tokens
changes which keys exist, not where the others are; the suffix starts after the full
prefix's valid count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from team_vla.compress.base import CompressionStats, Compressor, SequenceState, Timer
from team_vla.compress.host import CompressorHost
from team_vla.compress.towers import TowerHost
from team_vla.compress.layout import Role, TokenLayout
from team_vla.config import TeamConfig
from team_vla.models.pi0.config import Pi0Config
from team_vla.models.pi0.conventions import Pi0Conventions
from team_vla.models.pi0.gemma import ExpertGemma, PrefixGemma, PrefixKV
from team_vla.models.pi0.presets import team_preset
from team_vla.models.pi0.precision import keeps_float32
from team_vla.models.pi0.prefix import prefix_layout, prefix_position_ids
from team_vla.models.pi0.protocol import ACTION_DIM, NormStats, libero_frame, synthetic_norm_stats
from team_vla.models.recipe import recipe_tensor
from team_vla.models.pi0.tokenizer import Pi0Tokenizer, SyntheticTokenizer
from team_vla.models.pi0.vision import Projector, VisionModel
from team_vla.models.fast_fill import fill_from_pool, normal_pool

__all__ = ["Pi0", "PrefixCache", "keeps_float32", "sinusoidal_time_embedding"]

# Models with more parameters than this get the fast (pool-tiled) random fill by default.
_FAST_INIT_THRESHOLD = 300_000_000

def sinusoidal_time_embedding(t: Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> Tensor:
    """openpi's sine-cosine embedding of (B,) times, computed in float64, returned float32."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    scaling = 1.0 / period * 2 * math.pi
    angles = scaling[None, :] * t[:, None]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1).to(torch.float32)


# ---------------------------------------------------------------------- module tree
class _PaliGemmaInner(nn.Module):
    def __init__(self, config: Pi0Config) -> None:
        super().__init__()
        self.vision_tower = VisionModel(config.vision)
        self.multi_modal_projector = Projector(config.vision.hidden_size, config.vlm.width)
        self.language_model = PrefixGemma(config.vlm)


class _PaliGemma(nn.Module):
    def __init__(self, config: Pi0Config) -> None:
        super().__init__()
        self.model = _PaliGemmaInner(config)
        self.lm_head = nn.Linear(config.vlm.width, config.vlm.vocab_size, bias=False)  # tied, unused


class _Expert(nn.Module):
    def __init__(self, config: Pi0Config) -> None:
        super().__init__()
        self.model = ExpertGemma(config.expert, cond_dim=config.expert.width if config.is_pi05 else None)
        self.lm_head = nn.Linear(config.expert.width, config.expert.vocab_size, bias=False)  # unused


class _PaliGemmaWithExpert(nn.Module):
    def __init__(self, config: Pi0Config) -> None:
        super().__init__()
        self.paligemma = _PaliGemma(config)
        self.gemma_expert = _Expert(config)


@dataclass
class PrefixCache:
    """The prefix's result that every denoising step reads."""

    kv: list[PrefixKV]  # one per layer, after any compression
    suffix_start: Tensor  # (B,) long: valid count of the full prefix (first suffix position)
    layout: TokenLayout  # layout after the last layer
    full_layout: TokenLayout  # layout of the undropped prefix
    image_tokens: Tensor  # (B, V, P, width) projector output (zeros for skipped views)
    hidden: Tensor | None  # final-norm prefix hidden states (only with need_hidden)


class Pi0(CompressorHost, TowerHost, nn.Module):
    """The clean-room pi0 / pi0.5 policy."""

    def __init__(self, config: Pi0Config) -> None:
        super().__init__()
        if not isinstance(config, Pi0Config):
            raise ValueError(f"config must be a Pi0Config, got {type(config).__name__}")
        self.config = config
        e = config.expert.width
        self.paligemma_with_expert = _PaliGemmaWithExpert(config)
        self.action_in_proj = nn.Linear(config.action_dim, e)
        self.action_out_proj = nn.Linear(e, config.action_dim)
        if config.is_pi05:
            self.time_mlp_in = nn.Linear(e, e)
            self.time_mlp_out = nn.Linear(e, e)
        else:
            self.state_proj = nn.Linear(config.action_dim, e)
            self.action_time_mlp_in = nn.Linear(2 * e, e)
            self.action_time_mlp_out = nn.Linear(e, e)
        self.tie_weights()
        self._compressor: Compressor = Compressor()
        self.last_stats: CompressionStats = CompressionStats()
        self.profile_layers = False
        self.norm_stats: NormStats | dict[str, Any] = {}
        self._norm_stats_error = "no norm stats attached"
        self.tokenizer: Any = None
        self._tokenizer_error = "no tokenizer attached"
        self.conventions = Pi0Conventions.openpi_libero(config.is_pi05, config.num_views)
        self.convention_overrides: dict[str, Any] = {}
        self.checkpoint_fixes: list[str] = []

    # ------------------------------------------------------------------ properties
    def tie_weights(self) -> None:
        """``lm_head`` shares the prompt embedding (PaliGemma ties them)."""
        pg = self.paligemma_with_expert.paligemma
        pg.lm_head.weight = pg.model.language_model.embed_tokens.weight

    @property
    def vision(self) -> VisionModel:
        return self.paligemma_with_expert.paligemma.model.vision_tower

    def tower_module(self) -> nn.Module:
        """The module holding the tower stage (``TowerHost``): SigLIP."""
        return self.vision.vision_model

    @property
    def projector(self) -> Projector:
        return self.paligemma_with_expert.paligemma.model.multi_modal_projector

    @property
    def prefix_lm(self) -> PrefixGemma:
        return self.paligemma_with_expert.paligemma.model.language_model

    @property
    def expert(self) -> ExpertGemma:
        return self.paligemma_with_expert.gemma_expert.model

    @property
    def graph_backbone(self) -> PrefixGemma:
        """The layer stack ``team_vla.compile`` compiles runs of (``span_function``)."""
        return self.prefix_lm

    @property
    def num_backbone_layers(self) -> int:
        """Prefix layers (what ``Compressor.check_model`` and ``team_vla.compress`` check)."""
        return self.config.vlm.depth

    @property
    def dtype(self) -> torch.dtype:
        return self.prefix_lm.embed_tokens.weight.dtype

    @property
    def device(self) -> torch.device:
        return self.prefix_lm.embed_tokens.weight.device

    def sequence_width(self, prompt_tokens: int | None = None) -> int:
        """Prefix width with every camera slot valid and ``prompt_tokens`` live prompt slots
        (default all ``max_token_len``): the top of :func:`team_vla.compress.buckets.default_buckets`
        (with masked slots dropped a prefix is narrower)."""
        cfg = self.config
        n = cfg.max_token_len if prompt_tokens is None else prompt_tokens
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= cfg.max_token_len:
            raise ValueError(f"prompt_tokens must be None or an integer in [1, {cfg.max_token_len}], got {prompt_tokens!r}")
        return cfg.num_views * cfg.vision.num_patches + n

    def team_preset(self, name: str, **overrides: Any) -> TeamConfig:
        """TEAM's LIBERO preset ``name`` for this model: the merge at the middle prefix layer."""
        return team_preset(name, self.num_backbone_layers, **overrides)

    def apply_dtype(self, dtype: torch.dtype) -> "Pi0":
        """openpi's precision policy: ``dtype`` everywhere except :func:`keeps_float32` tensors."""
        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"dtype must be torch.float32 or torch.bfloat16, got {dtype}")
        for name, p in self.named_parameters():
            p.data = p.data.to(torch.float32 if keeps_float32(name) else dtype)
        return self

    # ------------------------------------------------------------------ construction
    @classmethod
    def random(
        cls,
        config: Pi0Config,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        fast: bool | None = None,
    ) -> "Pi0":
        """Deterministic random weights: the golden recipe (``seed=0`` equals a recipe checkpoint).

        ``fast=True`` (the default above 3e8 parameters) tiles one pool of normal samples with
        the recipe's scales: seconds for the 3.5 B model, good for timing only.
        """
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        with torch.device("meta"):
            model = cls(config)
        model.apply_dtype(dtype)
        model = model.to_empty(device=torch.device(device))
        model.tie_weights()
        n = sum(p.numel() for p in model.parameters())
        use_fast = n > _FAST_INIT_THRESHOLD if fast is None else fast
        pool = normal_pool(seed, torch.device(device)) if use_fast else None
        with torch.no_grad():
            for name, p in model.named_parameters():
                if pool is None:
                    p.copy_(recipe_tensor(name, p.shape, seed))
                else:
                    fill_from_pool(p, name, pool)
        model.eval().requires_grad_(False)
        model.norm_stats = NormStats.from_openpi(synthetic_norm_stats(), "quantile" if config.is_pi05 else "zscore")
        if config.vlm.vocab_size > 109:
            model.tokenizer = SyntheticTokenizer(config.vlm.vocab_size, config.max_token_len)
        return model

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        config: Pi0Config | None = None,
        dtype: torch.dtype = torch.bfloat16,
        device: str | torch.device = "cpu",
        tokenizer: str | Path | None = None,
        asset_id: str | None = None,
        delta_actions: bool | None = None,
        state_in_prompt: bool | None = None,
        prompt_state_dims: int | None = None,
    ) -> "Pi0":
        """Load an openpi PyTorch, LeRobot or team-vla folder strictly and read-only.

        ``config`` overrides what the folder says (needed for non-released sizes). The
        tokenizer is ``tokenizer`` or ``<folder>/tokenizer.model``; without one (and without
        norm stats) the model loads and :meth:`predict_action` says what is missing.
        The checkpoint's conventions (:mod:`.conventions`) are read from the folder;
        ``delta_actions`` / ``state_in_prompt`` / ``prompt_state_dims`` override them (an
        openpi folder says nothing: pi0_libero / pi05_libero defaults, with one warning when
        the folder is not marked as LIBERO).
        """
        from team_vla.models.pi0 import checkpoint as ckpt

        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"dtype must be torch.float32 or torch.bfloat16, got {dtype}")
        folder = ckpt.inspect_folder(path)
        if config is not None and not isinstance(config, Pi0Config):
            raise ValueError(f"config must be a Pi0Config or None, got {type(config).__name__}")
        cfg = config if config is not None else ckpt.config_from_folder(folder)
        overrides = {k: v for k, v in (("delta_actions", delta_actions), ("state_in_prompt", state_in_prompt),
                                        ("prompt_state_dims", prompt_state_dims)) if v is not None}
        conventions = ckpt.conventions_from_folder(folder, cfg).with_overrides(overrides)
        with torch.device("meta"):
            model = cls(cfg)
        model.checkpoint_fixes = ckpt.load_state(model, folder, dtype, torch.device(device))
        model.conventions, model.convention_overrides = conventions, overrides
        conventions.warn_assumptions(str(folder.folder))
        model.tie_weights()
        model.eval().requires_grad_(False)
        stats = ckpt.read_norm_stats(folder, cfg, asset_id)
        model.norm_stats = stats if stats is not None else {}
        if stats is None:
            model._norm_stats_error = (
                f"{folder.folder} has no norm stats (openpi: assets/<asset_id>/norm_stats.json, which openpi's "
                "converter does not copy, #638; LeRobot: policy_preprocessor_step_*_normalizer_processor.safetensors)"
            )
        tok = Path(tokenizer) if tokenizer is not None else folder.folder / "tokenizer.model"
        if tok.is_file() or tokenizer is not None:
            model.tokenizer = Pi0Tokenizer(tok, cfg.max_token_len)
            if model.tokenizer.vocab_size > cfg.vlm.vocab_size:
                raise ValueError(f"tokenizer {tok} has {model.tokenizer.vocab_size} ids, the model only {cfg.vlm.vocab_size}")
        else:
            model._tokenizer_error = (
                f"{folder.folder} has no tokenizer.model: pass tokenizer=FILE (--tokenizer FILE), PaliGemma's "
                "SentencePiece model (gs://big_vision/paligemma_tokenizer.model)"
            )
        return model

    def save_pretrained(self, folder: str | Path, kind: str = "team_vla", tokenizer: str | Path | None = None) -> Path:
        """Write this model (and its norm stats) as a folder :meth:`from_pretrained` reads."""
        from team_vla.models.pi0 import checkpoint as ckpt

        stats = None
        if isinstance(self.norm_stats, NormStats):
            ns = self.norm_stats
            stats = {"norm_stats": {"state": {k: v.tolist() for k, v in ns.state.items()},
                                    "actions": {k: v.tolist() for k, v in ns.actions.items()}}}
        return ckpt.save_folder(self, folder, kind, stats, tokenizer)

    # ------------------------------------------------------------------ prefix
    def embed_images(
        self, images: Tensor, image_masks: Tensor | None = None, kept_views: list[int] | None = None
    ) -> Tensor:
        """(B, V, 3, S, S) -> (B, V, P, width) image tokens (projector output, not scaled).

        With ``image_masks``, SigLIP runs only on the valid views (per-image, so exact) and the
        masked views' tokens are zeros: nobody may attend to them. ``kept_views``: the valid
        views' flat indices ``b * V + v`` as host ints (the caller read them from its host
        masks), so selecting them reads nothing from the device; None reads the masks.
        """
        b, v = images.shape[:2]
        flat = images.reshape(b * v, *images.shape[2:])
        width = self.config.vlm.width
        p = self.config.vision.num_patches
        if image_masks is None:
            return self.run_graph("vision", self.image_tokens, flat).reshape(b, v, p, width)
        if kept_views is None:
            kept_views = image_masks.reshape(-1).nonzero().flatten().tolist()
        out = torch.zeros(b * v, p, width, dtype=self.projector.linear.weight.dtype, device=images.device)
        if kept_views:
            index = torch.tensor(kept_views, dtype=torch.long, device=images.device)
            out.index_copy_(0, index, self.run_graph("vision", self.image_tokens, flat.index_select(0, index)))
        return out.reshape(b, v, p, width)

    def image_tokens(self, images: Tensor) -> Tensor:
        """(N, 3, S, S) -> (N, P, width): SigLIP and the projector (one compiled graph)."""
        return self.projector(self.vision(images))

    def _check_inputs(
        self, images: Tensor, image_masks: Tensor, tokens: Tensor, token_masks: Tensor, state: Tensor
    ) -> None:
        cfg = self.config
        s = cfg.vision.image_size
        if images.dim() != 5 or tuple(images.shape[2:]) != (3, s, s):
            raise ValueError(f"images must be (B, V, 3, {s}, {s}) in [-1, 1], got {tuple(images.shape)}")
        if not images.is_floating_point():
            raise ValueError(f"images must be floating point in [-1, 1] (uint8 / 255 * 2 - 1), got {images.dtype}")
        b, v = images.shape[:2]
        if v != cfg.num_views:
            raise ValueError(f"images must have {cfg.num_views} views (camera slots), got {v}")
        lo, hi = float(images.min()), float(images.max())
        if lo < -1.0001 or hi > 1.0001:
            raise ValueError(f"images must be in [-1, 1], got values in [{lo:.4g}, {hi:.4g}]")
        if tuple(image_masks.shape) != (b, v) or image_masks.dtype != torch.bool:
            raise ValueError(f"image_masks must be bool (B={b}, V={v}), got {image_masks.dtype} {tuple(image_masks.shape)}")
        if tokens.dim() != 2 or tokens.shape[0] != b or tokens.dtype not in (torch.int32, torch.int64):
            raise ValueError(f"tokens must be integer (B={b}, L), got {tokens.dtype} {tuple(tokens.shape)}")
        if tuple(token_masks.shape) != tuple(tokens.shape) or token_masks.dtype != torch.bool:
            raise ValueError(
                f"token_masks must be bool {tuple(tokens.shape)}, got {token_masks.dtype} {tuple(token_masks.shape)}"
            )
        vocab = cfg.vlm.vocab_size
        if tokens.numel() and (int(tokens.min()) < 0 or int(tokens.max()) >= vocab):
            raise ValueError(f"tokens must be ids in [0, {vocab}), got [{int(tokens.min())}, {int(tokens.max())}]")
        empty = (~(image_masks.any(1) | token_masks.any(1))).nonzero().flatten().tolist()
        if empty:
            raise ValueError(f"sample(s) {empty} have no valid image and no valid token")
        if tuple(state.shape) != (b, cfg.action_dim):
            raise ValueError(f"state must be (B={b}, action_dim={cfg.action_dim}) (zero-padded), got {tuple(state.shape)}")

    def embed_prefix(
        self,
        images: Tensor,
        image_masks: Tensor,
        tokens: Tensor,
        token_masks: Tensor,
        instruction_mask: Tensor | None = None,
        drop_masked_slots: bool | None = None,
    ) -> tuple[SequenceState, TokenLayout, Tensor]:
        """The layer-0 input as a sequence state, the full layout, and the image tokens."""
        cfg = self.config
        drop = cfg.drop_masked_slots if drop_masked_slots is None else drop_masked_slots
        dev = self.device
        # the layout is read from the caller's masks and ids (host tensors from the processor:
        # no device read on a GPU), then copied over once
        layout = prefix_layout(image_masks, tokens, token_masks, cfg.vision.grid, instruction_mask, device=dev)
        kept_views = [i for i, ok in enumerate(image_masks.reshape(-1).tolist()) if ok]  # host ints
        images = images.to(dev)
        image_masks, tokens, token_masks = image_masks.to(dev), tokens.to(dev).long(), token_masks.to(dev)
        img = self.embed_images(images, image_masks if drop else None, kept_views=kept_views)
        b, v, p, width = img.shape
        text = self.prefix_lm.embed_tokens(tokens)
        text = text * math.sqrt(text.shape[-1])
        hidden = torch.cat([img.reshape(b, v * p, width).to(text.dtype), text], dim=1)
        positions = prefix_position_ids(image_masks, token_masks, p)
        buckets = self.buckets if self._compressor.pads_to_buckets else None
        padded = replace(layout, buckets=buckets)  # the prefix and every shortened one padded to a bucket
        state = SequenceState(hidden, positions, padded, extras={"images": images, "image_masks": image_masks})
        if drop:
            # Exact: these slots are keys nobody may attend to, and positions are kept.
            state = state.select(layout.valid)
        else:
            state = state.padded_to(padded.bucket_width(padded.seq_len))
        return state, layout, img

    def run_prefix(
        self,
        images: Tensor,
        image_masks: Tensor,
        tokens: Tensor,
        token_masks: Tensor,
        instruction_mask: Tensor | None = None,
        drop_masked_slots: bool | None = None,
        need_hidden: bool = False,
    ) -> PrefixCache:
        """SigLIP, projector and the prefix Gemma loop (with the compressor): the K/V cache."""
        timing = CompressionStats()
        dev = self.device
        with Timer(timing, "vision", dev):
            state, full_layout, img = self.embed_prefix(
                images, image_masks, tokens, token_masks, instruction_mask, drop_masked_slots
            )
        unknown = instruction_mask is None and getattr(self._compressor, "needs_instruction_roles", False)
        if unknown and 0 in (full_layout.host.count(Role.INSTRUCTION) if full_layout.host is not None
                             else full_layout.count(Role.INSTRUCTION).tolist()):
            raise ValueError(
                f"method {self._compressor.name!r} reads the task text, but some prompt has no instruction "
                "tokens: pass instruction_mask (B, L) bool, True on the task-text tokens"
            )
        with Timer(timing, "prefix", dev):
            out, kv = self.prefix_lm(
                state, self._compressor, need_hidden=need_hidden, layer_stats=timing if self.profile_layers else None
            )
        stats = self._compressor.stats
        stats.take_timings(timing)  # CUDA events stay pending: no wait inside the forward
        self.last_stats = stats
        suffix_start = full_layout.valid.sum(dim=1)
        return PrefixCache(kv, suffix_start, out.layout, full_layout, img, out.hidden if need_hidden else None)

    # ------------------------------------------------------------------ suffix
    def embed_suffix(self, state: Tensor, x_t: Tensor, t: Tensor) -> tuple[Tensor, Tensor | None]:
        """Expert input (B, Ls, width) and the adaRMS condition (pi0.5) for noisy actions at time t."""
        e = self.config.expert.width
        time_emb = sinusoidal_time_embedding(t, e)
        action_emb = self.action_in_proj(x_t.to(self.action_in_proj.weight.dtype))
        if self.config.is_pi05:
            cond = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(time_emb))))
            return action_emb, cond
        state_emb = self.state_proj(state.to(self.state_proj.weight.dtype))[:, None, :]
        fused = torch.cat([action_emb, time_emb[:, None, :].expand_as(action_emb)], dim=2)
        fused = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(fused)))
        return torch.cat([state_emb, fused], dim=1), None

    def suffix_mask(self, batch: int) -> Tensor:
        """(B, Ls, Ls) bool: pi0's state token sees itself, actions see state and all actions."""
        cfg = self.config
        ar = torch.zeros(cfg.suffix_len, dtype=torch.long, device=self.device)
        ar[0] = 1
        if not cfg.is_pi05:
            ar[1] = 1
        c = ar.cumsum(0)
        return (c[None, :] <= c[:, None]).expand(batch, -1, -1)

    def denoise_step(self, cache: PrefixCache, state: Tensor, x_t: Tensor, t: Tensor) -> Tensor:
        """Velocity ``v_t`` (B, H, action_dim) float32 of noisy actions ``x_t`` at times ``t`` (B,)."""
        cfg = self.config
        b = x_t.shape[0]
        embs, cond = self.embed_suffix(state, x_t, t)
        positions = cache.suffix_start[:, None] + torch.arange(cfg.suffix_len, device=self.device)[None, :]
        out = self.expert(embs, positions, self.suffix_mask(b), cache.kv, cond)
        return self.action_out_proj(out[:, -cfg.action_horizon :].to(torch.float32))

    def predict_action(
        self,
        frames: Sequence[Any],
        instruction: str | Sequence[str],
        state: Any,
        rotate: bool = True,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
    ) -> np.ndarray:
        """LIBERO actions (H, 7) float64 (or (B, H, 7)) from env frames, task text and raw state.

        Args:
            frames: [agent_view, wrist_view] uint8 H x W x 3 as the env renders them (rotated
                180 degrees here unless ``rotate=False``; resized with padding to 224); a
                batch: a list of such lists. Missing camera slots are masked.
            instruction: the task text (str) or one per sample.
            state: raw ``(8,)`` or ``(B, 8)``: eef pos, axis-angle, gripper qpos.
            noise: (B, H, action_dim) the flow's t = 1 sample (a server draws each row from
                its episode's generator, so that a batch gets what single calls would);
                None draws it from ``generator``.
        """
        return _predict_action_impl(self, frames, instruction, state, rotate, generator, noise)

    @torch.inference_mode()
    def sample_actions(
        self,
        images: Tensor,
        image_masks: Tensor,
        tokens: Tensor,
        token_masks: Tensor,
        state: Tensor,
        noise: Tensor | None = None,
        num_steps: int | None = None,
        instruction_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Normalised action chunks (B, H, action_dim), float32, by ``num_steps`` Euler steps.

        Args:
            images: (B, V, 3, S, S) float in [-1, 1] (openpi: ``uint8 / 255 * 2 - 1``).
            image_masks: (B, V) bool, False for an absent camera (LIBERO: the third slot).
            tokens: (B, L) prompt ids (BOS + text + ``"\\n"``, right-padded with 0).
            token_masks: (B, L) bool, True on real tokens.
            state: (B, action_dim) normalised, zero-padded state (pi0.5 ignores it).
            noise: (B, H, action_dim) the t = 1 sample; None draws it from ``generator``.
            num_steps: Euler steps (default ``config.num_steps`` = 10).
            instruction_mask: (B, L) bool, True on the task text (else the pi0 prompt rule).
        """
        cfg = self.config
        steps = cfg.num_steps if num_steps is None else num_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"num_steps must be an integer >= 1, got {steps!r}")
        state = torch.as_tensor(state)
        self._check_inputs(images, image_masks, tokens, token_masks, state)
        b = images.shape[0]
        shape = (b, cfg.action_horizon, cfg.action_dim)
        if noise is None:
            noise = torch.randn(shape, generator=generator, dtype=torch.float32).to(self.device)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise must have shape {shape}, got {tuple(noise.shape)}")
        self.begin_graphs()
        cache = self.run_prefix(images, image_masks, tokens, token_masks, instruction_mask)
        # copies made here are inference tensors like every later x_t: a compiled denoising step
        # then meets one kind of tensor (a caller's ordinary tensor would recompile it)
        state = state.to(self.device, torch.float32, copy=True)
        noise = noise.to(self.device, torch.float32, copy=True)
        with Timer(self._last_stats, "expert", self.device):
            return euler_sample(lambda x, t: self.run_graph("denoise", self.denoise_step, cache, state, x, t),
                                noise, steps, float64_grid=self.conventions.pipeline == "lerobot")

    def forward_tokens(self, **inputs: Any) -> Tensor:
        """:meth:`sample_actions` under the name the Prismatic models' low-level entry has
        (``model.warmup`` runs it on :meth:`warmup_example`)."""
        return self.sample_actions(**inputs)

    def warmup_example(self, batch: int = 1) -> dict[str, Tensor]:
        """``sample_actions`` inputs of a synthetic LIBERO query: gray views in the two first
        camera slots (the others masked), a short task text, zero state and noise."""
        cfg = self.config
        s = cfg.vision.image_size
        masks = torch.zeros(batch, cfg.num_views, dtype=torch.bool)
        masks[:, : min(2, cfg.num_views)] = True
        texts = ["put the bowl on the plate"] * batch
        if self.tokenizer is not None:
            tokens, token_masks, instr = self.tokenizer.encode(texts)
        else:  # BOS, three task ids, the closing newline
            tokens = torch.zeros(batch, cfg.max_token_len, dtype=torch.long)
            ids = torch.tensor([2, 109, 110, 111, 108][: cfg.max_token_len])
            tokens[:, : len(ids)] = ids
            token_masks, instr = tokens != 0, (tokens > 108)
        return {
            "images": torch.zeros(batch, cfg.num_views, 3, s, s), "image_masks": masks, "tokens": tokens,
            "token_masks": token_masks, "state": torch.zeros(batch, cfg.action_dim), "instruction_mask": instr,
            "noise": torch.zeros(batch, cfg.action_horizon, cfg.action_dim),
        }


def _predict_action_impl(
    model: "Pi0",
    frames: Sequence[Any],
    instruction: str | Sequence[str],
    state: Any,
    rotate: bool = True,
    generator: torch.Generator | None = None,
    noise: Tensor | None = None,
) -> np.ndarray:
    cfg = model.config
    if not isinstance(model.norm_stats, NormStats):
        raise FileNotFoundError(f"predict_action needs norm stats: {model._norm_stats_error}")
    if model.tokenizer is None:
        raise FileNotFoundError(f"predict_action needs a tokenizer: {model._tokenizer_error}")
    single = isinstance(instruction, str)
    batch_frames = [list(frames)] if single else [list(f) for f in frames]
    texts = [instruction] if single else list(instruction)
    if len(batch_frames) != len(texts):
        raise ValueError(f"frames has {len(batch_frames)} samples but instruction has {len(texts)}")
    raw = np.asarray(state, dtype=np.float64)
    raw = raw[None] if raw.ndim == 1 else raw
    if raw.shape[0] != len(texts):
        raise ValueError(f"state has {raw.shape[0]} rows for {len(texts)} samples")
    conv = model.conventions
    images, masks = _model_images(cfg, conv, batch_frames, rotate)
    norm = model.norm_stats.normalize_state(raw, cfg.action_dim)
    if conv.state_in_prompt:
        from team_vla.models.pi0.lerobot import state_bins

        bins = state_bins(norm[:, : conv.prompt_state_dims]).tolist()
        tokens, token_masks, instr = model.tokenizer.encode(texts, style="state", bins=bins)
    else:
        tokens, token_masks, instr = model.tokenizer.encode(texts, style="lerobot_pi0" if conv.pipeline == "lerobot" else "openpi")
    norm_state = torch.from_numpy(norm)
    actions = model.sample_actions(images, masks, tokens, token_masks, norm_state, instruction_mask=instr, generator=generator,
                                   noise=noise)
    out = model.norm_stats.unnormalize_actions(actions.float().cpu().numpy())
    if conv.delta_actions:  # deltas back to absolute: openpi's extra_delta_transform, LeRobot's relative actions
        mask = np.asarray(conv.delta_mask)
        if conv.pipeline == "lerobot":  # float32, on the raw state (AbsoluteActionsProcessorStep)
            f32 = np.float32
            out = (out.astype(f32) + raw[:, None, :ACTION_DIM].astype(f32) * mask.astype(f32)).astype(np.float64)
        else:
            out[..., mask] += raw[:, None, :ACTION_DIM][..., mask]
    out = out[..., :ACTION_DIM]
    return out[0] if single else out


def _model_images(
    cfg: Pi0Config, conv: Pi0Conventions, batch_frames: list[list[Any]], rotate: bool
) -> tuple[Tensor, Tensor]:
    """(B, V, 3, S, S) images in [-1, 1] and (B, V) masks: slot i shows frame ``conv.camera_frames[i]``."""
    s = cfg.vision.image_size
    images = torch.full((len(batch_frames), cfg.num_views, 3, s, s), -1.0)
    masks = torch.zeros(len(batch_frames), cfg.num_views, dtype=torch.bool)
    for b, views in enumerate(batch_frames):
        if not 1 <= len(views) <= cfg.num_views:
            raise ValueError(f"sample {b} has {len(views)} camera frames; pi0 takes 1 to {cfg.num_views} (LIBERO: agent, wrist)")
        for slot, index in enumerate(conv.camera_frames):
            if index is None or index >= len(views):
                continue  # an empty camera: -1 image, masked
            if conv.pipeline == "lerobot":
                from team_vla.models.pi0.lerobot import frame_to_model_image

                images[b, slot] = frame_to_model_image(views[index], s, conv.resize_pad, rotate)
            else:
                img = libero_frame(views[index], s, rotate)
                images[b, slot] = torch.from_numpy(img).permute(2, 0, 1).float() / 255.0 * 2.0 - 1.0
            masks[b, slot] = True
    return images, masks


def euler_sample(velocity: Any, noise: Tensor, num_steps: int, float64_grid: bool = False) -> Tensor:
    """openpi's loop: ``t = 1``, ``dt = -1/n`` in float32, ``x += dt * v`` while ``t >= -dt/2``.

    ``float64_grid``: LeRobot's loop, ``t = 1 + k * dt`` computed in float64 for k < n, then
    cast to float32 (``0.80000001`` where openpi's accumulated time is ``0.79999995``).
    """
    if float64_grid:
        x, step = noise, -1.0 / num_steps
        for k in range(num_steps):
            t64 = torch.tensor(1.0 + k * step, dtype=torch.float32, device=noise.device)
            x = x + step * velocity(x, t64.expand(noise.shape[0]))
        return x
    # The times are openpi's float32 accumulation, computed on the host (numpy float32 rounds
    # as torch's does): the loop condition then reads nothing from the device.
    dt32 = np.float32(-1.0 / num_steps)
    times, t32 = [], np.float32(1.0)
    while t32 >= -dt32 / np.float32(2):
        times.append(float(t32))
        t32 = np.float32(t32 + dt32)
    dt = torch.full((), float(dt32), dtype=torch.float32, device=noise.device)
    x = noise
    b = noise.shape[0]
    for t in times:  # a fill on the device per step, as t + dt was: no copy, no read
        x = x + dt * velocity(x, torch.full((), t, dtype=torch.float32, device=noise.device).expand(b))
    return x

