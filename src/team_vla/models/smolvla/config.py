"""Configuration of SmolVLA: the SmolVLM2 geometry (SigLIP tower, Llama text model) and
LeRobot's ``SmolVLAConfig`` fields that decide inference.

The VLM geometry is not in a LeRobot checkpoint: LeRobot reads it from the hub
(``HuggingFaceTB/SmolVLM2-500M-Video-Instruct``, ``smolvla.md`` section 1). Here the full-size
values are built in code (:meth:`SmolVLAConfig.full`) and a HF SmolVLM ``config.json`` (the
golden's ``hf_repo/config.json``) is read by :func:`vlm_from_hf_config`. The policy fields
keep LeRobot's names (``chunk_size``, ``n_action_steps``, ``num_vlm_layers``,
``expert_width_multiplier``, ...) so a checkpoint's ``config.json`` reads without a table.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Mapping

from team_vla.models.pi0.config import SiglipConfig

__all__ = ["DecoderConfig", "SiglipConfig", "SmolVLAConfig", "expert_mlp_dim", "vlm_from_hf_config"]

#: LeRobot's camera names for LIBERO (``envs/libero.py``: agentview -> image, wrist -> image2)
LIBERO_CAMERAS = ("observation.images.image", "observation.images.image2")


def _need_int(name: str, value: Any, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return value


@dataclass(frozen=True)
class DecoderConfig:
    """A Llama decoder stack (SmolLM2): widths, heads, vocabulary, norm eps."""

    width: int = 960
    depth: int = 32
    mlp_dim: int = 2560
    num_heads: int = 15
    num_kv_heads: int = 5
    head_dim: int = 64
    vocab_size: int = 49280
    rms_norm_eps: float = 1e-5

    def __post_init__(self) -> None:
        for name in ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim", "vocab_size"):
            _need_int(f"text.{name}", getattr(self, name))
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"text.num_heads ({self.num_heads}) must be a multiple of num_kv_heads ({self.num_kv_heads})")
        if self.head_dim % 2:
            raise ValueError(f"text.head_dim must be even (RoPE rotates pairs), got {self.head_dim}")
        if not isinstance(self.rms_norm_eps, (int, float)) or isinstance(self.rms_norm_eps, bool) or not self.rms_norm_eps > 0:
            raise ValueError(f"text.rms_norm_eps must be a number > 0, got {self.rms_norm_eps!r}")


def expert_mlp_dim(width: int, multiplier: int = 4, multiple_of: int = 256) -> int:
    """LeRobot's ``get_intermediate_size`` (``smolvlm_with_expert.py``): 720 -> 2048."""
    hidden = int(2 * width / 3)
    hidden = int(multiplier * hidden)
    return multiple_of * ((hidden + multiple_of - 1) // multiple_of)


def vlm_from_hf_config(data: Mapping[str, Any]) -> tuple[SiglipConfig, DecoderConfig, int]:
    """(vision, text, scale_factor) from a HF SmolVLM ``config.json`` (``model_type`` smolvlm)."""
    if not isinstance(data, Mapping) or "vision_config" not in data or "text_config" not in data:
        raise ValueError("a SmolVLM config.json needs 'vision_config' and 'text_config' objects")
    v, t = data["vision_config"], data["text_config"]
    if v.get("hidden_act", "gelu_pytorch_tanh") != "gelu_pytorch_tanh" or t.get("hidden_act", "silu") != "silu":
        raise ValueError(f"SmolVLA needs gelu_pytorch_tanh vision and silu text activations, got {v.get('hidden_act')!r}/{t.get('hidden_act')!r}")
    vision = SiglipConfig(
        hidden_size=int(v["hidden_size"]), intermediate_size=int(v["intermediate_size"]),
        num_hidden_layers=int(v["num_hidden_layers"]), num_attention_heads=int(v["num_attention_heads"]),
        patch_size=int(v["patch_size"]), image_size=int(v["image_size"]), layer_norm_eps=float(v.get("layer_norm_eps", 1e-6)),
    )
    heads = int(t["num_attention_heads"])
    text = DecoderConfig(
        width=int(t["hidden_size"]), depth=int(t["num_hidden_layers"]), mlp_dim=int(t["intermediate_size"]),
        num_heads=heads, num_kv_heads=int(t.get("num_key_value_heads", heads)),
        head_dim=int(t.get("head_dim") or int(t["hidden_size"]) // heads), vocab_size=int(t["vocab_size"]),
        rms_norm_eps=float(t.get("rms_norm_eps", 1e-5)),
    )
    return vision, text, int(data.get("scale_factor", 4))


@dataclass(frozen=True)
class SmolVLAConfig:
    """SmolVLA as LeRobot 0.6.1 runs it for inference (``configuration_smolvla.py`` defaults).

    Attributes:
        vision / text / scale_factor: SmolVLM2's SigLIP tower, its full text model (``depth``
            32; SmolVLA keeps the first ``num_vlm_layers``) and the pixel-shuffle factor.
        cameras: ``config.image_features`` in order (LIBERO: image = agentview, image2 = wrist).
        state_dim / action_dim: the checkpoint's state and action features (LIBERO 8 / 7),
            zero-padded to ``max_state_dim`` / cut from ``max_action_dim``.
        chunk_size / n_action_steps: actions per chunk and how many of them run before the
            next query (LeRobot's queue).
        pad_language_to: ``"max_length"`` (``smolvla_base`` and its fine-tunes: pad to
            ``tokenizer_max_length``) or ``"longest"`` (``SmolVLAConfig``'s default).
        resize_imgs_with_padding: (width, height) the frames are resized-with-pad to.
        drop_masked_slots: remove prefix positions no query may read (text padding, empty
            cameras) before layer 0, positions kept: exact (they are masked keys).
    """

    vision: SiglipConfig = field(default_factory=lambda: SiglipConfig(
        hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12, patch_size=16, image_size=512))
    text: DecoderConfig = field(default_factory=DecoderConfig)
    scale_factor: int = 4
    cameras: tuple[str, ...] = LIBERO_CAMERAS
    state_dim: int = 8
    action_dim: int = 7
    chunk_size: int = 50
    n_action_steps: int = 50
    max_state_dim: int = 32
    max_action_dim: int = 32
    num_steps: int = 10
    tokenizer_max_length: int = 48
    pad_language_to: str = "max_length"
    resize_imgs_with_padding: tuple[int, int] = (512, 512)
    empty_cameras: int = 0
    num_vlm_layers: int = 16
    num_expert_layers: int = -1
    self_attn_every_n_layers: int = 2
    expert_width_multiplier: float = 0.75
    attention_mode: str = "cross_attn"
    min_period: float = 4e-3
    max_period: float = 4.0
    rope_theta: float = 10000.0  # LeRobot's apply_rope, not the text config's 100000
    drop_masked_slots: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "resize_imgs_with_padding", tuple(self.resize_imgs_with_padding))
        for name in ("scale_factor", "state_dim", "action_dim", "chunk_size", "n_action_steps", "max_state_dim",
                     "max_action_dim", "num_steps", "tokenizer_max_length", "num_vlm_layers", "self_attn_every_n_layers"):
            _need_int(name, getattr(self, name))
        _need_int("empty_cameras", self.empty_cameras, 0)
        if not self.cameras or not all(isinstance(c, str) and c for c in self.cameras):
            raise ValueError(f"cameras must be a non-empty tuple of feature names, got {self.cameras!r}")
        if self.n_action_steps > self.chunk_size:
            raise ValueError(f"n_action_steps must be in [1, chunk_size={self.chunk_size}], got {self.n_action_steps}")
        if self.state_dim > self.max_state_dim or self.action_dim > self.max_action_dim:
            raise ValueError(f"state_dim/action_dim ({self.state_dim}/{self.action_dim}) must be <= max_state_dim/"
                             f"max_action_dim ({self.max_state_dim}/{self.max_action_dim})")
        if self.pad_language_to not in ("max_length", "longest"):
            raise ValueError(f"pad_language_to must be 'max_length' or 'longest', got {self.pad_language_to!r}")
        if self.attention_mode != "cross_attn":
            raise ValueError(f"attention_mode must be 'cross_attn' (what smolvla_base uses), got {self.attention_mode!r}")
        if self.num_vlm_layers > self.text.depth:
            raise ValueError(f"num_vlm_layers must be in [1, text.depth={self.text.depth}], got {self.num_vlm_layers}")
        if self.num_expert_layers not in (-1, self.num_vlm_layers):
            raise ValueError(f"num_expert_layers must be -1 or num_vlm_layers ({self.num_vlm_layers}): expert layer i "
                             f"reads VLM layer i; got {self.num_expert_layers}")
        grid = self.vision.grid
        if grid % self.scale_factor:
            raise ValueError(f"the vision grid ({grid}) must be a multiple of scale_factor ({self.scale_factor})")
        if len(self.resize_imgs_with_padding) != 2 or any(
            isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in self.resize_imgs_with_padding):
            raise ValueError(f"resize_imgs_with_padding must be (width, height) positive integers, got {self.resize_imgs_with_padding!r}")
        if self.resize_imgs_with_padding != (self.vision.image_size, self.vision.image_size):
            raise ValueError(f"resize_imgs_with_padding must be ({self.vision.image_size}, {self.vision.image_size}) "
                             f"(the tower's image size), got {self.resize_imgs_with_padding}")
        if self.expert_width % 2:
            raise ValueError(f"the expert width ({self.expert_width}) must be even (sine-cosine time embedding)")

    # ------------------------------------------------------------------ presets
    @classmethod
    def full(cls, **changes: Any) -> "SmolVLAConfig":
        """``lerobot/smolvla_base``'s geometry (SmolVLM2-500M, 16 of 32 text layers), LIBERO features."""
        return replace(cls(), **changes)

    @classmethod
    def tiny(cls, **changes: Any) -> "SmolVLAConfig":
        """A ~3 MB model with the real token geometry (512 px, patch 16, shuffle 4: 64 tokens a
        camera; GQA 3:1; 16 kept of 32 text layers), as the golden's small VLM."""
        base = cls(
            vision=SiglipConfig(hidden_size=64, intermediate_size=256, num_hidden_layers=2, num_attention_heads=4,
                                patch_size=16, image_size=512),
            text=DecoderConfig(width=96, depth=32, mlp_dim=256, num_heads=6, num_kv_heads=2, head_dim=16, vocab_size=624),
        )
        return replace(base, **changes)

    # ------------------------------------------------------------------ derived
    @property
    def grid(self) -> int:
        """Superpatches a side after the pixel shuffle (512/16/4 = 8)."""
        return self.vision.grid // self.scale_factor

    @property
    def tokens_per_camera(self) -> int:
        return self.grid * self.grid

    @property
    def num_views(self) -> int:
        """Camera slots: the checkpoint's cameras plus the empty ones LeRobot adds."""
        return len(self.cameras) + self.empty_cameras

    @property
    def expert_width(self) -> int:
        return int(self.text.width * self.expert_width_multiplier)

    @property
    def expert(self) -> DecoderConfig:
        """The expert: the text config at ``expert_width``, its own MLP, the same heads."""
        return replace(self.text, width=self.expert_width, mlp_dim=expert_mlp_dim(self.expert_width),
                       depth=self.num_vlm_layers)

    def is_cross_layer(self, layer: int) -> bool:
        """Expert layer ``layer`` cross-attends to VLM layer ``layer`` (odd ones by default)."""
        return layer % self.self_attn_every_n_layers != 0

    # ------------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        return {"team_vla_smolvla": 1, **asdict(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "SmolVLAConfig":
        d = dict(data)
        d.pop("team_vla_smolvla", None)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown SmolVLAConfig field(s) {unknown}; known fields: {sorted(known)}")
        if isinstance(d.get("vision"), Mapping):
            d["vision"] = SiglipConfig.from_dict(d["vision"])
        if isinstance(d.get("text"), Mapping):
            d["text"] = DecoderConfig(**d["text"])
        return cls(**d)

    def with_(self, **changes: Any) -> "SmolVLAConfig":
        return replace(self, **changes)
