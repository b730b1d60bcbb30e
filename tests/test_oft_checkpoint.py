"""Strict, read-only checkpoint loading and its error messages."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT
from team_vla.models.prismatic.checkpoint import expected_names_shapes, unused_pattern


def _tree_digest(folder: Path) -> dict[str, tuple[str, int]]:
    return {
        str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture()
def tiny_copy(tiny_checkpoint: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(tiny_checkpoint, tmp_path / "ckpt"))


def _inputs(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    ids = torch.cat([torch.tensor([1]), torch.randint(100, 31000, (12,), generator=g), torch.tensor([29973, 13, 3744, 29901])])
    return ids[None], torch.randn(1, 12, 224, 224, generator=g), torch.rand(1, 8, generator=g) * 2 - 1


# ---------------------------------------------------------------------------- full-size names
def test_full_size_meta_model_has_the_official_names_and_shapes(golden_dir: Path) -> None:
    ref = json.loads((golden_dir / "names_shapes_full.json").read_text())
    with torch.device("meta"):
        model = OpenVLAOFT(OFTConfig.full_size())
    got = expected_names_shapes(model)
    used = {p["name"]: tuple(p["shape"]) for p in ref["vla"] if not p.get("unused_at_inference")}
    unused = {p["name"] for p in ref["vla"] if p.get("unused_at_inference")}
    assert got["vla"] == used
    assert len(used) + len(unused) == ref["counts"]["num_tensors_vla"] == 982
    for group in ("action_head", "proprio_projector"):
        want = {p["name"]: tuple(p["shape"]) for p in ref[group]["params"]}
        assert got[group] == want
        assert all(p["checkpoint_name"] == "module." + p["name"] for p in ref[group]["params"])
    # the loader's "skip knowingly" rule is exactly the documented unused set
    pattern = unused_pattern(model)
    assert {p["name"] for p in ref["vla"] if pattern.match(p["name"])} == unused
    n_used = sum(torch.Size(s).numel() for s in used.values())
    assert n_used == ref["counts"]["vla_params"] - ref["counts"]["vla_params_unused_at_inference"]


# ---------------------------------------------------------------------------- round trip
def test_tiny_folder_loads_and_equals_the_random_model(tiny_checkpoint: Path) -> None:
    before = _tree_digest(tiny_checkpoint)
    loaded = OpenVLAOFT.from_pretrained(tiny_checkpoint, dtype=torch.float32)
    reference = OpenVLAOFT.random(OFTConfig.tiny(), seed=0)
    for (n1, p1), (n2, p2) in zip(loaded.state_dict().items(), reference.state_dict().items()):
        assert n1 == n2 and torch.equal(p1, p2), n1
    ids, pv, pr = _inputs()
    a, b = loaded.forward_tokens(ids, pv, pr), reference.forward_tokens(ids, pv, pr)
    assert torch.equal(a.normalized_actions, b.normalized_actions)
    assert _tree_digest(tiny_checkpoint) == before


def test_loading_and_running_never_touch_the_folder(small_checkpoint: Path, golden_dir: Path) -> None:
    before = _tree_digest(small_checkpoint)
    model = OpenVLAOFT.from_pretrained(small_checkpoint, dtype=torch.float32)
    g = load_file(str(golden_dir / "small.safetensors"))
    model.forward_tokens(g["input_ids"], g["pixel_values"], g["proprio"][None])
    OpenVLAOFT.from_pretrained(small_checkpoint, dtype=torch.bfloat16)
    assert _tree_digest(small_checkpoint) == before  # same files, same bytes, same mtimes


def test_single_file_checkpoint_and_bf16_dtype(tiny_copy: Path) -> None:
    sd: dict[str, torch.Tensor] = {}
    for shard in sorted(tiny_copy.glob("model-*.safetensors")):
        sd.update(load_file(str(shard)))
        shard.unlink()
    (tiny_copy / "model.safetensors.index.json").unlink()
    save_file(sd, str(tiny_copy / "model.safetensors"))
    model = OpenVLAOFT.from_pretrained(tiny_copy, dtype=torch.bfloat16)
    assert all(p.dtype == torch.bfloat16 for p in model.parameters())
    assert not any(p.is_meta for p in model.parameters())


def test_unused_tensors_are_skipped_knowingly(tiny_copy: Path) -> None:
    shard = tiny_copy / "model-00002-of-00002.safetensors"
    sd = load_file(str(shard))
    extra = {
        "language_model.lm_head.weight": torch.zeros(32064, 128),
        "vision_backbone.featurizer.blocks.2.attn.qkv.weight": torch.zeros(288, 96),
        "vision_backbone.featurizer.norm.weight": torch.zeros(96),
        "vision_backbone.fused_featurizer.attn_pool.latent": torch.zeros(1, 1, 96),
    }
    sd.update(extra)
    save_file(sd, str(shard))
    index_path = tiny_copy / "model.safetensors.index.json"
    index = json.loads(index_path.read_text())
    index["weight_map"].update({k: shard.name for k in extra})
    index_path.write_text(json.dumps(index))
    model = OpenVLAOFT.from_pretrained(tiny_copy, dtype=torch.float32)
    assert "language_model.lm_head.weight" not in model.state_dict()


# ---------------------------------------------------------------------------- bad folders
def test_missing_shard(tiny_copy: Path) -> None:
    (tiny_copy / "model-00002-of-00002.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="model-00002-of-00002.safetensors"):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_missing_tensor(tiny_copy: Path) -> None:
    shard = tiny_copy / "model-00002-of-00002.safetensors"
    sd = load_file(str(shard))
    del sd["language_model.model.norm.weight"]
    save_file(sd, str(shard))
    with pytest.raises(ValueError, match="language_model.model.norm.weight"):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_wrong_shape(tiny_copy: Path) -> None:
    shard = tiny_copy / "model-00002-of-00002.safetensors"
    sd = load_file(str(shard))
    name = "language_model.model.layers.1.mlp.up_proj.weight"
    assert name in sd
    sd[name] = torch.zeros(10, 128)
    save_file(sd, str(shard))
    with pytest.raises(ValueError, match=r"up_proj.weight.*\[10, 128\].*\[344, 128\]"):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_extra_unknown_tensor(tiny_copy: Path) -> None:
    shard = tiny_copy / "model-00001-of-00002.safetensors"
    sd = load_file(str(shard))
    sd["vision_backbone.featurizer.mystery.weight"] = torch.zeros(3)
    save_file(sd, str(shard))
    with pytest.raises(ValueError, match="mystery.weight"):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_extra_unknown_head_tensor(tiny_copy: Path) -> None:
    path = next(tiny_copy.glob("proprio_projector--*_checkpoint.pt"))
    sd = torch.load(path, weights_only=True)
    sd["module.fc3.weight"] = torch.zeros(2, 2)
    torch.save(sd, path)
    with pytest.raises(ValueError, match="fc3.weight"):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_missing_statistics_key(tiny_copy: Path) -> None:
    stats = json.loads((tiny_copy / "dataset_statistics.json").read_text())
    del stats["libero_goal_no_noops"]
    (tiny_copy / "dataset_statistics.json").write_text(json.dumps(stats))
    with pytest.raises(ValueError, match="libero_goal_no_noops.*libero_10_no_noops"):
        OpenVLAOFT.from_pretrained(tiny_copy, unnorm_key="libero_goal_no_noops")
    model = OpenVLAOFT.from_pretrained(tiny_copy)  # still loads without a key ...
    with pytest.raises(ValueError, match="unnorm_key"):  # ... but several keys need a choice
        model.resolve_unnorm_key(None)


def test_malformed_statistics(tiny_copy: Path) -> None:
    stats = json.loads((tiny_copy / "dataset_statistics.json").read_text())
    stats["libero_10_no_noops"]["action"]["q99"] = [1.0, 2.0]
    (tiny_copy / "dataset_statistics.json").write_text(json.dumps(stats))
    with pytest.raises(ValueError, match=r"libero_10_no_noops.*q99"):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_missing_statistics_file(tiny_copy: Path) -> None:
    (tiny_copy / "dataset_statistics.json").unlink()
    with pytest.raises(FileNotFoundError, match="dataset_statistics.json"):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_missing_config(tiny_copy: Path) -> None:
    (tiny_copy / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json"):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_corrupt_config(tiny_copy: Path) -> None:
    (tiny_copy / "config.json").write_text('{"timm_model_ids": [')
    with pytest.raises(ValueError, match="config.json"):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_corrupt_pt(tiny_copy: Path) -> None:
    path = next(tiny_copy.glob("action_head--*_checkpoint.pt"))
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match=path.name):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_missing_head_file(tiny_copy: Path) -> None:
    next(tiny_copy.glob("action_head--*_checkpoint.pt")).unlink()
    with pytest.raises(FileNotFoundError, match="action_head"):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_corrupt_safetensors(tiny_copy: Path) -> None:
    shard = tiny_copy / "model-00001-of-00002.safetensors"
    shard.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{garbage")
    with pytest.raises(ValueError, match=shard.name):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_index_lists_a_tensor_its_shard_lacks(tiny_copy: Path) -> None:
    index_path = tiny_copy / "model.safetensors.index.json"
    index = json.loads(index_path.read_text())
    index["weight_map"]["language_model.model.norm.weight"] = "model-00001-of-00002.safetensors"
    index_path.write_text(json.dumps(index))
    with pytest.raises(ValueError, match="language_model.model.norm.weight"):
        OpenVLAOFT.from_pretrained(tiny_copy)


def test_not_a_folder(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nowhere"):
        OpenVLAOFT.from_pretrained(tmp_path / "nowhere")
    with pytest.raises(ValueError, match="dtype"):
        OpenVLAOFT.from_pretrained(tmp_path, dtype=torch.int8)
