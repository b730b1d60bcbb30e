"""Configuration of OpenVLA-OFT, read from a checkpoint's ``config.json``.

A released ``config.json`` stores ``text_config`` as a *diff* against the defaults of
transformers **4.40.1**'s ``LlamaConfig`` (the version the official fork is based on). The
defaults are written out here explicitly (:data:`LLAMA_4_40_1_DEFAULTS`) so that a newer
installed transformers can never change what a checkpoint means.

Everything that the official code keeps as module-level constants (number of images, proprio
dim, chunk length, action dim) is a field here, never a global.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Mapping

__all__ = [
    "LLAMA_4_40_1_DEFAULTS",
    "PROMPT_END_TOKEN",
    "TEMPLATE_PREFIX",
    "TEMPLATE_SUFFIX",
    "LlamaTextConfig",
    "OFTConfig",
]

#: transformers 4.40.1 ``LlamaConfig.__init__`` defaults (the keys that matter for inference).
#: ``num_key_value_heads=None`` means "equal to num_attention_heads".
LLAMA_4_40_1_DEFAULTS: dict[str, Any] = {
    "vocab_size": 32000,
    "hidden_size": 4096,
    "intermediate_size": 11008,
    "num_hidden_layers": 32,
    "num_attention_heads": 32,
    "num_key_value_heads": None,
    "hidden_act": "silu",
    "max_position_embeddings": 2048,
    "rms_norm_eps": 1e-6,
    "rope_theta": 10000.0,
    "rope_scaling": None,
    "attention_bias": False,
    "tie_word_embeddings": False,
    "bos_token_id": 1,
    "eos_token_id": 2,
    "pad_token_id": None,
}

#: the "empty piece" token that ends every OpenVLA prompt (appended when missing).
PROMPT_END_TOKEN = 29871
#: Llama-2 token ids of "In: What action should the robot take to" (after BOS): the
#: template words before the task text in every official prompt.
TEMPLATE_PREFIX: tuple[int, ...] = (512, 29901, 1724, 3158, 881, 278, 19964, 2125, 304)
#: token ids of "?\nOut:" followed by 29871: the template words after the task text.
TEMPLATE_SUFFIX: tuple[int, ...] = (29973, 13, 3744, 29901, 29871)

# Marker key for timm constructor overrides (tiny test towers); never in official configs.
_TIMM_KWARGS_KEY = "team_vla_timm_kwargs"
_NUM_IMAGES_KEY = "team_vla_num_images"


def _need_int(name: str, value: Any, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return value


@dataclass(frozen=True)
class LlamaTextConfig:
    """The Llama backbone's shape, defaults from transformers 4.40.1."""

    vocab_size: int = 32000
    hidden_size: int = 4096
    intermediate_size: int = 11008
    num_hidden_layers: int = 32
    num_attention_heads: int = 32
    num_key_value_heads: int = 32
    hidden_act: str = "silu"
    max_position_embeddings: int = 2048
    rms_norm_eps: float = 1e-6
    rope_theta: float = 10000.0
    attention_bias: bool = False
    tie_word_embeddings: bool = False
    bos_token_id: int = 1
    eos_token_id: int = 2
    pad_token_id: int | None = None

    def __post_init__(self) -> None:
        for name in ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers",
                     "num_attention_heads", "num_key_value_heads", "max_position_embeddings"):
            _need_int(f"text_config.{name}", getattr(self, name))
        if self.hidden_size % self.num_attention_heads:
            raise ValueError(
                f"text_config.hidden_size ({self.hidden_size}) must be divisible by "
                f"num_attention_heads ({self.num_attention_heads})"
            )
        if (self.hidden_size // self.num_attention_heads) % 2:
            raise ValueError(f"text_config head dim must be even for RoPE, got {self.head_dim}")
        if self.num_attention_heads % self.num_key_value_heads:
            raise ValueError(
                f"text_config.num_key_value_heads ({self.num_key_value_heads}) must divide "
                f"num_attention_heads ({self.num_attention_heads})"
            )
        if self.hidden_act != "silu":
            raise ValueError(f"text_config.hidden_act must be 'silu', got {self.hidden_act!r}")
        if not (isinstance(self.rms_norm_eps, (int, float)) and 0 < self.rms_norm_eps < 1):
            raise ValueError(f"text_config.rms_norm_eps must be in (0, 1), got {self.rms_norm_eps!r}")
        if not (isinstance(self.rope_theta, (int, float)) and self.rope_theta > 0):
            raise ValueError(f"text_config.rope_theta must be > 0, got {self.rope_theta!r}")
        if self.tie_word_embeddings:
            raise ValueError("text_config.tie_word_embeddings must be false (OpenVLA unties them)")

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_attention_heads

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "LlamaTextConfig":
        """Fill a (diff) ``text_config`` with the 4.40.1 defaults; other keys are info only."""
        if not isinstance(d, Mapping):
            raise ValueError(f"text_config must be a JSON object, got {type(d).__name__}")
        merged = dict(LLAMA_4_40_1_DEFAULTS)
        merged.update({k: v for k, v in d.items() if k in LLAMA_4_40_1_DEFAULTS})
        if merged["rope_scaling"] is not None:
            raise ValueError(f"text_config.rope_scaling must be null, got {merged['rope_scaling']!r}")
        del merged["rope_scaling"]
        if merged["num_key_value_heads"] is None:
            merged["num_key_value_heads"] = merged["num_attention_heads"]
        return cls(**merged)

    def to_diff_dict(self) -> dict[str, Any]:
        """The ``text_config`` as transformers 4.40.1 would write it (only non-defaults)."""
        out: dict[str, Any] = {"model_type": "llama"}
        for f in fields(self):
            value = getattr(self, f.name)
            default = LLAMA_4_40_1_DEFAULTS[f.name]
            if f.name == "num_key_value_heads":  # a default LlamaConfig() resolves None to 32 heads
                default = LLAMA_4_40_1_DEFAULTS["num_attention_heads"]
            if value != default:
                out[f.name] = value
        return dict(sorted(out.items()))


@dataclass(frozen=True)
class OFTConfig:
    """Everything needed to build the model (no checkpoint weights).

    Attributes:
        timm_model_ids: (DINOv2 tower id, SigLIP tower id), built with ``pretrained=False``.
        image_sizes: input size of each tower.
        text: the Llama backbone.
        timm_override_act_layers: per tower ``act_layer`` (``None``: timm's default, exact GELU).
        timm_kwargs: extra constructor kwargs per tower (only tiny test presets use them;
            written to ``config.json`` under a ``team_vla_`` key that official code ignores).
        num_images: camera views per sample (LIBERO: agent view + wrist view).
        proprio_dim, chunk, action_dim: LIBERO constants of the official code.
        action_head_blocks: residual blocks of the L1-regression head's MLP.
        pad_token_id: the tokenizer's pad id (informational).
        norm_stats: statistics embedded in ``config.json`` (fallback for
            ``dataset_statistics.json``).
    """

    timm_model_ids: tuple[str, str]
    image_sizes: tuple[int, int]
    text: LlamaTextConfig
    timm_override_act_layers: tuple[str | None, str | None] = (None, None)
    timm_kwargs: tuple[Mapping[str, Any], Mapping[str, Any]] = field(default_factory=lambda: ({}, {}))
    num_images: int = 2
    proprio_dim: int = 8
    chunk: int = 8
    action_dim: int = 7
    action_head_blocks: int = 2
    pad_token_id: int = 32000
    norm_stats: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if len(self.timm_model_ids) != 2 or not all(isinstance(t, str) and t for t in self.timm_model_ids):
            raise ValueError(f"timm_model_ids must be two non-empty strings, got {self.timm_model_ids!r}")
        if len(self.image_sizes) != 2:
            raise ValueError(f"image_sizes must hold 2 sizes, got {self.image_sizes!r}")
        for i, s in enumerate(self.image_sizes):
            _need_int(f"image_sizes[{i}]", s, 14)
        if len(self.timm_override_act_layers) != 2:
            raise ValueError(
                f"timm_override_act_layers must hold 2 entries, got {self.timm_override_act_layers!r}"
            )
        if len(self.timm_kwargs) != 2 or not all(isinstance(k, Mapping) for k in self.timm_kwargs):
            raise ValueError(f"timm_kwargs must be two mappings, got {self.timm_kwargs!r}")
        _need_int("num_images", self.num_images)
        _need_int("proprio_dim", self.proprio_dim)
        _need_int("chunk", self.chunk)
        _need_int("action_dim", self.action_dim)
        _need_int("action_head_blocks", self.action_head_blocks, 0)

    # ------------------------------------------------------------------ derived
    @classmethod
    def _default_num_images(cls) -> int:
        """The family's camera views (a subclass, the original OpenVLA, reads one)."""
        return cls.__dataclass_fields__["num_images"].default  # type: ignore[no-any-return]

    @property
    def num_readout(self) -> int:
        """Hidden states the action head reads: chunk * action_dim (56 for LIBERO)."""
        return self.chunk * self.action_dim

    @property
    def hidden_size(self) -> int:
        return self.text.hidden_size

    # ------------------------------------------------------------------ I/O
    @classmethod
    def from_checkpoint_dict(cls, d: Mapping[str, Any], num_images: int | None = None) -> "OFTConfig":
        """Parse an official ``config.json`` (as a dict)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"config must be a JSON object, got {type(d).__name__}")
        for key in ("timm_model_ids", "image_sizes", "text_config"):
            if key not in d:
                raise ValueError(f"config.json lacks the required field {key!r}")
        if not d.get("use_fused_vision_backbone", True):
            raise ValueError(
                "use_fused_vision_backbone must be true: only the fused DINOv2 + SigLIP backbone is supported"
            )
        ids = d["timm_model_ids"]
        if not isinstance(ids, (list, tuple)) or len(ids) != 2:
            raise ValueError(f"timm_model_ids must be a list of 2 timm ids, got {ids!r}")
        sizes = d["image_sizes"]
        if not isinstance(sizes, (list, tuple)) or len(sizes) != 2:
            raise ValueError(f"image_sizes must be a list of 2 ints, got {sizes!r}")
        acts = d.get("timm_override_act_layers") or [None, None]
        kwargs = d.get(_TIMM_KWARGS_KEY) or [{}, {}]
        n_img = num_images if num_images is not None else d.get(_NUM_IMAGES_KEY, cls._default_num_images())
        return cls(
            timm_model_ids=(ids[0], ids[1]),
            image_sizes=(sizes[0], sizes[1]),
            text=LlamaTextConfig.from_dict(d["text_config"]),
            timm_override_act_layers=(acts[0], acts[1]),
            timm_kwargs=(dict(kwargs[0]), dict(kwargs[1])),
            num_images=n_img,
            pad_token_id=int(d.get("pad_token_id", 32000)),
            norm_stats=d.get("norm_stats"),
        )

    @classmethod
    def from_json(cls, path: str | Path, num_images: int | None = None) -> "OFTConfig":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"config file not found: {path}")
        try:
            d = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from e
        try:
            return cls.from_checkpoint_dict(d, num_images=num_images)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from e

    def to_checkpoint_dict(self) -> dict[str, Any]:
        """``config.json`` content in the official layout (text_config as a 4.40.1 diff)."""
        out: dict[str, Any] = {
            "arch_specifier": "no-align+fused-gelu-mlp",
            "hf_llm_id": "meta-llama/Llama-2-7b-hf",
            "image_resize_strategy": "resize-naive",
            "image_sizes": list(self.image_sizes),
            "llm_backbone_id": "llama2-7b-pure",
            "llm_max_length": 2048,
            "model_type": "openvla",
            "n_action_bins": 256,
            "output_projector_states": False,
            "pad_to_multiple_of": 64,
            "pad_token_id": self.pad_token_id,
            "text_config": self.text.to_diff_dict(),
            "timm_model_ids": list(self.timm_model_ids),
            "timm_override_act_layers": list(self.timm_override_act_layers),
            "transformers_version": "4.40.1",
            "use_fused_vision_backbone": True,
            "vision_backbone_id": "dinosiglip-vit-so-224px",
        }
        if self.norm_stats is not None:
            out["norm_stats"] = self.norm_stats
        if any(self.timm_kwargs):
            out[_TIMM_KWARGS_KEY] = [dict(k) for k in self.timm_kwargs]
        if self.num_images != self._default_num_images():
            out[_NUM_IMAGES_KEY] = self.num_images
        return out

    def with_(self, **changes: Any) -> "OFTConfig":
        """A copy with some fields changed (validated again)."""
        return replace(self, **changes)

    # ------------------------------------------------------------------ presets
    @classmethod
    def full_size(cls) -> "OFTConfig":
        """The released 7B OpenVLA-OFT (values of the official ``config.json``)."""
        return cls(
            timm_model_ids=("vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"),
            image_sizes=(224, 224),
            text=LlamaTextConfig.from_dict({"model_type": "llama", "pad_token_id": 32000, "vocab_size": 32064}),
            pad_token_id=32000,
        )

    @classmethod
    def tiny(cls) -> "OFTConfig":
        """A fast test preset with the real token geometry (2 views of 16 x 16 patches).

        Tower 0 is a DINOv2-with-registers ViT and tower 1 a SigLIP ViT (no class token, an
        attention-pool head that is dropped), both shrunk to width 96 and 3 blocks, so both
        prefix-token paths run. The vocabulary stays 32064 so real prompt ids fit.
        """
        return cls(
            timm_model_ids=("vit_small_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"),
            image_sizes=(224, 224),
            text=LlamaTextConfig.from_dict(
                {
                    "hidden_size": 128,
                    "intermediate_size": 344,
                    "num_hidden_layers": 2,
                    "num_attention_heads": 4,
                    "vocab_size": 32064,
                    "pad_token_id": 32000,
                }
            ),
            timm_kwargs=(
                {"embed_dim": 96, "depth": 3, "num_heads": 2},
                {"embed_dim": 96, "depth": 3, "num_heads": 2, "mlp_ratio": 4.0},
            ),
        )

    def describe(self) -> str:
        t = self.text
        params = t.num_hidden_layers * (
            2 * t.hidden_size * t.hidden_size
            + 2 * t.hidden_size * t.num_key_value_heads * t.head_dim
            + 3 * t.hidden_size * t.intermediate_size
        )
        return (
            f"OFTConfig(towers={self.timm_model_ids}, llm={t.num_hidden_layers}x{t.hidden_size}, "
            f"~{params / 1e9:.2f}B decoder params, views={self.num_images}, chunk={self.chunk}x{self.action_dim})"
        )
