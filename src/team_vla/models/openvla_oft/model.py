"""OpenVLA-OFT (LIBERO, L1 regression) as one ``nn.Module`` with two entry points.

* :meth:`OpenVLAOFT.forward_tokens`: tensors in (``input_ids``, ``pixel_values``,
  normalised ``proprio``), normalised actions and hidden states out.
* :meth:`OpenVLAOFT.predict_action`: raw uint8 camera frames, task text and the raw robot
  state in, an un-normalised ``chunk x action_dim`` numpy array out (through the processor).

Module names equal the official checkpoint names (``vision_backbone.featurizer.*``,
``projector.*``, ``language_model.model.*``, and the heads' bare names under
``action_head.*`` / ``proprio_projector.*``). The backbone loop follows the compressor
contract of :mod:`team_vla.compress.base`; ``self.compressor`` is the identity by default.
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
from team_vla.compress.layout import TokenLayout, gather_tokens, pack_positions
from team_vla.compress.towers import TowerHost
from team_vla.models.prismatic import checkpoint as ckpt
from team_vla.models.prismatic.backbone import LlamaBackbone
from team_vla.models.prismatic.config import OFTConfig
from team_vla.models.openvla_oft.heads import L1RegressionActionHead
from team_vla.models.prismatic.projector import FusedProjector, ProprioProjector
from team_vla.models.openvla_oft.sequence import assemble_sequence
from team_vla.models.prismatic.model import PrismaticProperties, ProcessorSlot, check_load_dtype, load_checked
from team_vla.models.prismatic.sequence import checked_prompt_rows
from team_vla.models.prismatic.stats import (
    normalize_proprio,
    resolve_unnorm_key,
    unnormalize_actions,
)
from team_vla.models.prismatic.vision import FusedVisionBackbone

__all__ = ["OFTOutput", "OpenVLAOFT", "model_names_shapes"]


@dataclass
class OFTOutput:
    """What one forward pass returns (tensors in the model's dtype)."""

    normalized_actions: Tensor  # (B, chunk, action_dim)
    actions_hidden_states: Tensor  # (B, chunk * action_dim, D): the read-out
    final_hidden_states: Tensor  # (B, S, D) after the final norm (compressed, padded sequence)
    projected_patch_embeddings: Tensor  # (B, V * grid^2, D)
    proprio_embedding: Tensor  # (B, D)
    layout: TokenLayout  # layout of final_hidden_states
    inputs_embeds: Tensor  # (B, S0, D) the layer-0 input before any compression
    vision_features: Tensor  # (B, V * grid^2, D_vision) the projector input


class LanguageModel(nn.Module):
    """Container so that parameter names read ``language_model.model.*`` as in the checkpoint."""

    def __init__(self, config: OFTConfig) -> None:
        super().__init__()
        self.model = LlamaBackbone(config.text)


class OpenVLAOFT(PrismaticProperties, ProcessorSlot, CompressorHost, TowerHost, nn.Module):
    """The clean-room OpenVLA-OFT policy."""

    passes_frames = True  # the forward recovers the 0-255 frames from its pixel values

    def __init__(self, config: OFTConfig) -> None:
        super().__init__()
        self.config = config
        d = config.text.hidden_size
        self.vision_backbone = FusedVisionBackbone(config)
        self.projector = FusedProjector(self.vision_backbone.embed_dim, d)
        self.language_model = LanguageModel(config)
        self.action_head = L1RegressionActionHead(d, d, config.action_dim, config.chunk, config.action_head_blocks)
        self.proprio_projector = ProprioProjector(config.proprio_dim, d)
        self._compressor: Compressor = Compressor()
        self.last_stats: CompressionStats = CompressionStats()
        self.profile_layers = False  # time each decoder layer into last_stats (benchmarks)
        self.norm_stats: dict[str, Any] = {}
        self.default_unnorm_key: str | None = None

    # ------------------------------------------------------------------ properties
    def sequence_width(self, prompt_tokens: int | None = None) -> int:
        """Backbone width of a prompt of ``prompt_tokens`` (default :attr:`prompt_slots`): BOS,
        the patches, proprio, the rest of the prompt, the action read-out slots and the stop
        token (the top of :func:`team_vla.compress.buckets.default_buckets`)."""
        visual, prompt = self._visual_and_prompt(prompt_tokens)
        return prompt + visual + 2 + self.config.num_readout

    # ------------------------------------------------------------------ construction
    @classmethod
    def random(
        cls,
        config: OFTConfig,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
        fast: bool | None = None,
    ) -> "OpenVLAOFT":
        """Deterministic random weights for tests and benchmarks.

        With ``fast=False`` each tensor follows the golden recipe (seed 0 gives exactly the
        README's weights, so a random model equals a recipe checkpoint). ``fast=True`` (the
        default above 3e8 parameters) fills tensors from one shared pool of normal samples
        with the recipe's scales: deterministic and seconds for 7B, good for timing only.
        """
        return cls._random_prismatic(config, seed, dtype, device, fast, _recipe_name)  # type: ignore[no-any-return]

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        dtype: torch.dtype = torch.bfloat16,
        device: str | torch.device = "cpu",
        unnorm_key: str | None = None,
        num_images: int | None = None,
    ) -> "OpenVLAOFT":
        """Load an official checkpoint folder strictly and read-only (see :mod:`.checkpoint`).

        The model is built on the meta device and the tensors are assigned, so peak memory is
        about one copy of the weights. Without tokenizer files the model still loads;
        :meth:`predict_action` then says which files are missing.
        """
        check_load_dtype(dtype)
        files = ckpt.locate_files(path)
        config = ckpt.read_config(files, num_images=num_images)
        return load_checked(cls, config, files, ckpt.read_statistics(files, config), dtype, device, unnorm_key)

    # ------------------------------------------------------------------ low-level entry
    def forward(self, *args: Any, **kwargs: Any) -> OFTOutput:
        return self.forward_tokens(*args, **kwargs)

    @torch.inference_mode()
    def forward_tokens(
        self,
        input_ids: Tensor,
        pixel_values: Tensor,
        proprio: Tensor,
        attention_mask: Tensor | None = None,
        instruction_mask: Tensor | None = None,
    ) -> OFTOutput:
        """Normalised actions and hidden states for a (right-padded) batch.

        Args:
            input_ids: (B, T) prompt ids starting with BOS (29871 is appended if missing).
            pixel_values: (B, 6 * V, H, W), per view [tower-0 RGB, tower-1 RGB].
            proprio: (B, proprio_dim) *normalised* state.
            attention_mask: (B, T) ones then zeros per row; None = no padding.
            instruction_mask: (B, T) bool, True on task-text tokens (from the processor);
                None: the official prompt template is recognised by its ids
                (:func:`.sequence.default_prompt_roles`); another prompt then raises a
                ValueError if the attached method reads instruction roles.
        """
        cfg = self.config
        dev, dtype = self.device, self.dtype
        if pixel_values.dim() != 4 or pixel_values.shape[0] != input_ids.shape[0]:
            raise ValueError(
                f"pixel_values must be (B={input_ids.shape[0]}, {6 * cfg.num_images}, H, W), "
                f"got {tuple(pixel_values.shape)}"
            )
        b = input_ids.shape[0]
        if proprio.dim() == 1 and b == 1:
            proprio = proprio[None]
        if tuple(proprio.shape) != (b, cfg.proprio_dim):
            raise ValueError(f"proprio must have shape {(b, cfg.proprio_dim)}, got {tuple(proprio.shape)}")
        rows = checked_prompt_rows(
            input_ids, attention_mask, instruction_mask, cfg.text.bos_token_id, cfg.text.vocab_size,
            self._compressor.name if self._compressor.needs_instruction_roles else None,
            "the official prompt 'In: What action should the robot take to {task}?\\nOut:'",
        )
        timing = CompressionStats()
        self.begin_graphs()
        pixel_values, frames, features, patches = self.visual_tokens(pixel_values, timing)
        with Timer(timing, "projector", dev):
            proprio_emb = self.proprio_projector(proprio.to(device=dev, dtype=dtype))
        lm = self.language_model.model
        with Timer(timing, "backbone", dev):
            ids = [torch.tensor(r.ids, dtype=torch.long, device=dev) for r in rows]
            flat = lm.embed_tokens(torch.cat(ids + [torch.tensor([cfg.text.eos_token_id], device=dev)]))
            token_emb = list(torch.split(flat[:-1], [len(r.ids) for r in rows]))
            hidden, position_ids, layout = assemble_sequence(
                rows, token_emb, patches, proprio_emb, flat[-1], cfg.num_readout, self.vision_backbone.grid
            )
            buckets = self.buckets if self._compressor.pads_to_buckets else None
            layout = replace(layout, buckets=buckets)  # shortened sequences are padded to a bucket
            state = SequenceState(hidden, position_ids, layout, extras={"pixel_values": pixel_values, "frames": frames})
            state = state.padded_to(layout.bucket_width(layout.seq_len))  # the prompt too
            state = lm(state, self._compressor, timing if self.profile_layers else None)
            actions_hidden = read_out(state, cfg.num_readout)
        with Timer(timing, "head", dev):
            normalized = self.run_graph("head", self.action_head, actions_hidden)
        stats = self._compressor.stats
        stats.take_timings(timing)  # CUDA events stay pending: no wait inside the forward
        self.last_stats = stats
        return OFTOutput(
            normalized_actions=normalized,
            actions_hidden_states=actions_hidden,
            final_hidden_states=state.hidden,
            projected_patch_embeddings=patches,
            proprio_embedding=proprio_emb,
            layout=state.layout,
            inputs_embeds=hidden,
            vision_features=features,
        )

    # ------------------------------------------------------------------ statistics
    def resolve_unnorm_key(self, unnorm_key: str | None = None) -> str:
        return resolve_unnorm_key(self.norm_stats, unnorm_key if unnorm_key is not None else self.default_unnorm_key)

    def normalize_proprio(self, raw: np.ndarray, unnorm_key: str | None = None) -> np.ndarray:
        """Raw robot state (..., proprio_dim) -> bounds_q99 normalised, float64."""
        key = self.resolve_unnorm_key(unnorm_key)
        return normalize_proprio(raw, self.norm_stats[key]["proprio"])

    def unnormalize_actions(self, normalized: np.ndarray, unnorm_key: str | None = None) -> np.ndarray:
        """Normalised actions (..., action_dim) -> dataset units, float64 (gripper unchanged)."""
        key = self.resolve_unnorm_key(unnorm_key)
        return unnormalize_actions(normalized, self.norm_stats[key]["action"])

    def warmup_example(self, batch: int = 1) -> dict[str, Tensor]:
        """``forward_tokens`` inputs of a synthetic query (gray frames, zero state)."""
        inputs = self.example_prompt(batch)
        keys = ("input_ids", "pixel_values", "attention_mask", "instruction_mask")
        return {**{k: inputs[k] for k in keys if k in inputs}, "proprio": torch.zeros(batch, self.config.proprio_dim)}

    # ------------------------------------------------------------------ high-level entry
    def predict_action(
        self,
        images: Sequence[np.ndarray] | Sequence[Sequence[np.ndarray]],
        instruction: str | Sequence[str],
        proprio: np.ndarray | Sequence[float],
        unnorm_key: str | None = None,
    ) -> np.ndarray:
        """Un-normalised action chunk(s) from raw frames, task text and the raw robot state.

        Args:
            images: one sample: a list of ``num_images`` uint8 H x W x 3 frames (agent view,
                wrist view) as the environment renders them; a batch: a list of such lists.
            instruction: the task text (str), or one per sample (list of str).
            proprio: raw state ``(proprio_dim,)`` or ``(B, proprio_dim)`` (LIBERO: eef pos 3,
                axis-angle 3, gripper qpos 2); normalised here with the q01/q99 bounds.
            unnorm_key: dataset statistics key (default: the loader's key or the only one).

        Returns:
            float64 ``(chunk, action_dim)``, or ``(B, chunk, action_dim)`` for a batch.
        """
        key = self.resolve_unnorm_key(unnorm_key)
        single = isinstance(instruction, str)
        if single:
            batch_images, instructions = [list(images)], [instruction]  # type: ignore[arg-type]
        else:
            batch_images, instructions = [list(v) for v in images], list(instruction)  # type: ignore[union-attr]
            if len(batch_images) != len(instructions):
                raise ValueError(f"images has {len(batch_images)} samples but instruction has {len(instructions)}")
        for i, views in enumerate(batch_images):
            if len(views) != self.config.num_images:
                raise ValueError(f"sample {i} has {len(views)} views, the model expects {self.config.num_images}")
        raw = np.asarray(proprio, dtype=np.float64)
        if raw.ndim == 1:
            raw = raw[None]
        if raw.shape != (len(instructions), self.config.proprio_dim):
            raise ValueError(
                f"proprio must have shape ({self.config.proprio_dim},) or ({len(instructions)}, "
                f"{self.config.proprio_dim}), got {np.asarray(proprio).shape}"
            )
        actions = self.predict_from_inputs(self.processor(batch_images, instructions), raw, key)
        return actions[0] if single else actions

    def predict_from_inputs(self, inputs: dict[str, Tensor], proprio: np.ndarray, unnorm_key: str | None = None) -> np.ndarray:
        """(B, chunk, action_dim) un-normalised actions from the processor's outputs and the raw
        (B, proprio_dim) state: the second half of :meth:`predict_action`, for callers that run
        the processor themselves (the server prepares each request's pixels as it arrives)."""
        key = self.resolve_unnorm_key(unnorm_key)
        prop = torch.from_numpy(self.normalize_proprio(np.asarray(proprio, dtype=np.float64), key)).to(torch.float32)
        out = self.forward_tokens(
            inputs["input_ids"],
            inputs["pixel_values"],
            prop,
            attention_mask=inputs.get("attention_mask"),
            instruction_mask=inputs.get("instruction_mask"),
        )
        normalized = out.normalized_actions.float().cpu().numpy()  # the forward's one read of its result
        check_finite_actions(normalized)
        return self.unnormalize_actions(normalized, key)


def read_out(state: SequenceState, num_readout: int) -> Tensor:
    """(B, num_readout, D): the hidden states at the read-out positions, in order.

    The read-out counts come from the layout's host counts (no device read; counted once
    when a method's layout carries none) and must equal ``num_readout`` in every row.
    """
    layout = state.layout
    counts = layout.known_host().readout()
    if any(c != num_readout for c in counts):
        raise ValueError(
            f"each sample must keep exactly {num_readout} read-out positions, got {list(counts)} "
            f"(a compressor removed or added read-out tokens)"
        )
    index, _ = pack_positions(layout.readout, counts)
    return gather_tokens(state.hidden, index)


def check_finite_actions(actions: np.ndarray) -> None:
    """The forward checks no activation on the device (that would stall it); NaN/inf in the
    weights or inputs reach the actions, so they are checked here, on the host copy."""
    if not np.isfinite(actions).all():
        raise ValueError(
            f"the model produced {int((~np.isfinite(actions)).sum())} non-finite action values: "
            "the weights or the inputs (images, proprio) hold NaN/inf or extreme values"
        )


def _recipe_name(full_name: str) -> str:
    """Checkpoint name used to seed a parameter (heads use their bare names)."""
    group, _, rest = full_name.partition(".")
    return rest if group in ("action_head", "proprio_projector") else full_name


def model_names_shapes(config: OFTConfig) -> dict[str, list[tuple[str, tuple[int, ...]]]]:
    """Names and shapes a checkpoint for ``OpenVLAOFT(config)`` must hold (used ones only).

    Built on the meta device (no memory); feed it to
    :func:`~team_vla.models.prismatic.recipe.write_official_checkpoint` to make a folder for
    any config, e.g. ``OFTConfig.tiny()``. Here, not in ``recipe``: it needs the model, which
    imports the recipe.
    """
    with torch.device("meta"):
        model = OpenVLAOFT(config)
    return {g: list(d.items()) for g, d in ckpt.expected_names_shapes(model).items()}
