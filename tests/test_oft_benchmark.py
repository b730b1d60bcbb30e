"""The forward benchmark script (tiny config) and the fast random init it relies on."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import torch

from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "oft_forward.py"


def _load_script():
    spec = importlib.util.spec_from_file_location("oft_forward", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_benchmark_tiny_writes_stage_and_layer_split(tmp_path: Path, capsys) -> None:
    out = tmp_path / "bench.json"
    result = _load_script().main(["--config", "tiny", "--repeats", "2", "--warmup", "1", "--json", str(out)])
    saved = json.loads(out.read_text())
    assert saved["config"] == "tiny" and saved["dtype"] == "bf16" and saved["repeats"] == 2
    assert set(saved["stages"]) == {"preprocess", "vision", "projector", "backbone", "head", "total"}
    assert len(saved["layers"]) == OFTConfig.tiny().text.num_hidden_layers
    for st in saved["stages"].values():
        assert len(st["all_ms"]) == 2 and st["p90_ms"] >= st["median_ms"] >= st["min_ms"] >= 0
    parts = sum(saved["stages"][s]["median_ms"] for s in ("vision", "projector", "backbone", "head"))
    assert parts <= saved["stages"]["total"]["median_ms"] * 1.01
    assert result["seq_len"] == saved["seq_len"]
    printed = capsys.readouterr().out
    assert "backbone per layer" in printed and "layer 01" in printed


def test_fast_random_init_is_deterministic_and_well_scaled() -> None:
    cfg = OFTConfig.tiny()
    a = OpenVLAOFT.random(cfg, seed=3, dtype=torch.bfloat16, fast=True)
    b = OpenVLAOFT.random(cfg, seed=3, dtype=torch.bfloat16, fast=True)
    c = OpenVLAOFT.random(cfg, seed=4, dtype=torch.bfloat16, fast=True)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    w = "language_model.model.layers.0.mlp.up_proj.weight"
    assert not torch.equal(sa[w], sc[w])
    assert abs(sa[w].float().std().item() * 128**0.5 - 1.0) < 0.05  # 1/sqrt(fan_in) scale
    norm = sa["language_model.model.norm.weight"].float()
    assert abs(norm.mean().item() - 1.0) < 0.05 and norm.std().item() < 0.2
    assert sa["projector.fc1.bias"].float().abs().max().item() < 0.2
    ids = torch.tensor([[1, 500, 600, 29871]])
    out = a.forward_tokens(ids, torch.randn(1, 12, 224, 224), torch.zeros(1, 8))
    assert out.normalized_actions.dtype == torch.bfloat16 and bool(torch.isfinite(out.normalized_actions).all())


def test_recipe_random_model_seed_changes_weights() -> None:
    cfg = OFTConfig.tiny()
    a, b = OpenVLAOFT.random(cfg, seed=0), OpenVLAOFT.random(cfg, seed=1)
    name = "projector.fc2.weight"
    assert not torch.equal(a.state_dict()[name], b.state_dict()[name])
    assert torch.equal(OpenVLAOFT.random(cfg, seed=1).state_dict()[name], b.state_dict()[name])
