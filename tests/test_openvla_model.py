"""The facts where the original OpenVLA differs from OFT, each pinned on a tiny random model,
plus strict loading, batching and bad input."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from team_vla import OpenVLA, OpenVLAConfig
from team_vla.compress.base import Compressor, SequenceState
from team_vla.compress.layout import Role, TokenLayout
from team_vla.eval.protocol import gripper_transform
from team_vla.models.openvla.sequence import prefill_segments
from team_vla.models.openvla.tokens import bin_centers, detokenize
from team_vla.models.prismatic.checkpoint import expected_names_shapes, unused_pattern
from team_vla.models.prismatic.recipe import write_official_checkpoint
from team_vla.models.prismatic.stats import synthetic_libero_stats, unnormalize_actions

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tiny models on a shared 2-core machine

TASKS = ["pick up the black bowl", "open the top drawer and put the bowl inside", "turn on the stove"]


@pytest.fixture(scope="module")
def tiny() -> OpenVLA:
    torch.manual_seed(0)
    return OpenVLA.random(OpenVLAConfig.tiny(), seed=0)


def _inputs(model: OpenVLA, tasks: list[str], seed: int = 3) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    frames = [[(torch.rand(256, 256, 3, generator=g) * 255).to(torch.uint8).numpy()] for _ in tasks]
    return model.processor(frames, tasks)


def _run(model: OpenVLA, proc: dict[str, torch.Tensor], **kw):
    return model.forward_tokens(proc["input_ids"], proc["pixel_values"], proc["attention_mask"],
                                proc["instruction_mask"], **kw)


def test_openvla_prefill_is_causal(tiny: OpenVLA) -> None:
    """Changing the last prompt word changes no earlier position's hidden state."""
    proc = _inputs(tiny, TASKS[:1])
    other = {k: v.clone() for k, v in proc.items()}
    other["input_ids"][0, -3] = 500  # a prompt token near the end
    a, b = _run(tiny, proc), _run(tiny, other)
    cut = 1 + 256 + proc["input_ids"].shape[1] - 3 - 1  # the changed token's position
    torch.testing.assert_close(a.prefill_final_hidden_states[:, :cut], b.prefill_final_hidden_states[:, :cut],
                               rtol=0, atol=1e-6)  # causal: only kernel blocking differs (a few ulps)
    assert (a.prefill_final_hidden_states[:, cut:] - b.prefill_final_hidden_states[:, cut:]).abs().max() > 1e-3


def test_openvla_sequence_layout_bos_patches_prompt(tiny: OpenVLA) -> None:
    """[BOS, 256 patches, prompt ids after BOS ending in 29871]; the processor's ids lack 29871."""
    proc = _inputs(tiny, TASKS[:1])
    ids = proc["input_ids"][0].tolist()
    proc_ids = {k: (v[:, :-1] if k != "pixel_values" else v) for k, v in proc.items()}  # drop 29871
    assert ids[-1] == 29871 and ids[0] == 1
    out = _run(tiny, proc_ids)
    emb = tiny.language_model.model.embed_tokens.weight
    x = out.inputs_embeds[0]
    assert x.shape[0] == 1 + 256 + len(ids) - 1 == out.prefill_lengths[0]
    assert torch.equal(x[0], emb[1])
    assert torch.equal(x[1:257], out.projected_patch_embeddings[0])
    assert torch.equal(x[257:], emb[torch.tensor(ids[1:])])
    roles = out.layout.roles[0]
    assert roles[0] == Role.BOS and bool((roles[1:257] == Role.VISUAL).all())
    assert torch.nonzero(out.layout.readout[0]).flatten().tolist() == [len(ids) + 256 - 1]
    assert not bool(out.layout.mask(Role.PROPRIO, Role.ACTION, Role.STOP).any())


def test_openvla_decode_is_the_cache_free_recompute(tiny: OpenVLA) -> None:
    """7 greedy steps; a decode step j at position L + j - 1 (the patches count) equals a
    fresh causal forward over the prompt and the j ids before it (no cache)."""
    proc = _inputs(tiny, TASKS[:1])
    out = _run(tiny, proc)
    assert out.generated_ids.shape == (1, 7) and out.step_logits.shape == (1, 7, 32064)
    assert torch.equal(out.generated_ids, out.step_logits.argmax(-1))
    lm = tiny.language_model.model
    roles = [Role.TEMPLATE] * (proc["input_ids"].shape[1] - 1)
    for j in (1, 6):
        ids = out.generated_ids[0, :j]
        x = torch.cat([out.inputs_embeds[0], lm.embed_tokens(ids)])[None]
        n = x.shape[1]
        layout = TokenLayout.from_segments([prefill_segments(roles + [Role.TEMPLATE] * j, 16)], grid=16)
        state = lm(SequenceState(x, torch.arange(n)[None], layout), Compressor())
        logits = tiny.language_model.lm_head(state.hidden[:, -1]).float()
        torch.testing.assert_close(out.step_logits[:, j], logits, rtol=1e-4, atol=1e-4)  # cached vs recomputed: reordered sums (tests/bounds.py)
        assert n - 1 == out.prefill_lengths[0] + j - 1


def test_openvla_argmax_covers_the_padding_rows(tiny: OpenVLA) -> None:
    """Greedy over all 32064 logits: a padding row that wins is generated, and de-tokenises to bin 0."""
    model = OpenVLA.random(OpenVLAConfig.tiny(), seed=0)
    model.language_model.lm_head.weight[32050] = model.language_model.model.norm.weight * 50
    out = _run(model, _inputs(model, TASKS[:1]))
    assert int(out.generated_ids[0, 0]) == 32050  # the first step reads the prefill's last state
    assert int(out.bins[0, 0]) == 0
    assert out.normalized_actions[0, 0] == pytest.approx(-1 + 1 / 255, abs=1e-15)


def test_openvla_bins_and_centres() -> None:
    centres = bin_centers(256)
    assert centres.shape == (255,) and centres[127] == 0.0
    np.testing.assert_allclose(centres, -1 + (2 * np.arange(255) + 1) / 255, rtol=0, atol=1e-15)  # float64 of values <= 1: a few ulps
    ids = np.array([31744, 31745, 31999, 32000, 32063, 31743, 0, 31872])
    bins, normalized = detokenize(ids, 32000, 256)
    assert bins.tolist() == [254, 254, 0, 0, 0, 254, 254, 127]
    assert normalized[-1] == 0.0 and normalized[0] == pytest.approx(0.996078, abs=1e-6)


def test_openvla_unnormalisation_has_no_epsilon(tiny: OpenVLA) -> None:
    stats = synthetic_libero_stats()["libero_spatial_no_noops"]["action"]
    q01, q99 = np.array(stats["q01"]), np.array(stats["q99"])
    a = bin_centers(256)[[0, 40, 127, 200, 254, 3, 9]]
    got = tiny.unnormalize_actions(a, "libero_spatial_no_noops")
    want = 0.5 * (a + 1) * (q99 - q01) + q01
    np.testing.assert_array_equal(got[:6], want[:6])
    assert got[6] == a[6]  # the gripper (mask False) stays the bin centre
    oft = unnormalize_actions(a, stats)  # OFT's +1e-8 is a different number
    assert not np.array_equal(oft[:6], got[:6])


def test_openvla_eval_gripper_is_2x_minus_1_sign_negated() -> None:
    for g, env in ((bin_centers(256)[0], 1.0), (bin_centers(256)[254], -1.0), (0.49, 1.0), (0.51, -1.0)):
        assert gripper_transform(np.array([0.1] * 6 + [g]))[-1] == env


def test_openvla_padded_batch_equals_singles(tiny: OpenVLA) -> None:
    proc = _inputs(tiny, TASKS)
    assert len(set(proc["attention_mask"].sum(1).tolist())) == 3  # three prompt lengths: real padding
    batch = _run(tiny, proc)
    for i in range(3):
        one = {k: v[i : i + 1, : int(proc["attention_mask"][i].sum())] if k != "pixel_values" else v[i : i + 1]
               for k, v in proc.items()}
        single = _run(tiny, one)
        assert torch.equal(batch.generated_ids[i], single.generated_ids[0])
        torch.testing.assert_close(batch.step_logits[i], single.step_logits[0], rtol=1e-5, atol=1e-5)  # reordered sums (tests/bounds.py)
        assert batch.prefill_lengths[i] == single.prefill_lengths[0]


def test_openvla_predict_action_single_and_batch(tiny: OpenVLA) -> None:
    g = torch.Generator().manual_seed(5)
    frames = [(torch.rand(256, 256, 3, generator=g) * 255).to(torch.uint8).numpy() for _ in range(2)]
    one = tiny.predict_action(frames[0], TASKS[0], unnorm_key="libero_spatial_no_noops")
    both = tiny.predict_action(frames, TASKS[:2], unnorm_key="libero_spatial_no_noops")
    assert one.shape == (7,) and both.shape == (2, 7) and one.dtype == np.float64
    np.testing.assert_allclose(both[0], one, rtol=0, atol=1e-12)  # same ids -> the same float64 map
    with pytest.raises(ValueError, match="unnorm_key is required"):
        tiny.predict_action(frames[0], TASKS[0])


def test_openvla_eos_stops_generation_like_the_official_code(tiny: OpenVLA) -> None:
    """An EOS stops greedy decoding; the de-tokenised ids are the last 7 of prompt + generated."""
    model = OpenVLA.random(OpenVLAConfig.tiny(), seed=0)
    model.language_model.lm_head.weight[2] = model.language_model.model.norm.weight * 50
    proc = _inputs(model, TASKS[:1])
    out = _run(model, proc)
    assert out.generated_ids[0].tolist() == [2]
    assert out.action_token_ids[0].tolist() == proc["input_ids"][0].tolist()[-6:] + [2]


def test_openvla_bad_input_names_the_field(tiny: OpenVLA) -> None:
    proc = _inputs(tiny, TASKS[:1])
    with pytest.raises(ValueError, match="pixel_values"):
        tiny.forward_tokens(proc["input_ids"], proc["pixel_values"][:, :3])
    with pytest.raises(ValueError, match="max_new_tokens"):
        tiny.forward_tokens(proc["input_ids"], proc["pixel_values"], max_new_tokens=0)
    with pytest.raises(ValueError, match="BOS"):
        tiny.forward_tokens(proc["input_ids"][:, 1:], proc["pixel_values"])


# ---------------------------------------------------------------------------- checkpoints
def _digest(folder: Path) -> dict[str, tuple[str, int]]:
    return {str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_openvla_full_size_names_and_shapes_are_the_official_ones(openvla_golden_dir: Path) -> None:
    ref = json.loads((openvla_golden_dir / "names_shapes_full.json").read_text())
    with torch.device("meta"):
        model = OpenVLA(OpenVLAConfig.full_size())
    got = expected_names_shapes(model)
    used = {p["name"]: tuple(p["shape"]) for p in ref["vla"] if not p.get("unused_at_inference")}
    unused = {p["name"] for p in ref["vla"] if p.get("unused_at_inference")}
    assert got["vla"] == used and not got["action_head"] and not got["proprio_projector"]
    assert len(used) + len(unused) == ref["counts"]["num_tensors_vla"] == 982 and len(unused) == 43
    assert used["language_model.lm_head.weight"] == (32064, 4096)
    pattern = unused_pattern(model, lm_head=True)
    assert {p["name"] for p in ref["vla"] if pattern.match(p["name"])} == unused
    assert sum(torch.Size(s).numel() for s in used.values()) == (
        ref["counts"]["vla_params"] - ref["counts"]["vla_params_unused_at_inference"])


@pytest.fixture(scope="module")
def tiny_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    config = OpenVLAConfig.tiny()
    return write_official_checkpoint(tmp_path_factory.mktemp("openvla_tiny"), model_names_shapes_openvla(config),
                                     config.to_checkpoint_dict(), synthetic_libero_stats(), shards=2, heads=False)


def model_names_shapes_openvla(config: OpenVLAConfig) -> dict:
    with torch.device("meta"):
        model = OpenVLA(config)
    return {"vla": list(expected_names_shapes(model)["vla"].items())}


def test_openvla_folder_loads_read_only_and_equals_the_random_model(tiny_folder: Path, tiny: OpenVLA) -> None:
    before = _digest(tiny_folder)
    loaded = OpenVLA.from_pretrained(tiny_folder, dtype=torch.float32)
    assert loaded.config == OpenVLAConfig.tiny()
    for (n1, p1), (n2, p2) in zip(loaded.state_dict().items(), tiny.state_dict().items(), strict=True):
        assert n1 == n2 and torch.equal(p1, p2), n1
    assert _digest(tiny_folder) == before  # same files, same bytes, same mtimes


def test_openvla_loading_is_strict(tiny_folder: Path, tmp_path: Path) -> None:
    folder = Path(shutil.copytree(tiny_folder, tmp_path / "ckpt"))
    shard = folder / "model-00002-of-00002.safetensors"
    sd = load_file(str(shard))
    name = next(iter(sd))
    save_file({**sd, "language_model.model.layers.9.mlp.up_proj.weight": torch.zeros(2, 2)}, str(shard))
    with pytest.raises(ValueError, match="unknown tensors.*layers.9"):
        OpenVLA.from_pretrained(folder, dtype=torch.float32)
    save_file({k: v for k, v in sd.items() if k != name}, str(shard))
    with pytest.raises(ValueError, match="maps|missing"):
        OpenVLA.from_pretrained(folder, dtype=torch.float32)
    save_file({**sd, name: torch.zeros(3, 3)}, str(shard))
    with pytest.raises(ValueError, match="shape"):
        OpenVLA.from_pretrained(folder, dtype=torch.float32)
