"""Batches equal single calls; the high-level entry; statistics handling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from team_vla.compress.layout import Role
from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT
from team_vla.models.prismatic.config import TEMPLATE_SUFFIX
from team_vla.models.prismatic.stats import LIBERO_KEYS

#: batch vs single, float32: reordered sums of the 2-layer tiny model (tests/bounds.py: 4 * sqrt(600) *
#: 2**-24 = 5.8e-6 relative), atol on O(1) actions
TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def tiny() -> OpenVLAOFT:
    return OpenVLAOFT.random(OFTConfig.tiny(), seed=0)


def _prompt(n_task: int, seed: int) -> list[int]:
    g = torch.Generator().manual_seed(seed)
    return [1, *torch.randint(100, 31000, (n_task,), generator=g).tolist(), *TEMPLATE_SUFFIX]


def _padded(prompts: list[list[int]]) -> tuple[torch.Tensor, torch.Tensor]:
    t = max(len(p) for p in prompts)
    ids = torch.full((len(prompts), t), 32000, dtype=torch.long)
    mask = torch.zeros((len(prompts), t), dtype=torch.long)
    for i, p in enumerate(prompts):
        ids[i, : len(p)] = torch.tensor(p)
        mask[i, : len(p)] = 1
    return ids, mask


def test_batch_of_three_equals_three_single_calls(tiny: OpenVLAOFT) -> None:
    prompts = [_prompt(4, 1), _prompt(19, 2), _prompt(11, 3)]
    ids, mask = _padded(prompts)
    g = torch.Generator().manual_seed(5)
    pv = torch.randn(3, 12, 224, 224, generator=g)
    pr = torch.rand(3, 8, generator=g) * 2 - 1
    batch = tiny.forward_tokens(ids, pv, pr, attention_mask=mask)
    assert batch.normalized_actions.shape == (3, 8, 7)
    lengths = batch.layout.lengths().tolist()
    assert lengths == [len(p) + 513 + 57 for p in prompts]
    for i, p in enumerate(prompts):
        one = tiny.forward_tokens(torch.tensor([p]), pv[i : i + 1], pr[i : i + 1])
        torch.testing.assert_close(batch.normalized_actions[i], one.normalized_actions[0], **TOL)
        torch.testing.assert_close(batch.actions_hidden_states[i], one.actions_hidden_states[0], **TOL)
        n = lengths[i]
        torch.testing.assert_close(batch.final_hidden_states[i, :n], one.final_hidden_states[0], **TOL)
        torch.testing.assert_close(batch.projected_patch_embeddings[i], one.projected_patch_embeddings[0], **TOL)
        assert bool((batch.layout.roles[i, n:] == int(Role.PAD)).all())
        assert torch.equal(batch.layout.roles[i, :n], one.layout.roles[0])


def test_unpadded_batch_equals_single_calls(tiny: OpenVLAOFT) -> None:
    prompts = [_prompt(7, 11), _prompt(7, 12)]
    g = torch.Generator().manual_seed(6)
    pv, pr = torch.randn(2, 12, 224, 224, generator=g), torch.rand(2, 8, generator=g)
    batch = tiny.forward_tokens(torch.tensor(prompts), pv, pr)
    for i in range(2):
        one = tiny.forward_tokens(torch.tensor([prompts[i]]), pv[i : i + 1], pr[i : i + 1])
        torch.testing.assert_close(batch.normalized_actions[i], one.normalized_actions[0], **TOL)


def test_default_and_given_instruction_roles(tiny: OpenVLAOFT) -> None:
    p = _prompt(6, 4)
    pv, pr = torch.zeros(1, 12, 224, 224), torch.zeros(1, 8)
    out = tiny.forward_tokens(torch.tensor([p]), pv, pr)
    roles = out.layout.roles[0].tolist()
    expect = [Role.BOS] + [Role.VISUAL] * 512 + [Role.PROPRIO] + [Role.INSTRUCTION] * 6 + [Role.TEMPLATE] * 5
    expect += [Role.ACTION] * 56 + [Role.STOP]
    assert roles == [int(r) for r in expect]
    assert out.layout.visual_per_view().tolist() == [[256, 256]]
    inst = torch.zeros(1, len(p), dtype=torch.bool)
    inst[0, 3:5] = True
    out2 = tiny.forward_tokens(torch.tensor([p]), pv, pr, instruction_mask=inst)
    assert out2.layout.count(Role.INSTRUCTION).tolist() == [2]
    assert torch.nonzero(out2.layout.mask(Role.INSTRUCTION)[0]).flatten().tolist() == [516, 517]
    torch.testing.assert_close(out2.normalized_actions, out.normalized_actions, rtol=0, atol=0)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"input_ids": torch.tensor([[5, 6, 29871]])}, "BOS"),
        ({"attention_mask": torch.tensor([[0, 1, 1, 1]])}, "right-padded"),
        ({"proprio": torch.zeros(1, 7)}, "proprio"),
        ({"pixel_values": torch.zeros(1, 6, 224, 224)}, "pixel_values"),
        ({"input_ids": torch.tensor([[1, 40000, 29871, 2]])}, "outside"),
        ({"instruction_mask": torch.zeros(1, 3, dtype=torch.bool)}, "instruction_mask"),
    ],
)
def test_bad_low_level_inputs(tiny: OpenVLAOFT, kwargs: dict, field: str) -> None:
    args = {
        "input_ids": torch.tensor([[1, 500, 600, 29871]]),
        "pixel_values": torch.zeros(1, 12, 224, 224),
        "proprio": torch.zeros(1, 8),
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        tiny.forward_tokens(**args)


# ---------------------------------------------------------------------------- high level
def _frames(seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(2)]


def test_predict_action_equals_the_low_level_pipeline(tiny: OpenVLAOFT) -> None:
    frames, text = _frames(0), "put the black bowl on the plate"
    raw = np.array([0.1, -0.2, 5.0, 0.3, -9.0, 0.2, 0.01, -0.02])  # two dims get clipped
    actions = tiny.predict_action(frames, text, raw, unnorm_key="libero_goal_no_noops")
    assert actions.shape == (8, 7) and actions.dtype == np.float64
    proc = tiny.processor([frames], [text])
    norm = tiny.normalize_proprio(raw, "libero_goal_no_noops")
    assert norm[2] == 1.0 and norm[4] == -1.0
    out = tiny.forward_tokens(
        proc["input_ids"], proc["pixel_values"], torch.from_numpy(norm).float()[None],
        proc["attention_mask"], proc["instruction_mask"],
    )
    want = tiny.unnormalize_actions(out.normalized_actions[0].numpy(), "libero_goal_no_noops")
    np.testing.assert_allclose(actions, want, rtol=0, atol=1e-12)  # the same float64 affine map: ulps of 1
    np.testing.assert_array_equal(actions[:, 6], out.normalized_actions[0, :, 6].double().numpy())  # gripper raw
    n_task = int(proc["instruction_mask"].sum())
    assert tiny.last_stats.visual_in == [512]
    assert out.layout.count(Role.INSTRUCTION).tolist() == [n_task]


def test_predict_action_batch_equals_single_calls(tiny: OpenVLAOFT) -> None:
    texts = ["pick up the ketchup", "open the top drawer of the cabinet and put the bowl inside", "stack the bowls"]
    frames = [_frames(i) for i in range(3)]
    raw = np.random.default_rng(9).normal(size=(3, 8)) * 0.3
    batch = tiny.predict_action(frames, texts, raw, unnorm_key="libero_10_no_noops")
    assert batch.shape == (3, 8, 7)
    for i in range(3):
        one = tiny.predict_action(frames[i], texts[i], raw[i], unnorm_key="libero_10_no_noops")
        np.testing.assert_allclose(batch[i], one, **TOL)


def test_predict_action_input_errors(tiny: OpenVLAOFT) -> None:
    with pytest.raises(ValueError, match="unnorm_key"):
        tiny.predict_action(_frames(0), "go", np.zeros(8))  # four LIBERO keys: must choose
    with pytest.raises(ValueError, match="views"):
        tiny.predict_action(_frames(0)[:1], "go", np.zeros(8), unnorm_key=LIBERO_KEYS[0])
    with pytest.raises(ValueError, match="proprio"):
        tiny.predict_action(_frames(0), "go", np.zeros(7), unnorm_key=LIBERO_KEYS[0])


def test_folder_without_tokenizer_loads_but_high_level_says_what_is_missing(tiny_checkpoint: Path) -> None:
    model = OpenVLAOFT.from_pretrained(tiny_checkpoint, dtype=torch.float32, unnorm_key="libero_spatial_no_noops")
    out = model.forward_tokens(torch.tensor([_prompt(3, 0)]), torch.zeros(1, 12, 224, 224), torch.zeros(1, 8))
    assert out.normalized_actions.shape == (1, 8, 7)
    with pytest.raises(FileNotFoundError, match="tokenizer.json"):
        model.predict_action(_frames(0), "go", np.zeros(8))


def test_statistics_maths_match_the_golden_inputs(small_checkpoint: Path, golden_dir: Path) -> None:
    model = OpenVLAOFT.from_pretrained(small_checkpoint, dtype=torch.float32)
    g = load_file(str(golden_dir / "small.safetensors"))
    assert model.resolve_unnorm_key() == "libero_spatial_no_noops"  # the only key
    norm = model.normalize_proprio(g["proprio_raw"].double().numpy())
    # the golden values are float32 (7 digits): half an ulp of O(1) values is 6e-8; 1e-6 for the float32 stats
    np.testing.assert_allclose(norm, g["proprio"].double().numpy(), rtol=0, atol=1e-6)
    actions = model.unnormalize_actions(g["normalized_actions"].double().numpy())
    np.testing.assert_allclose(actions, g["actions"].double().numpy(), rtol=0, atol=1e-6)
