"""The original OpenVLA (7 autoregressive action tokens) as one ``nn.Module``.

It shares OpenVLA-OFT's parts: the fused DINOv2 + SigLIP towers, the projector, the Llama
decoder layers (run causally), the prompt splitting, the processor, the statistics and the
strict checkpoint loader. What is its own: the LM head, the prefill layout (one image, no
proprio), greedy decoding with a KV cache (:mod:`.generate`) and the de-tokenisation
(:mod:`.tokens`). Module names equal the official checkpoint names
(``language_model.lm_head.weight`` included).

* :meth:`OpenVLA.forward_tokens`: ``input_ids`` + ``pixel_values`` in, generated ids, each
  step's logits and hidden states, bins and normalised actions out.
* :meth:`OpenVLA.predict_action`: one raw uint8 agent-view frame and the task text in, the
  un-normalised (7,) action out (the official ``predict_action``; no gripper post-processing).

A compressor attached to the model runs on the prefill through the shared layer loop; the
decode steps attend to the compressed cache.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from team_vla.compress.base import CompressionStats, Compressor, SequenceState, Timer
from team_vla.compress.host import CompressorHost
from team_vla.compress.towers import TowerHost
from team_vla.compress.layout import TokenLayout
from team_vla.config import TeamConfig
from team_vla.models.openvla.config import OpenVLAConfig
from team_vla.models.openvla.generate import greedy_generate
from team_vla.models.openvla.sequence import assemble_prefill
from team_vla.models.openvla.tokens import detokenize
from team_vla.models.prismatic import checkpoint as ckpt
from team_vla.models.prismatic.backbone import LayerKV, LlamaBackbone
from team_vla.models.prismatic.config import PROMPT_END_TOKEN
from team_vla.models.prismatic.model import PrismaticProperties, ProcessorSlot, check_load_dtype, load_checked
from team_vla.models.prismatic.projector import FusedProjector
from team_vla.models.prismatic.sequence import PromptRow, checked_prompt_rows
from team_vla.models.prismatic.stats import resolve_unnorm_key, unnormalize_actions
from team_vla.models.prismatic.vision import FusedVisionBackbone

__all__ = ["OpenVLA", "OpenVLAOutput"]


@dataclass
class OpenVLAOutput:
    """What one query (prefill + decode steps) returns; B samples, n = action_dim steps."""

    generated_ids: Tensor  # (B, n') long: the greedy ids (pad id after a sample's EOS; n' < n if all stopped)
    action_token_ids: Tensor  # (B, n) long: the ids de-tokenised (official: the last n of prompt + generated)
    step_logits: Tensor  # (B, n, vocab) float32
    step_hidden_states: Tensor  # (B, n, D) final-normed, the state behind each logits row
    bins: np.ndarray  # (B, n) int64
    normalized_actions: np.ndarray  # (B, n) float64 bin centres
    prefill_final_hidden_states: Tensor  # (B, S, D) after the final norm (compressed, padded)
    projected_patch_embeddings: Tensor  # (B, grid^2, D)
    vision_features: Tensor  # (B, grid^2, D_vision) the projector input
    inputs_embeds: Tensor  # (B, S0, D) the layer-0 input before any compression
    layout: TokenLayout  # layout of prefill_final_hidden_states
    prefill_lengths: list[int]  # per sample: the uncompressed prefill length L = 1 + grid^2 + P


class CausalLanguageModel(nn.Module):
    """``language_model.model.*`` (the causal Llama) and ``language_model.lm_head``."""

    def __init__(self, config: OpenVLAConfig) -> None:
        super().__init__()
        self.model = LlamaBackbone(config.text, causal=True)
        self.lm_head = nn.Linear(config.text.hidden_size, config.text.vocab_size, bias=False)


class OpenVLA(PrismaticProperties, ProcessorSlot, CompressorHost, TowerHost, nn.Module):
    """The clean-room original OpenVLA policy."""

    passes_frames = True  # the forward recovers the 0-255 frames from its pixel values

    def __init__(self, config: OpenVLAConfig) -> None:
        super().__init__()
        if not isinstance(config, OpenVLAConfig):
            raise ValueError(f"config must be an OpenVLAConfig, got {type(config).__name__}")
        self.config = config
        self.vision_backbone = FusedVisionBackbone(config)
        self.projector = FusedProjector(self.vision_backbone.embed_dim, config.text.hidden_size)
        self.language_model = CausalLanguageModel(config)
        self._compressor: Compressor = Compressor()
        self.last_stats: CompressionStats = CompressionStats()
        self.profile_layers = False  # time each prefill layer into last_stats (benchmarks)
        self.norm_stats: dict[str, Any] = {}
        self.default_unnorm_key: str | None = None

    # ------------------------------------------------------------------ properties
    def sequence_width(self, prompt_tokens: int | None = None) -> int:
        """Prefill width of a prompt of ``prompt_tokens`` (default :attr:`prompt_slots`): BOS,
        the patches, the rest of the prompt (the top of
        :func:`team_vla.compress.buckets.default_buckets`)."""
        visual, prompt = self._visual_and_prompt(prompt_tokens)
        return prompt + visual

    def team_preset(self, name: str, **overrides: Any) -> TeamConfig:
        """The paper's preset ``name`` transferred to the original OpenVLA (not tuned on it):
        u, k and tau as published; M scaled to this model's one view (the paper's M is of
        OFT's 512 tokens: 50/130/80 become 25/65/40 of 256); the merge at the middle layer;
        the stage-2 guides are the text and the read-out (the last prompt token, whose
        query yields the first action token: no action tokens exist at prefill)."""
        base = TeamConfig.preset(name)
        views = self.config.num_images
        scaled = None if base.merge_budget is None else max(1, round(base.merge_budget * views / 2))
        return base.replace(
            **{"merge_budget": scaled, "merge_layer": self.num_backbone_layers // 2, "merge_guides": "readout",
               **overrides}
        )

    # ------------------------------------------------------------------ construction
    @classmethod
    def random(
        cls,
        config: OpenVLAConfig,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        fast: bool | None = None,
    ) -> "OpenVLA":
        """Deterministic random weights (the golden recipe; pool-tiled above 3e8 parameters)."""
        return cls._random_prismatic(config, seed, dtype, device, fast)  # type: ignore[no-any-return]

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        dtype: torch.dtype = torch.bfloat16,
        device: str | torch.device = "cpu",
        unnorm_key: str | None = None,
    ) -> "OpenVLA":
        """Load an official OpenVLA folder (``config.json``, ``model*.safetensors``,
        ``dataset_statistics.json`` or ``norm_stats`` in the config) strictly and read-only.

        Every tensor the model runs must be there with its shape; the 43 that cannot affect
        the output (each tower's last block, the final norms, SigLIP's pool head) are skipped
        knowingly; anything else is an error naming it.
        """
        check_load_dtype(dtype)
        files = ckpt.locate_files(path, heads=False)
        config = OpenVLAConfig.from_json(files.config)
        stats = ckpt.read_statistics(files, config, proprio=False)
        return load_checked(cls, config, files, stats, dtype, device, unnorm_key)  # type: ignore[no-any-return]

    # ------------------------------------------------------------------ low-level entry
    def forward(self, *args: Any, **kwargs: Any) -> OpenVLAOutput:
        return self.forward_tokens(*args, **kwargs)

    @torch.inference_mode()
    def forward_tokens(
        self,
        input_ids: Tensor,
        pixel_values: Tensor,
        attention_mask: Tensor | None = None,
        instruction_mask: Tensor | None = None,
        max_new_tokens: int | None = None,
    ) -> OpenVLAOutput:
        """Greedy action tokens for a (right-padded) batch.

        Args:
            input_ids: (B, T) prompt ids starting with BOS; 29871 is appended where missing.
            pixel_values: (B, 6, H, W): [tower-0 RGB, tower-1 RGB] of the agent view.
            attention_mask: (B, T) ones then zeros per row, or None (no padding). Only the
                padding is read from it: the causal mask is built here. For one sample a mask
                one shorter than ids ending in 29871 (what the official ``predict_action``
                hands to ``generate``) is accepted.
            instruction_mask: (B, T) bool, True on the task text (from the processor).
            max_new_tokens: greedy steps (default ``action_dim`` = 7).
        """
        cfg = self.config
        steps = cfg.action_dim if max_new_tokens is None else max_new_tokens
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ValueError(f"max_new_tokens must be an integer >= 1, got {max_new_tokens!r}")
        dev, dtype = self.device, self.dtype
        b = input_ids.shape[0] if input_ids.dim() == 2 else -1
        if pixel_values.dim() != 4 or pixel_values.shape[0] != b:
            raise ValueError(f"pixel_values must be (B={b}, 6, H, W), got {tuple(pixel_values.shape)}")
        attention_mask = _official_short_mask(input_ids, attention_mask)
        rows = checked_prompt_rows(
            input_ids, attention_mask, instruction_mask, cfg.text.bos_token_id, cfg.text.vocab_size,
            self._compressor.name if self._compressor.needs_instruction_roles else None,
        )
        timing = CompressionStats()
        self.begin_graphs()
        pixel_values, frames, features, patches = self.visual_tokens(pixel_values, timing)
        lm = self.language_model.model
        grid = self.vision_backbone.grid
        with Timer(timing, "backbone", dev):
            ids = [torch.tensor(r.ids, dtype=torch.long, device=dev) for r in rows]
            token_emb = list(torch.split(lm.embed_tokens(torch.cat(ids)), [len(r.ids) for r in rows]))
            hidden, position_ids, layout = assemble_prefill(rows, token_emb, patches, grid)
            layout = replace(layout, buckets=self.buckets if self._compressor.pads_to_buckets else None)
            state = SequenceState(hidden, position_ids, layout, extras={"pixel_values": pixel_values, "frames": frames})
            state = state.padded_to(layout.bucket_width(layout.seq_len))  # the prompt to its bucket
            cache: list[LayerKV | None] = []
            state = lm(state, self._compressor, timing if self.profile_layers else None, kv_cache=cache)
            counts = state.layout.readout_count.tolist()
            if any(c != 1 for c in counts):
                raise ValueError(
                    f"each sample must keep its last prompt token (the read-out), got {counts} read-out positions "
                    "(a compressor removed it)"
                )
            last_hidden = state.hidden[state.layout.readout]
        lengths = [1 + grid * grid + len(r.ids) - 1 for r in rows]
        with Timer(timing, "decode", dev):
            gen = greedy_generate(
                lm, self.language_model.lm_head, cache, last_hidden, torch.tensor(lengths, device=dev), steps,
                cfg.text.eos_token_id, cfg.pad_token_id,
            )
        action_ids = _action_token_ids(rows, gen.ids, gen.finished_at, steps)
        bins, normalized = detokenize(action_ids.cpu().numpy(), cfg.token_vocab_size, cfg.n_action_bins)
        stats = self._compressor.stats
        stats.decode_kv_len_per_layer = gen.cache_lengths
        stats.take_timings(timing)  # CUDA events stay pending: no wait inside the forward
        self.last_stats = stats
        return OpenVLAOutput(
            generated_ids=gen.ids,
            action_token_ids=action_ids,
            step_logits=gen.logits,
            step_hidden_states=gen.hidden,
            bins=bins,
            normalized_actions=normalized,
            prefill_final_hidden_states=state.hidden,
            projected_patch_embeddings=patches,
            vision_features=features,
            inputs_embeds=hidden,
            layout=state.layout,
            prefill_lengths=lengths,
        )

    def warmup_example(self, batch: int = 1) -> dict[str, Tensor]:
        """``forward_tokens`` inputs of a synthetic query (a gray frame)."""
        inputs = self.example_prompt(batch)
        return {k: inputs[k] for k in ("input_ids", "pixel_values", "attention_mask", "instruction_mask") if k in inputs}

    # ------------------------------------------------------------------ statistics
    def resolve_unnorm_key(self, unnorm_key: str | None = None) -> str:
        return resolve_unnorm_key(self.norm_stats, unnorm_key if unnorm_key is not None else self.default_unnorm_key)

    def unnormalize_actions(self, normalized: np.ndarray, unnorm_key: str | None = None) -> np.ndarray:
        """Bin centres (..., action_dim) -> dataset units, float64, **without** OFT's +1e-8."""
        key = self.resolve_unnorm_key(unnorm_key)
        return unnormalize_actions(normalized, self.norm_stats[key]["action"], eps=0.0)

    # ------------------------------------------------------------------ high-level entry
    def predict_action(
        self,
        image: np.ndarray | Sequence[np.ndarray],
        instruction: str | Sequence[str],
        unnorm_key: str | None = None,
        pipeline: str = "libero",
    ) -> np.ndarray:
        """Un-normalised action(s) from agent-view frame(s) and task text.

        Args:
            image: one uint8 H x W x 3 frame, or a list of frames, one per sample.
            instruction: the task text, or one per sample.
            unnorm_key: dataset statistics key (default: the loader's key or the only one).
            pipeline: ``"libero"`` (default): frames as the environment renders them; the
                processor rotates, JPEG round-trips, resizes and centre-crops them as the
                official eval. ``"processor"``: the HF processor alone (resize to 224 unless
                already so, normalise), what the official ``deploy.py`` server does to a
                client's frame.

        Returns:
            float64 ``(action_dim,)``, or ``(B, action_dim)`` for a batch.
        """
        key = self.resolve_unnorm_key(unnorm_key)
        single = isinstance(instruction, str)
        frames = [image] if single else list(image)  # type: ignore[arg-type]
        texts = [instruction] if single else list(instruction)  # type: ignore[list-item]
        if len(frames) != len(texts):
            raise ValueError(f"image has {len(frames)} samples but instruction has {len(texts)}")
        inputs = self.processor.encode_text(texts)
        inputs["pixel_values"] = self.processor.encode_images([[f] for f in frames], pipeline=pipeline)
        actions = self.predict_from_inputs(inputs, unnorm_key=key)
        return actions[0] if single else actions

    def predict_from_inputs(
        self, inputs: dict[str, Tensor], proprio: np.ndarray | None = None, unnorm_key: str | None = None
    ) -> np.ndarray:
        """(B, action_dim) un-normalised actions from the processor's outputs: the second half of
        :meth:`predict_action`, for callers that run the processor themselves (the server).
        ``proprio`` must be None or hold 0 numbers per sample: the original OpenVLA takes none."""
        if proprio is not None and np.asarray(proprio).size:
            raise ValueError(f"the original OpenVLA takes no robot state, got proprio of shape {np.asarray(proprio).shape}")
        key = self.resolve_unnorm_key(unnorm_key)
        out = self.forward_tokens(
            inputs["input_ids"], inputs["pixel_values"], inputs.get("attention_mask"), inputs.get("instruction_mask")
        )
        return self.unnormalize_actions(out.normalized_actions, key)


def _official_short_mask(input_ids: Tensor, attention_mask: Tensor | None) -> Tensor | None:
    """The processor's mask, one shorter than ids that end in 29871 (the official
    ``generate`` call), extended by one; any other mask is returned as it is."""
    if attention_mask is None or input_ids.dim() != 2 or attention_mask.dim() != 2:
        return attention_mask
    b, t = input_ids.shape
    if attention_mask.shape == (b, t - 1) and int(input_ids[0, -1]) == PROMPT_END_TOKEN:
        if b != 1:
            raise ValueError(
                f"attention_mask is one shorter than input_ids ({t - 1} vs {t}); that is accepted for one sample only "
                "(the official predict_action); pass a full-width right-padded mask for a batch"
            )
        return torch.cat([attention_mask, attention_mask.new_ones(1, 1)], dim=1)
    return attention_mask


def _action_token_ids(rows: list[PromptRow], generated: Tensor, finished_at: list[int | None], steps: int) -> Tensor:
    """(B, steps): the ids the official code de-tokenises, the last ``steps`` of prompt +
    generated: the generated ids unless an EOS stopped generation early."""
    out = []
    for r, stop in enumerate(finished_at):
        if stop is not None and stop < steps - 1:
            out.append((rows[r].ids + generated[r, : stop + 1].tolist())[-steps:])
        else:
            out.append(generated[r, :steps].tolist())
    return torch.tensor(out, dtype=torch.long, device=generated.device)
