"""What both Prismatic models (OpenVLA-OFT, the original OpenVLA) share on top of their
towers and Llama backbone: the properties read off the backbone, the processor they carry,
and the strict loading of a checkpoint folder."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import Tensor, nn

from team_vla.compress.base import CompressionStats, Compressor, Timer
from team_vla.models.prismatic import checkpoint as ckpt
from team_vla.models.prismatic.backbone import LlamaBackbone
from team_vla.models.prismatic.config import OFTConfig
from team_vla.models.prismatic.image import TOWER_NORMS, frames_from_pixel_values
from team_vla.models.prismatic.recipe import random_model
from team_vla.models.prismatic.stats import resolve_unnorm_key, synthetic_libero_stats
from team_vla.models.prismatic.vision import FusedVisionBackbone

__all__ = ["PrismaticProperties", "ProcessorSlot", "check_load_dtype", "load_checked"]


class PrismaticProperties:
    """What both Prismatic families (OFT, OpenVLA) read off their Llama backbone."""

    config: OFTConfig
    language_model: nn.Module
    vision_backbone: nn.Module

    def tower_module(self) -> nn.Module:
        """The module holding the tower stage (``TowerHost``): both towers."""
        return self.vision_backbone

    #: prompt tokens (BOS to the closing 29871) the bucket ladder plans for: LIBERO's prompts
    #: hold 20 to 38; a longer one runs at its own width (a compiled model's eager fallback)
    prompt_slots: int = 64

    def _visual_and_prompt(self, prompt_tokens: int | None) -> tuple[int, int]:
        """(visual tokens of all views, prompt tokens: ``prompt_tokens`` or :attr:`prompt_slots`)."""
        n = self.prompt_slots if prompt_tokens is None else prompt_tokens
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"prompt_tokens must be None or an integer >= 1, got {prompt_tokens!r}")
        return self.config.num_images * self.vision_backbone.grid ** 2, n

    @property
    def num_backbone_layers(self) -> int:
        """Decoder layers (what ``Compressor.check_model`` and ``team_vla.compress`` check)."""
        return self.config.text.num_hidden_layers

    @property
    def dtype(self) -> torch.dtype:
        return self.language_model.model.embed_tokens.weight.dtype

    @property
    def device(self) -> torch.device:
        return self.language_model.model.embed_tokens.weight.device

    @property
    def graph_backbone(self) -> LlamaBackbone:
        """The layer stack ``team_vla.compile`` compiles runs of (``span_function``)."""
        return self.language_model.model

    @classmethod
    def _random_prismatic(
        cls, config: Any, seed: int, dtype: torch.dtype, device: str | torch.device, fast: bool | None,
        recipe_name: Callable[[str], str] = lambda name: name,
    ) -> Any:
        """``cls(config)`` with the golden recipe's random weights (see
        :func:`~team_vla.models.prismatic.recipe.random_model`), LIBERO-like statistics and the
        synthetic processor: both families' ``random``."""
        model: Any = random_model(lambda: cls(config), seed, dtype, device, fast, recipe_name)  # type: ignore[call-arg]
        model.norm_stats = synthetic_libero_stats()
        model._attach_synthetic_processor()
        return model

    def visual_tokens(self, pixel_values: Tensor, timing: CompressionStats) -> tuple[Tensor, Tensor | None, Tensor, Tensor]:
        """The towers and the projector on (B, 6 V, S, S) pixel values, timed into ``timing``'s
        ``vision`` and ``projector`` stages: (the pixel values in the model's device and dtype,
        the 0-255 frames a method that compares frames reads, recovered before any cast to
        bf16 (None for other methods), the tower features, the projected patches)."""
        dev = self.device
        norms = getattr(getattr(self, "_processor", None), "tower_norms", TOWER_NORMS)
        needs_frames = self._compressor.needs_frames  # type: ignore[attr-defined]
        frames = frames_from_pixel_values(pixel_values.to(dev), norms) if needs_frames else None
        pixel_values = pixel_values.to(device=dev, dtype=self.dtype)
        with Timer(timing, "vision", dev):
            features = self.run_graph("vision", self.vision_backbone, pixel_values)  # type: ignore[attr-defined]
        with Timer(timing, "projector", dev):
            patches = self.run_graph("projector", self.projector, features)  # type: ignore[attr-defined]
        return pixel_values, frames, features, patches


class ProcessorSlot:
    """The processor a Prismatic model (OFT, OpenVLA) carries: a synthetic one for random
    weights, the folder's tokenizer for a checkpoint, and a clear error when there is none;
    and the frames of env steps without a query, through it, for a method that keeps them."""

    config: OFTConfig
    vision_backbone: FusedVisionBackbone
    _compressor: Compressor
    device: torch.device
    _processor: Any = None
    _processor_error: str | None = "no processor attached"

    @property
    def processor(self) -> Any:
        if self._processor is None:
            raise FileNotFoundError(f"predict_action needs a processor: {self._processor_error}")
        return self._processor

    @processor.setter
    def processor(self, value: Any) -> None:
        self._processor, self._processor_error = value, None if value is not None else "processor set to None"

    def observe_step(self, images: Sequence[np.ndarray]) -> None:
        """Raw frames of an env step at which no query runs, to a method that keeps a per-step
        buffer (``needs_step_frames``): the very frames a query would have seen (same pipeline,
        recovered from the float32 pixel values as in :meth:`forward_tokens`)."""
        if self._compressor.needs_step_frames:
            self._compressor.observe_step_frames(self.step_frames(images))

    def step_frames(self, images: Sequence[np.ndarray]) -> Tensor:
        """(V, 3, H, W) float32 0-255 frames of one sample's raw env frames, as a query sees them."""
        return self.pixel_frames(self.processor.encode_images([list(images)]))

    def pixel_frames(self, pixel_values: Tensor) -> Tensor:
        """(V, 3, H, W) frames of one sample's (1, 6 V, S, S) pixel values (exact recovery)."""
        norms = getattr(self._processor, "tower_norms", TOWER_NORMS)
        return frames_from_pixel_values(pixel_values.to(self.device), norms)[0]

    def example_prompt(self, batch: int = 1) -> dict[str, Tensor]:
        """The processor's inputs for ``batch`` gray frames and a LIBERO instruction: a query
        with the shapes of a real one (``model.warmup``'s default example)."""
        frame = np.full((self.vision_backbone.image_size, self.vision_backbone.image_size, 3), 128, np.uint8)
        views = [frame] * getattr(self.config, "num_images", 1)
        return dict(self.processor([views] * batch, ["put the bowl on the plate"] * batch))

    def _attach_synthetic_processor(self) -> None:
        try:
            from team_vla.models.prismatic.processor import OFTProcessor

            self._processor = OFTProcessor.synthetic(
                self.config.text.vocab_size, num_images=self.config.num_images, image_size=self.vision_backbone.image_size
            )
            self._processor_error = None
        except ImportError as e:  # the processor module is optional for the low-level entry
            self._processor, self._processor_error = None, f"cannot import the OFT processor ({e})"

    def _attach_folder_processor(self, folder: Path) -> None:
        try:
            from team_vla.models.prismatic.processor import OFTProcessor

            self._processor = OFTProcessor.from_pretrained(
                folder, num_images=self.config.num_images, image_size=self.vision_backbone.image_size
            )
            self._processor_error = None
        except FileNotFoundError as e:
            self._processor, self._processor_error = None, f"the checkpoint has no tokenizer: {e}"
        except ImportError as e:
            self._processor, self._processor_error = None, f"cannot import the OFT processor ({e})"


def check_load_dtype(dtype: torch.dtype) -> None:
    if dtype not in (torch.float32, torch.bfloat16, torch.float16):
        raise ValueError(f"dtype must be torch.float32, torch.bfloat16 or torch.float16, got {dtype}")


def load_checked(
    cls: Any, config: OFTConfig, files: ckpt.CheckpointFiles, stats: dict[str, Any], dtype: torch.dtype,
    device: str | torch.device, unnorm_key: str | None,
) -> Any:
    """``cls(config)`` built on the meta device, its tensors read strictly from ``files`` and
    assigned (peak memory about one copy of the weights), in eval mode, with the statistics,
    the default key (checked) and the folder's processor: both Prismatic families load so."""
    if unnorm_key is not None:
        resolve_unnorm_key(stats, unnorm_key)
    with torch.device("meta"):
        model = cls(config)
    ckpt.load_weights(model, files, dtype, torch.device(device))
    model.eval().requires_grad_(False)
    model.norm_stats = stats
    model.default_unnorm_key = unnorm_key
    model._attach_folder_processor(files.folder)
    return model
