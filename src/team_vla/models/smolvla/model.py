"""SmolVLA as one ``nn.Module``: the SmolVLM2 prefix on the compressor contract, then flow matching.

* :meth:`SmolVLA.sample_actions`: model tensors in (512 px images in [-1, 1], masks, prompt
  ids, normalised padded state), the raw normalised chunk ``(B, chunk_size, max_action_dim)``
  out, as LeRobot's ``VLAFlowMatching.sample_actions``.
* :meth:`SmolVLA.predict_action`: raw env frames, task text and the 8-d LIBERO state in,
  un-normalised actions ``(chunk_size, action_dim)`` out: LeRobot's pre-processor, the
  model and its post-processor (:mod:`.processor`).

Parameter names equal LeRobot's state_dict (``model.vlm_with_expert.vlm.model.vision_model.*``,
``...text_model.*``, ``model.vlm_with_expert.lm_expert.*``, ``model.state_proj``, ...), so a
LeRobot ``model.safetensors`` loads without renaming.

The prefix ``[camera 1 (64) | ... | text | state (1)]`` runs once per chunk through the kept
text layers as an explicit layer loop calling ``self.compressor`` (identity by default);
each of the 10 Euler steps runs only the expert over whatever K/V each prefix layer ended
with. RoPE positions are LeRobot's ``cumsum(pad) - 1`` of the full prefix and are never
renumbered, so dropping or merging tokens changes which keys exist, not where the others
are; the suffix starts after the full prefix's valid count.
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
from team_vla.compress.layout import Role, Segment, TokenLayout
from team_vla.config import TeamConfig
from team_vla.models.fast_fill import fill_from_pool, normal_pool
from team_vla.models.pi0.gemma import PrefixKV
from team_vla.models.pi0.model import euler_sample, sinusoidal_time_embedding
from team_vla.models.recipe import recipe_tensor
from team_vla.models.smolvla.config import SmolVLAConfig
from team_vla.models.smolvla.llama import CrossKV, ExpertLlama, PrefixLlama
from team_vla.models.smolvla.presets import team_preset
from team_vla.models.smolvla.processor import NormStats, SyntheticTokenizer, frame_to_model_image, synthetic_norm_stats
from team_vla.models.smolvla.vision import Connector, SmolVisionTower

__all__ = ["SmolVLA", "SmolPrefixCache", "prefix_layout"]

_FAST_INIT_THRESHOLD = 300_000_000


# ---------------------------------------------------------------------- module tree (LeRobot's names)
class _VLMInner(nn.Module):
    def __init__(self, config: SmolVLAConfig) -> None:
        super().__init__()
        self.vision_model = SmolVisionTower(config.vision)
        self.connector = Connector(config.vision.hidden_size, config.scale_factor, config.text.width)
        self.text_model = PrefixLlama(config.text, config.num_vlm_layers, config.rope_theta)


class _VLM(nn.Module):
    def __init__(self, config: SmolVLAConfig) -> None:
        super().__init__()
        self.model = _VLMInner(config)
        self.lm_head = nn.Linear(config.text.width, config.text.vocab_size, bias=False)  # in the checkpoint, unused


class _VLMWithExpert(nn.Module):
    def __init__(self, config: SmolVLAConfig) -> None:
        super().__init__()
        self.vlm = _VLM(config)
        self.lm_expert = ExpertLlama(config.expert, config.text, config.self_attn_every_n_layers, config.rope_theta)


class _FlowMatching(nn.Module):
    def __init__(self, config: SmolVLAConfig) -> None:
        super().__init__()
        w, e = config.text.width, config.expert_width
        self.vlm_with_expert = _VLMWithExpert(config)
        self.state_proj = nn.Linear(config.max_state_dim, w)
        self.action_in_proj = nn.Linear(config.max_action_dim, e)
        self.action_out_proj = nn.Linear(e, config.max_action_dim)
        self.action_time_mlp_in = nn.Linear(2 * e, e)
        self.action_time_mlp_out = nn.Linear(e, e)


def prefix_layout(
    image_masks: Tensor, tokens: Tensor, token_masks: Tensor, instruction_mask: Tensor | None, grid: int
) -> TokenLayout:
    """Layout of the full prefix ``[views (grid^2 each) | text | state]``: valid views are
    ``VISUAL`` (numbered among the sample's valid views), masked views and text padding
    ``PAD``, task-text tokens ``INSTRUCTION``, the closing newline ``TEMPLATE`` (every valid
    text token is ``INSTRUCTION`` when no mask is given), the state token ``PROPRIO``."""
    p = grid * grid
    rows: list[list[Segment]] = []
    ims, tms = image_masks.tolist(), token_masks.tolist()
    ins = instruction_mask.tolist() if instruction_mask is not None else None
    for b in range(tokens.shape[0]):
        segs: list[Segment] = []
        view = 0
        for ok in ims[b]:
            segs.append(Segment(Role.VISUAL, p, view=view) if ok else Segment(Role.PAD, p))
            view += int(bool(ok))
        for j, ok in enumerate(tms[b]):
            role = Role.PAD if not ok else (Role.INSTRUCTION if ins is None or ins[b][j] else Role.TEMPLATE)
            segs.append(Segment(role, 1))
        segs.append(Segment(Role.PROPRIO, 1))
        rows.append(segs)
    return TokenLayout.from_segments(rows, grid, device=tokens.device)


@dataclass
class SmolPrefixCache:
    """The prefix's result that every denoising step reads."""

    kv: list[PrefixKV]  # one per prefix layer, after any compression
    cross: list[CrossKV | None]  # the expert's cross-attention K/V (None at self-attention layers)
    suffix_start: Tensor  # (B,) valid count of the full prefix (first action position)
    layout: TokenLayout  # after the last layer
    full_layout: TokenLayout
    image_tokens: Tensor  # (B, V, 64, width) connector output (unscaled; zeros for masked views)
    hidden: Tensor | None  # final-norm prefix hidden states (only with need_hidden)


class SmolVLA(CompressorHost, TowerHost, nn.Module):
    """The clean-room SmolVLA policy (LeRobot 0.6.1's inference pipeline)."""

    def __init__(self, config: SmolVLAConfig) -> None:
        super().__init__()
        if not isinstance(config, SmolVLAConfig):
            raise ValueError(f"config must be a SmolVLAConfig, got {type(config).__name__}")
        self.config = config
        self.model = _FlowMatching(config)
        self._compressor: Compressor = Compressor()
        self.last_stats: CompressionStats = CompressionStats()
        self.profile_layers = False
        self.norm_stats: NormStats | None = None
        self._norm_stats_error = "no norm stats attached"
        self.tokenizer: Any = None
        self._tokenizer_error = "no tokenizer attached"

    # ------------------------------------------------------------------ parts
    @property
    def vision(self) -> SmolVisionTower:
        return self.model.vlm_with_expert.vlm.model.vision_model

    def tower_module(self) -> nn.Module:
        """The module holding the tower stage (``TowerHost``): SigLIP."""
        return self.vision

    @property
    def connector(self) -> Connector:
        return self.model.vlm_with_expert.vlm.model.connector

    @property
    def prefix_lm(self) -> PrefixLlama:
        return self.model.vlm_with_expert.vlm.model.text_model

    @property
    def expert(self) -> ExpertLlama:
        return self.model.vlm_with_expert.lm_expert

    @property
    def graph_backbone(self) -> PrefixLlama:
        """The layer stack ``team_vla.compile`` compiles runs of (``span_function``)."""
        return self.prefix_lm

    @property
    def num_backbone_layers(self) -> int:
        return self.config.num_vlm_layers

    @property
    def dtype(self) -> torch.dtype:
        return self.prefix_lm.embed_tokens.weight.dtype

    @property
    def device(self) -> torch.device:
        return self.prefix_lm.embed_tokens.weight.device

    def sequence_width(self, prompt_tokens: int | None = None) -> int:
        """Prefix width with every camera valid and ``prompt_tokens`` text tokens (default
        ``tokenizer_max_length``), plus the state token."""
        cfg = self.config
        n = cfg.tokenizer_max_length if prompt_tokens is None else prompt_tokens
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= cfg.tokenizer_max_length:
            raise ValueError(f"prompt_tokens must be None or an integer in [1, {cfg.tokenizer_max_length}], got {prompt_tokens!r}")
        return len(self.config.cameras) * cfg.tokens_per_camera + n + 1

    def team_preset(self, name: str, **overrides: Any) -> TeamConfig:
        """TEAM's LIBERO preset ``name`` for SmolVLA (``docs/method.md``, "TEAM on SmolVLA")."""
        return team_preset(name, self.num_backbone_layers, len(self.config.cameras) * self.config.tokens_per_camera,
                           **overrides)

    # ------------------------------------------------------------------ construction
    @classmethod
    def random(
        cls, config: SmolVLAConfig | None = None, seed: int = 0, device: str | torch.device = "cpu", fast: bool | None = None,
    ) -> "SmolVLA":
        """Deterministic random float32 weights: the golden crc32 recipe on LeRobot's names
        (``seed=0`` equals the golden checkpoints); ``fast`` (default above 3e8 parameters) tiles
        one pool of normal samples with the recipe's scales (for timing only)."""
        config = SmolVLAConfig.tiny() if config is None else config
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        with torch.device("meta"):
            model = cls(config)
        model = model.to_empty(device=torch.device(device))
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
        model.norm_stats = synthetic_norm_stats(config.state_dim, config.action_dim)
        model.tokenizer = SyntheticTokenizer(config.text.vocab_size, config.tokenizer_max_length, config.pad_language_to)
        return model

    @classmethod
    def from_pretrained(
        cls, path: str | Path, vlm_config: str | Path | dict[str, Any] | None = None, tokenizer: str | Path | None = None,
        device: str | torch.device = "cpu", **changes: Any,
    ) -> "SmolVLA":
        """Load a LeRobot SmolVLA folder (``save_pretrained``'s layout) strictly and read-only.

        ``vlm_config``: the VLM's HF ``config.json`` (path or dict); a LeRobot folder does not
        hold it (LeRobot reads it from the hub), so it defaults to SmolVLM2-500M's geometry
        built in code. ``tokenizer``: SmolVLM2's ``tokenizer.json`` (or a folder with one);
        default ``<folder>/tokenizer.json`` when present. ``changes`` override config fields
        (e.g. ``n_action_steps``). Float32 (the goldens' precision)."""
        from team_vla.models.smolvla import checkpoint as ckpt

        return ckpt.load_folder(cls, path, vlm_config, tokenizer, torch.device(device), changes)

    def save_pretrained(self, folder: str | Path) -> Path:
        """Write LeRobot's layout (``config.json``, ``model.safetensors``, both processor JSONs
        and their statistics) so that :meth:`from_pretrained` (and LeRobot) read it."""
        from team_vla.models.smolvla import checkpoint as ckpt

        return ckpt.save_folder(self, folder)

    # ------------------------------------------------------------------ prefix
    def embed_images(self, images: Tensor, image_masks: Tensor) -> Tensor:
        """(B, V, 3, S, S) -> (B, V, 64, width) connector outputs; masked views are not run
        (zeros: their tokens are dropped or masked keys)."""
        b, v = images.shape[:2]
        flat = images.reshape(b * v, *images.shape[2:])
        valid = image_masks.reshape(-1).to(torch.bool)
        out = torch.zeros(b * v, self.config.tokens_per_camera, self.config.text.width, dtype=self.dtype, device=self.device)
        if bool(valid.all()):
            out = self.run_graph("vision", self.image_tokens, flat.to(self.dtype))
        elif bool(valid.any()):
            out[valid] = self.run_graph("vision", self.image_tokens, flat[valid].to(self.dtype))
        return out.reshape(b, v, self.config.tokens_per_camera, -1)

    def image_tokens(self, images: Tensor) -> Tensor:
        """(N, 3, S, S) -> (N, 64, width): the tower and the connector (one compiled graph)."""
        return self.connector(self.vision(images))

    def _check_inputs(self, images: Tensor, image_masks: Tensor, tokens: Tensor, token_masks: Tensor, state: Tensor) -> None:
        cfg = self.config
        s = cfg.vision.image_size
        if images.dim() != 5 or tuple(images.shape[1:]) != (cfg.num_views, 3, s, s):
            raise ValueError(f"images must be (B, {cfg.num_views}, 3, {s}, {s}), got {tuple(images.shape)}")
        b = images.shape[0]
        if tuple(image_masks.shape) != (b, cfg.num_views):
            raise ValueError(f"image_masks must be (B={b}, {cfg.num_views}), got {tuple(image_masks.shape)}")
        if tokens.dim() != 2 or tokens.shape[0] != b or tuple(token_masks.shape) != tuple(tokens.shape):
            raise ValueError(f"tokens and token_masks must both be (B={b}, L), got {tuple(tokens.shape)} / {tuple(token_masks.shape)}")
        if not 1 <= tokens.shape[1] <= cfg.tokenizer_max_length:
            raise ValueError(f"tokens must have 1 to {cfg.tokenizer_max_length} columns, got {tokens.shape[1]}")
        if tokens.numel() and (int(tokens.min()) < 0 or int(tokens.max()) >= cfg.text.vocab_size):
            raise ValueError(f"token ids must be in [0, {cfg.text.vocab_size}), got [{int(tokens.min())}, {int(tokens.max())}]")
        if not bool(image_masks.to(torch.bool).any(dim=1).all()):
            raise ValueError("every sample needs at least one valid camera (image_masks all False)")
        if tuple(state.shape) != (b, cfg.max_state_dim):
            raise ValueError(f"state must be (B={b}, max_state_dim={cfg.max_state_dim}) (zero-padded), got {tuple(state.shape)}")

    def embed_prefix(
        self, images: Tensor, image_masks: Tensor, tokens: Tensor, token_masks: Tensor, state: Tensor,
        instruction_mask: Tensor | None = None, drop_masked_slots: bool | None = None,
    ) -> tuple[SequenceState, TokenLayout, Tensor, Tensor]:
        """The layer-0 input as a sequence state, the full layout, the image tokens and the
        (B, S) full-prefix embeddings ``[img * sqrt(w) | embed(ids) * sqrt(w) | state_proj(state)]``."""
        cfg = self.config
        drop = cfg.drop_masked_slots if drop_masked_slots is None else drop_masked_slots
        dev = self.device
        images, image_masks = images.to(dev), image_masks.to(dev).to(torch.bool)
        tokens, token_masks = tokens.to(dev).long(), token_masks.to(dev).to(torch.bool)
        img = self.embed_images(images, image_masks)
        b, v, p, width = img.shape
        scale = math.sqrt(width)
        text = self.prefix_lm.embed_tokens(tokens) * scale
        state_emb = self.model.state_proj(state.to(dev, self.model.state_proj.weight.dtype))[:, None, :]
        hidden = torch.cat([img.reshape(b, v * p, width) * scale, text, state_emb.to(text.dtype)], dim=1)
        layout = prefix_layout(image_masks, tokens, token_masks, instruction_mask, cfg.grid)
        pad = torch.cat([image_masks.repeat_interleave(p, dim=1), token_masks, token_masks.new_ones(b, 1)], dim=1).long()
        positions = torch.cumsum(pad, dim=1) - 1
        buckets = self.buckets if self._compressor.pads_to_buckets else None
        padded = replace(layout, buckets=buckets)
        seq = SequenceState(hidden, positions, padded, extras={"images": images, "image_masks": image_masks})
        seq = seq.select(layout.valid) if drop else seq.padded_to(padded.bucket_width(padded.seq_len))
        return seq, layout, img, hidden

    def run_prefix(
        self, images: Tensor, image_masks: Tensor, tokens: Tensor, token_masks: Tensor, state: Tensor,
        instruction_mask: Tensor | None = None, drop_masked_slots: bool | None = None, need_hidden: bool = False,
    ) -> SmolPrefixCache:
        """Tower, connector and the prefix loop (with the compressor): the per-layer K/V."""
        timing = CompressionStats()
        dev = self.device
        with Timer(timing, "vision", dev):
            seq, full_layout, img, _ = self.embed_prefix(images, image_masks, tokens, token_masks, state, instruction_mask,
                                                         drop_masked_slots)
        unknown = instruction_mask is None and getattr(self._compressor, "needs_instruction_roles", False)
        if unknown and bool(full_layout.count(Role.INSTRUCTION).eq(0).any()):
            raise ValueError(f"method {self._compressor.name!r} reads the task text, but some prompt has no instruction "
                             "tokens: pass instruction_mask (B, L) bool, True on the task-text tokens")
        with Timer(timing, "prefix", dev):
            out, kv = self.prefix_lm(seq, self._compressor, need_hidden=need_hidden,
                                     layer_stats=timing if self.profile_layers else None)
            cross = self.expert.cross_kv(kv)
        stats = self._compressor.stats
        stats.take_timings(timing)  # CUDA events stay pending: no wait inside the forward
        self.last_stats = stats
        return SmolPrefixCache(kv, cross, full_layout.valid.sum(dim=1), out.layout, full_layout, img,
                               out.hidden if need_hidden else None)

    # ------------------------------------------------------------------ suffix
    def embed_suffix(self, x_t: Tensor, t: Tensor) -> Tensor:
        """Expert input (B, chunk, e): ``mlp_out(silu(mlp_in([action_in(x_t) | time_emb(t)])))``."""
        cfg, m = self.config, self.model
        action = m.action_in_proj(x_t.to(m.action_in_proj.weight.dtype))
        time = sinusoidal_time_embedding(t, cfg.expert_width, cfg.min_period, cfg.max_period).to(action.dtype)
        fused = torch.cat([action, time[:, None, :].expand_as(action)], dim=2)
        return m.action_time_mlp_out(F.silu(m.action_time_mlp_in(fused)))

    def denoise_step(self, cache: SmolPrefixCache, x_t: Tensor, t: Tensor) -> Tensor:
        """Velocity (B, chunk, max_action_dim) float32 of noisy actions ``x_t`` at times ``t`` (B,)."""
        n = self.config.chunk_size
        positions = cache.suffix_start[:, None] + torch.arange(n, device=self.device)[None, :]
        out = self.expert(self.embed_suffix(x_t, t), positions, cache.kv, cache.cross)
        return self.model.action_out_proj(out[:, -n:].to(torch.float32))

    @torch.inference_mode()
    def sample_actions(
        self, images: Tensor, image_masks: Tensor, tokens: Tensor, token_masks: Tensor, state: Tensor,
        noise: Tensor | None = None, num_steps: int | None = None, instruction_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Normalised chunks (B, chunk_size, max_action_dim), float32, by ``num_steps`` Euler steps.

        Args:
            images: (B, V, 3, 512, 512) in [-1, 1], V = ``config.num_views`` (cameras in order).
            image_masks: (B, V) bool, False for an empty camera.
            tokens / token_masks: (B, L) ids of ``task + "\\n"`` (no BOS, right-padded) and validity.
            state: (B, max_state_dim) normalised, zero-padded.
            noise: (B, chunk_size, max_action_dim) the t = 1 sample; None draws it from ``generator``.
            instruction_mask: (B, L) bool, True on the task text (else every valid token).
        """
        cfg = self.config
        steps = cfg.num_steps if num_steps is None else num_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"num_steps must be an integer >= 1, got {steps!r}")
        state = torch.as_tensor(state)
        self._check_inputs(images, image_masks, tokens, token_masks, state)
        shape = (images.shape[0], cfg.chunk_size, cfg.max_action_dim)
        if noise is None:
            noise = torch.randn(shape, generator=generator, dtype=torch.float32)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise must have shape {shape}, got {tuple(noise.shape)}")
        self.begin_graphs()
        cache = self.run_prefix(images, image_masks, tokens, token_masks, state, instruction_mask)
        noise = noise.to(self.device, torch.float32, copy=True)
        with Timer(self._last_stats, "expert", self.device):
            return euler_sample(lambda x, t: self.run_graph("denoise", self.denoise_step, cache, x, t), noise, steps,
                                float64_grid=True)

    def forward_tokens(self, **inputs: Any) -> Tensor:
        """:meth:`sample_actions` under the common low-level entry name."""
        return self.sample_actions(**inputs)

    # ------------------------------------------------------------------ the whole pipeline
    def preprocess(
        self, frames: Sequence[Sequence[Any]], tasks: Sequence[str], states: Any, flip: bool = True,
    ) -> dict[str, Tensor]:
        """LeRobot's LIBERO env step + policy pre-processor: ``sample_actions`` inputs.

        ``frames[b]``: the sample's camera frames (uint8 H x W x 3) in ``config.cameras``
        order; missing trailing cameras are dropped as LeRobot drops absent features (up to
        ``empty_cameras`` of them become -1 images with mask 0). ``states``: (B, state_dim).
        """
        cfg = self.config
        if self.norm_stats is None:
            raise FileNotFoundError(f"predict_action needs norm stats: {self._norm_stats_error}")
        if self.tokenizer is None:
            raise FileNotFoundError(f"predict_action needs a tokenizer: {self._tokenizer_error}")
        raw = np.asarray(states, dtype=np.float64)
        if raw.ndim != 2 or raw.shape != (len(tasks), cfg.state_dim):
            raise ValueError(f"state must be ({len(tasks)}, {cfg.state_dim}), got {raw.shape}")
        if len(frames) != len(tasks):
            raise ValueError(f"frames has {len(frames)} samples but there are {len(tasks)} tasks")
        s = cfg.vision.image_size
        images = torch.full((len(tasks), cfg.num_views, 3, s, s), -1.0)
        masks = torch.zeros(len(tasks), cfg.num_views, dtype=torch.bool)
        counts = {len(v) for v in frames}
        if len(counts) != 1 or not 1 <= counts.pop() <= len(cfg.cameras):
            raise ValueError(f"every sample needs the same number of camera frames, 1 to {len(cfg.cameras)} ({cfg.cameras})")
        for b, views in enumerate(frames):
            for i, frame in enumerate(views):
                images[b, i] = frame_to_model_image(frame, s, flip)
                masks[b, i] = True
        tokens, token_masks, instr = self.tokenizer.encode(list(tasks))
        norm = self.norm_stats.normalize_state(raw.astype(np.float32))
        state = torch.zeros(len(tasks), cfg.max_state_dim)
        state[:, : cfg.state_dim] = torch.from_numpy(norm)
        return {"images": images, "image_masks": masks, "tokens": tokens, "token_masks": token_masks, "state": state,
                "instruction_mask": instr}

    def postprocess(self, chunk: Tensor) -> np.ndarray:
        """The post-processor: the first ``action_dim`` values un-normalised, float32 numpy."""
        assert self.norm_stats is not None
        return self.norm_stats.unnormalize_actions(chunk.float().cpu().numpy()[..., : self.config.action_dim])

    def predict_action(
        self, frames: Sequence[Any], instruction: str | Sequence[str], state: Any, flip: bool = True,
        noise: Tensor | None = None, generator: torch.Generator | None = None,
    ) -> np.ndarray:
        """Actions (chunk_size, action_dim) float32 (or (B, chunk_size, action_dim)) from env frames,
        task text and the 8-d state (eef pos, axis-angle, gripper qpos), as ``lerobot-eval`` runs
        the policy; ``frames``: one sample's frames in camera order, or a list of such lists."""
        single = isinstance(instruction, str)
        tasks = [instruction] if single else list(instruction)
        batch_frames = [list(frames)] if single else [list(f) for f in frames]
        raw = np.asarray(state, dtype=np.float64)
        raw = raw[None] if raw.ndim == 1 else raw
        x = self.preprocess(batch_frames, tasks, raw, flip)
        out = self.postprocess(self.sample_actions(**x, noise=noise, generator=generator))
        return out[0] if single else out

    def warmup_example(self, batch: int = 1) -> dict[str, Tensor]:
        """``sample_actions`` inputs of a synthetic query (gray cameras, a short task, zero state)."""
        cfg = self.config
        s = cfg.vision.image_size
        tok = self.tokenizer or SyntheticTokenizer(cfg.text.vocab_size, cfg.tokenizer_max_length, cfg.pad_language_to)
        tokens, token_masks, instr = tok.encode(["put the bowl on the plate"] * batch)
        return {"images": torch.zeros(batch, cfg.num_views, 3, s, s), "image_masks": torch.ones(batch, cfg.num_views, dtype=torch.bool),
                "tokens": tokens, "token_masks": token_masks, "state": torch.zeros(batch, cfg.max_state_dim),
                "instruction_mask": instr, "noise": torch.zeros(batch, cfg.chunk_size, cfg.max_action_dim)}
