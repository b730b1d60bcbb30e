"""SmolVLA equals LeRobot 0.6.1's own pipeline (``smolvla_golden/``): every intermediate the golden
holds and the final actions, float32, compression off, on both cases.

Every expectation (instruction, cameras, lengths, inputs, noise, shapes) is read from the case's
own files. Bounds (``assert_golden``): relative L2 <= 1e-4 and max abs <= 2e-3, the golden
README's recommended float32 tolerance. Where the number comes from: both sides compute in
float32 (eps 1.2e-7) with different reduction orders (SDPA vs LeRobot's eager matmul-softmax,
our RoPE angles vs LeRobot's); the error compounds over at most 2 tower + 16 prefix + 16 expert
layers x 10 Euler steps, and measured the worst intermediate is 1.2e-6 relative, the chunk 3e-7
(``docs/smolvla.md``), so 1e-4 leaves ~80x room while the smallest known mistake in the README's sensitivity table
(the state token visible to image/text queries) moves the chunk by 2.7e-3 relative, 27x above
it. Token ids, masks and position ids must be equal exactly. Prefix rows and keys are compared
only where ``prefix_pad_masks`` is 1 (the README: a padding query row is meaningless), and our
prefix drops the padding slots before layer 0 (exact: masked keys), so the golden is indexed
by its own pad mask.
"""

from __future__ import annotations

import json

import pytest
import torch

from smolvla_helpers import CASES, golden_dir, load_case, run_recorded

pytestmark = pytest.mark.usefixtures("one_torch_thread")

REL_L2 = 1e-4
ATOL = 2e-3


def rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-30))


#: max abs difference and relative L2 of every comparison made (what ``docs/smolvla.md`` lists)
MEASURED: dict[str, tuple[float, float]] = {}


def assert_golden(ours: torch.Tensor, ref: torch.Tensor, what: str) -> None:
    ours = torch.as_tensor(ours).to(torch.float32)
    ref = ref.to(torch.float32)
    assert tuple(ours.shape) == tuple(ref.shape), f"{what}: shape {tuple(ours.shape)} vs {tuple(ref.shape)}"
    diff = float((ours - ref).abs().max()) if ref.numel() else 0.0
    MEASURED[what] = (diff, rel_l2(ours, ref))
    assert diff <= ATOL, f"{what}: max abs {diff:.3g} > {ATOL}"
    assert rel_l2(ours, ref) <= REL_L2, f"{what}: relative L2 {rel_l2(ours, ref):.3g} > {REL_L2}"


_RUNS: dict[str, tuple] = {}


@pytest.fixture(scope="module", params=CASES)
def run(request: pytest.FixtureRequest):
    name = request.param
    if name not in _RUNS:
        n = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            case = load_case(name)
            _RUNS[name] = (case, run_recorded(case))
        finally:
            torch.set_num_threads(n)
    return _RUNS[name]


def test_smolvla_parity_names_shapes_and_recipe_weights(run) -> None:
    case, _ = run
    sd = case.model.state_dict()
    assert {k: list(v.shape) for k, v in sd.items()} == {k: list(v) for k, v in case.meta["state_dict_names_shapes"].items()}
    for name, check in case.meta["weight_checks"].items():
        assert sd[name].double().sum().item() == pytest.approx(check["sum"], rel=1e-6, abs=1e-5), name
        assert sd[name].flatten()[:4].tolist() == pytest.approx(check["first4"], abs=1e-7), name
    # the recipe built in code (SmolVLA.random, seed 0) is the checkpoint, tensor for tensor
    from team_vla.models.smolvla import SmolVLA

    rebuilt = SmolVLA.random(case.model.config, seed=0).state_dict()
    assert all(torch.equal(rebuilt[k], v) for k, v in sd.items())


def test_smolvla_parity_full_size_names_and_shapes() -> None:
    """The full-size model (SmolVLM2-500M geometry built in code) has LeRobot's 500 names and shapes."""
    from team_vla.models.smolvla import SmolVLA, SmolVLAConfig

    full = json.loads((golden_dir() / "names_shapes_full.json").read_text())
    with torch.device("meta"):
        model = SmolVLA(SmolVLAConfig.full())
    ours = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert ours == {k: list(v) for k, v in full["state_dict_names_shapes"].items()}
    assert sum(p.numel() for p in model.parameters()) == full["parameters_total_unique"]


def test_smolvla_parity_preprocessor(run) -> None:
    case, rec = run
    t, x = case.tensors, rec["inputs"]
    from team_vla.models.smolvla.processor import frame_to_chw

    for cam, frame in zip(case.cameras, case.frames()):
        assert torch.equal(frame_to_chw(frame)[None], t[f"pre.observation.images.{cam}"]), cam  # /255, CHW, flipped
    assert_golden(torch.from_numpy(case.raw_state())[None], t["env_pre.observation.state"], "env_pre.observation.state")
    assert_golden(x["state"][:, : case.model.config.state_dim], t["pre.observation.state"], "pre.observation.state")
    assert torch.equal(x["tokens"], t["pre.observation.language.tokens"])
    assert torch.equal(x["token_masks"], t["pre.observation.language.attention_mask"].bool())
    assert torch.equal(x["tokens"], t["model_lang_tokens"]) and torch.equal(x["token_masks"], t["model_lang_masks"].bool())
    assert_golden(x["images"][0], t["model_images"], "model_images")
    assert torch.equal(x["image_masks"][0], t["model_img_masks"].bool())
    assert_golden(x["state"], t["model_state"], "model_state")


def test_smolvla_parity_resize_with_pad() -> None:
    """``resize_with_pad`` at a non-square size: resized to the ratio, zero padding top and left."""
    from safetensors.torch import load_file

    from team_vla.models.smolvla.processor import resize_with_pad

    meta = json.loads((golden_dir() / "config_smolvla_small.json").read_text())["checks"]["resize_check"]
    t = load_file(str(golden_dir() / "smolvla_small.safetensors"))
    w, h = meta["resize_imgs_with_padding_(w,h)"]
    out = resize_with_pad(t["resize_check_input"], h, w) * 2 - 1
    assert torch.equal(out, t["resize_check_output"])


def test_smolvla_parity_vision_and_connector(run) -> None:
    case, rec = run
    t = case.tensors
    for key in ("vision_embeddings", "vision_last_hidden_state", "pixel_shuffle_out", "image_embeddings"):
        assert_golden(rec[key], t[key], key)


def test_smolvla_parity_prefix(run) -> None:
    case, rec = run
    t, model = case.tensors, case.model
    x = rec["inputs"]
    valid = t["prefix_pad_masks"][0].bool()
    with torch.inference_mode():
        _, layout, _, embs = model.embed_prefix(x["images"], x["image_masks"], x["tokens"], x["token_masks"], x["state"],
                                                drop_masked_slots=False)
    assert torch.equal(layout.valid[0], valid)
    from team_vla.compress import Role

    assert torch.equal(layout.mask(Role.PROPRIO)[0], t["prefix_att_masks"][0].bool())  # ar mask 1 = the state token
    assert_golden(embs[0, valid], t["prefix_embs"][0, valid], "prefix_embs")
    recorder = rec["recorder"]
    inputs = recorder.layer_inputs
    assert len(inputs) == t["prefix_hidden_in_layers"].shape[0]
    assert torch.equal(inputs[0].position_ids[0], t["prefix_position_ids"][0, valid])
    for i, s in enumerate(inputs):
        assert_golden(s.hidden[0], t["prefix_hidden_in_layers"][i, 0, valid], f"prefix_hidden_in_layers[{i}]")
    kv = rec["cache"].kv
    for i, layer in enumerate(kv):
        assert_golden(layer.key, t["prefix_kv_keys"][i][:, :, valid], f"prefix_kv_keys[{i}]")
        assert_golden(layer.value, t["prefix_kv_values"][i][:, :, valid], f"prefix_kv_values[{i}]")
    # the 2-D mask: image/text rows see every valid image/text key but not the state; the state sees all
    from team_vla.models.smolvla.llama import prefix_mask

    full = prefix_mask(layout, None, torch.float32)[0, 0]
    assert torch.equal(full[valid][:, valid], t["prefix_att_2d"][0].bool()[valid][:, valid])


def test_smolvla_parity_prefix_hidden_states(run) -> None:
    """The last prefix layer's output and final norm (unused by SmolVLA; run with need_hidden)."""
    case, rec = run
    t, model, x = case.tensors, case.model, rec["inputs"]
    from team_vla.compress import compressed

    from smolvla_helpers import Recorder

    valid = t["prefix_pad_masks"][0].bool()
    recorder = Recorder()
    with compressed(model, recorder), torch.inference_mode():
        cache = model.run_prefix(x["images"], x["image_masks"], x["tokens"], x["token_masks"], x["state"], need_hidden=True)
    assert_golden(recorder.final.hidden[0], t["prefix_hidden_before_norm"][0, valid], "prefix_hidden_before_norm")
    assert_golden(cache.hidden[0], t["prefix_last_hidden_state"][0, valid], "prefix_last_hidden_state")


def test_smolvla_parity_denoising_steps(run) -> None:
    case, rec = run
    t = case.tensors
    steps = rec["steps"]
    assert len(steps) == t["timesteps"].shape[0] == case.model.config.num_steps
    assert torch.equal(torch.stack([s[0][0] for s in steps]), t["timesteps"])  # float32(1 + k * dt), exactly
    assert torch.equal(steps[0][1][0], t["noise"][0])
    for k, (_, x_t, v) in enumerate(steps):
        assert_golden(x_t[0], t["x_t_steps"][k], f"x_t_steps[{k}]")
        assert_golden(v[0], t["v_t_steps"][k], f"v_t_steps[{k}]")
    cache, model = rec["cache"], case.model
    n = model.config.chunk_size
    assert torch.equal(cache.suffix_start[:, None] + torch.arange(n), t["suffix_position_ids"])
    with torch.inference_mode():
        for k in range(len(steps)):  # each step alone from the golden's x_t: no build-up
            x_t, time = t["x_t_steps"][k][None], t["timesteps"][k].expand(1)
            emb = model.embed_suffix(x_t, time)
            assert_golden(emb[0], t["suffix_embs_steps"][k], f"suffix_embs_steps[{k}]")
            positions = cache.suffix_start[:, None] + torch.arange(n)[None]
            out = model.expert(emb, positions, cache.kv, cache.cross)
            assert_golden(out[0], t["suffix_last_hidden_state_steps"][k], f"suffix_last_hidden_state_steps[{k}]")
            assert_golden(model.denoise_step(cache, x_t, time)[0], t["v_t_steps"][k], f"v_t_steps[{k}] alone")


def test_smolvla_parity_expert_layers(run) -> None:
    case, rec = run
    t = case.tensors
    valid = t["prefix_pad_masks"][0].bool()
    for i in range(t["expert_hidden_in_layers_step0"].shape[0]):
        assert_golden(rec[f"expert_in_{i}"], t["expert_hidden_in_layers_step0"][i], f"expert_hidden_in_layers_step0[{i}]")
        for part in ("k_proj_in", "k_proj_out", "v_proj_out"):
            key = f"expert_step0_layer{i}_{part}"
            ref = t[key]
            if ref.shape[1] == valid.shape[0]:  # a cross-attention layer: the prefix rows
                ref = ref[:, valid]
            assert_golden(rec[key], ref, key)
    assert_golden(rec["expert_hidden_before_norm_step0"], t["expert_hidden_before_norm_step0"], "expert_hidden_before_norm_step0")
    kinds = [i for i in range(case.model.config.num_vlm_layers) if case.model.expert.is_cross(i)]
    assert kinds == case.meta["checks"]["expert_cross_attn_layers"]


def test_smolvla_parity_actions(run) -> None:
    case, rec = run
    t, model = case.tensors, case.model
    assert_golden(rec["chunk"], t["sample_actions_out"], "sample_actions_out")
    post = torch.from_numpy(model.postprocess(rec["chunk"]))
    assert_golden(rec["chunk"][..., : model.config.action_dim], t["predict_action_chunk"], "predict_action_chunk")
    assert_golden(post, t["actions_postprocessed"], "actions_postprocessed")
    assert_golden(post[:, 0], t["select_action_first_postprocessed"], "select_action_first_postprocessed")
    assert_golden(post[:, 0], t["select_action_first_env"], "select_action_first_env")
    # the public entry point: raw frames, task text and state in, the same final actions out
    actions = model.predict_action(case.frames(), case.meta["instruction"], case.raw_state(), noise=t["noise"])
    assert_golden(torch.from_numpy(actions)[None], t["actions_postprocessed"], "predict_action")
    assert model.config.n_action_steps == case.meta["lerobot_config_json"]["n_action_steps"]
