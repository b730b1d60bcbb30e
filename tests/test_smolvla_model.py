"""SmolVLA on its own: random tiny models, the folder round trip, batches, bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from team_vla.models.smolvla import SmolVLA, SmolVLAConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny() -> SmolVLA:
    return SmolVLA.random(SmolVLAConfig.tiny(), seed=3)


def make_inputs(model: SmolVLA, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random frames of LIBERO's size, two tasks of different lengths, random state and noise."""
    g = np.random.default_rng(seed)
    frames = [[g.integers(0, 256, (360, 360, 3), dtype=np.uint8) for _ in model.config.cameras] for _ in range(batch)]
    tasks = [["put the bowl on the plate", "open the top drawer of the cabinet and put the bowl inside"][b % 2]
             for b in range(batch)]
    x = model.preprocess(frames, tasks, g.standard_normal((batch, model.config.state_dim)))
    x["noise"] = torch.from_numpy(g.standard_normal((batch, model.config.chunk_size, model.config.max_action_dim))).float()
    return x


def reorder_bound(model: SmolVLA, steps: int) -> float:
    """How far two float32 runs that differ only in their sums' order may differ (``tests/bounds.py``):
    the layers on the path (tower blocks, prefix layers, every expert layer of every step), the
    widest sum (a tower attention row over the 1024 patches, or the connector's 16 x D inputs)."""
    from bounds import reordered_rel_l2

    cfg = model.config
    layers = cfg.vision.num_hidden_layers + cfg.num_vlm_layers + steps * cfg.num_vlm_layers
    widest = max(cfg.vision.num_patches, cfg.scale_factor**2 * cfg.vision.hidden_size, cfg.text.mlp_dim)
    return reordered_rel_l2(layers, widest)


def rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).norm() / b.double().norm())


def assert_batch_equals_singles(model: SmolVLA, x: dict[str, torch.Tensor], steps: int | None = None) -> None:
    """A batch gives each sample what it gives alone, to the float32 reordering bound."""
    steps = steps or model.config.num_steps
    batch = model.sample_actions(**x, num_steps=steps)
    for i in range(batch.shape[0]):
        one = model.sample_actions(**{k: v[i : i + 1] for k, v in x.items()}, num_steps=steps)
        assert rel_l2(batch[i : i + 1], one) <= reorder_bound(model, steps)  # reordered float32 sums (tests/bounds.py)


def test_smolvla_random_is_deterministic_and_batch_equals_singles(tiny: SmolVLA) -> None:
    x = make_inputs(tiny, 3)
    a, b = tiny.sample_actions(**x, num_steps=2), tiny.sample_actions(**x, num_steps=2)
    assert torch.equal(a, b) and a.shape == (3, 50, 32) and bool(torch.isfinite(a).all())
    assert torch.equal(SmolVLA.random(tiny.config, seed=3).sample_actions(**x, num_steps=2), a)
    assert not torch.equal(SmolVLA.random(tiny.config, seed=4).sample_actions(**x, num_steps=2), a)
    assert_batch_equals_singles(tiny, x, steps=2)


def test_smolvla_save_and_load_round_trip(tiny: SmolVLA, tmp_path) -> None:
    folder = tiny.save_pretrained(tmp_path / "ckpt")
    assert {p.name for p in folder.iterdir()} >= {"config.json", "model.safetensors", "policy_preprocessor.json",
                                                   "policy_postprocessor.json"}
    back = SmolVLA.from_pretrained(folder)
    for k, v in tiny.state_dict().items():
        assert torch.equal(back.state_dict()[k], v), k
    assert back.config == tiny.config
    np.testing.assert_array_equal(back.norm_stats.action_std, tiny.norm_stats.action_std)
    back2 = SmolVLA.from_pretrained(folder, n_action_steps=10)
    assert back2.config.n_action_steps == 10


def test_smolvla_bad_folders_and_inputs_name_the_field(tiny: SmolVLA, tmp_path) -> None:
    folder = tiny.save_pretrained(tmp_path / "ckpt")
    with pytest.raises(ValueError, match="missing .* unexpected"):
        SmolVLA.from_pretrained(folder, vlm_config={"vision_config": {"hidden_size": 32, "intermediate_size": 64,
            "num_hidden_layers": 1, "num_attention_heads": 2, "patch_size": 16, "image_size": 512},
            "text_config": {"hidden_size": 96, "intermediate_size": 256, "num_hidden_layers": 32, "num_attention_heads": 6,
                            "num_key_value_heads": 2, "head_dim": 16, "vocab_size": 624}})
    with pytest.raises(FileNotFoundError, match="tokenizer"):
        SmolVLA.from_pretrained(folder, tokenizer=tmp_path / "nope.json")
    x = make_inputs(tiny, 1)
    with pytest.raises(ValueError, match="images must be"):
        tiny.sample_actions(**{**x, "images": x["images"][:, :1]})
    with pytest.raises(ValueError, match="state must be"):
        tiny.sample_actions(**{**x, "state": x["state"][:, :8]})
    with pytest.raises(ValueError, match=r"token ids must be in \[0, 624\)"):
        tiny.sample_actions(**{**x, "tokens": x["tokens"] + 1000})
    with pytest.raises(ValueError, match="num_steps"):
        tiny.sample_actions(**x, num_steps=0)
    with pytest.raises(ValueError, match="n_action_steps"):
        SmolVLAConfig.tiny(n_action_steps=51)
    with pytest.raises(ValueError, match="pad_language_to"):
        SmolVLAConfig.tiny(pad_language_to="left")
    with pytest.raises(ValueError, match="state must be"):
        tiny.predict_action([np.zeros((360, 360, 3), np.uint8)] * 2, "task", np.zeros(5))
