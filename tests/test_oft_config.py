"""OFTConfig: reading official config.json files with transformers 4.40.1 defaults."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

from team_vla.models.openvla_oft import LLAMA_4_40_1_DEFAULTS, LlamaTextConfig, OFTConfig, OpenVLAOFT


def test_full_size_preset_equals_official_config_json(golden_dir: Path) -> None:
    d = json.loads((golden_dir / "checkpoint_config_full_size.json").read_text())
    parsed = OFTConfig.from_checkpoint_dict(d)
    preset = OFTConfig.full_size()
    assert parsed.with_(norm_stats=None) == preset
    t = preset.text
    assert (t.hidden_size, t.intermediate_size, t.num_hidden_layers, t.num_attention_heads) == (4096, 11008, 32, 32)
    assert (t.num_key_value_heads, t.vocab_size, t.rms_norm_eps, t.rope_theta) == (32, 32064, 1e-6, 10000.0)
    assert t.max_position_embeddings == 2048 and not t.attention_bias and t.hidden_act == "silu"
    # the names_shapes file states the same text config
    ref = json.loads((golden_dir / "names_shapes_full.json").read_text())["text_config"]
    for k, v in ref.items():
        assert getattr(t, k) == v, k
    assert preset.num_images == 2 and (preset.proprio_dim, preset.chunk, preset.action_dim) == (8, 8, 7)


def test_small_text_config_resolved_like_the_official_run(golden_dir: Path) -> None:
    d = json.loads((golden_dir / "checkpoint_config_small.json").read_text())
    resolved = json.loads((golden_dir / "config_small.json").read_text())["text_config"]
    t = OFTConfig.from_checkpoint_dict(d).text
    for k, v in resolved.items():
        if k in ("rope_scaling",):
            assert v is None
            continue
        assert getattr(t, k) == v, k


def test_text_defaults_are_4_40_1_not_installed_transformers() -> None:
    t = LlamaTextConfig.from_dict({})
    assert t.rms_norm_eps == 1e-6 and t.vocab_size == 32000 and t.num_key_value_heads == 32
    assert LLAMA_4_40_1_DEFAULTS["rms_norm_eps"] == 1e-6
    t2 = LlamaTextConfig.from_dict({"num_attention_heads": 8, "hidden_size": 512})
    assert t2.num_key_value_heads == 8  # None means "= heads"


def test_text_diff_round_trip(golden_dir: Path) -> None:
    for case in ("small", "full_size"):
        d = json.loads((golden_dir / f"checkpoint_config_{case}.json").read_text())
        cfg = OFTConfig.from_checkpoint_dict(d)
        assert cfg.text.to_diff_dict() == d["text_config"]
        again = OFTConfig.from_checkpoint_dict(cfg.to_checkpoint_dict())
        assert again == cfg


def test_tiny_preset_keeps_the_real_token_geometry() -> None:
    cfg = OFTConfig.tiny()
    assert OFTConfig.from_checkpoint_dict(cfg.to_checkpoint_dict()) == cfg
    with torch.device("meta"):
        model = OpenVLAOFT(cfg)
    assert model.vision_backbone.grid == 16 and model.vision_backbone.patches_per_image == 256
    assert model.vision_backbone.fused_featurizer.num_prefix_tokens == 0  # SigLIP path
    assert model.vision_backbone.featurizer.num_prefix_tokens == 5  # cls + 4 registers
    assert 64 <= cfg.text.hidden_size <= 256 and 2 <= cfg.text.num_hidden_layers <= 4


@pytest.mark.parametrize(
    "change, field",
    [
        ({"timm_model_ids": ["only_one"]}, "timm_model_ids"),
        ({"image_sizes": [224]}, "image_sizes"),
        ({"use_fused_vision_backbone": False}, "use_fused_vision_backbone"),
        ({"text_config": {"hidden_act": "gelu"}}, "hidden_act"),
        ({"text_config": {"rope_scaling": {"type": "linear", "factor": 2.0}}}, "rope_scaling"),
        ({"text_config": {"hidden_size": 100, "num_attention_heads": 3}}, "hidden_size"),
        ({"text_config": {"rms_norm_eps": -1}}, "rms_norm_eps"),
        ({"text_config": "nope"}, "text_config"),
    ],
)
def test_bad_config_fields_name_the_field(golden_dir: Path, change: dict, field: str) -> None:
    d = json.loads((golden_dir / "checkpoint_config_small.json").read_text())
    d.update(change)
    with pytest.raises(ValueError, match=field):
        OFTConfig.from_checkpoint_dict(d)


def test_missing_required_field_and_bad_json(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="timm_model_ids"):
        OFTConfig.from_checkpoint_dict({"image_sizes": [224, 224], "text_config": {}})
    bad = tmp_path / "config.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="config.json"):
        OFTConfig.from_json(bad)
    with pytest.raises(FileNotFoundError, match="nothing.json"):
        OFTConfig.from_json(tmp_path / "nothing.json")


def test_config_fields_validated() -> None:
    with pytest.raises(ValueError, match="chunk"):
        OFTConfig.tiny().with_(chunk=0)
    with pytest.raises(ValueError, match="num_images"):
        OFTConfig.tiny().with_(num_images=0)
    assert asdict(OFTConfig.tiny())["text"]["hidden_size"] == 128
