"""LeRobot pi0 / pi0.5 folders run LeRobot's own pipeline: the golden cases of
``pi0_golden/lerobot`` (LeRobot 0.4.4 and 0.6.1, its saved checkpoint folders), the
conventions read from ``config.json`` (relative actions, the pi0.5 state prompt, cameras),
and openpi folders keeping pi0_libero / pi05_libero with explicit overrides.

Tolerances are the golden README's: ``assert_close(rtol=2e-3, atol=2e-3)`` and relative
L2 <= 1e-4 for float tensors; token ids, masks and prompt strings exactly.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from team_vla.models.pi0 import Pi0, Pi0Config
from team_vla.models.pi0.checkpoint import save_folder
from team_vla.models.pi0.golden import LEROBOT_CASES
from team_vla.models.pi0.lerobot import state_bins
from team_vla.models.pi0.model import _model_images, euler_sample
from team_vla.models.pi0.protocol import synthetic_norm_stats
from team_vla.models.pi0.tokenizer import SyntheticTokenizer, format_prompt

from test_pi0_parity import assert_golden

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def fixed_noise(model: Pi0, noise: torch.Tensor) -> None:
    """LeRobot draws its own noise; the golden stored it: feed that to every sample_actions call."""
    sample = model.sample_actions
    model.sample_actions = lambda *a, **kw: sample(*a, **{**kw, "noise": noise})  # type: ignore[method-assign]


@pytest.fixture(scope="module")
def loaded(lerobot_golden):
    cache: dict = {}

    def get(case: str):
        if case not in cache:
            g = lerobot_golden(case)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # lerobot_pi05 warns once (tested below)
                cache[case] = (g, g.load())
        return cache[case]

    return get


def model_inputs(g, m: Pi0):
    """What LeRobot's pre-processor gives the model, built by our LeRobot path."""
    images, masks = _model_images(m.config, m.conventions, [g.frames()], rotate=True)
    norm = m.norm_stats.normalize_state(g.raw_state()[None], m.config.action_dim)
    if m.conventions.state_in_prompt:
        bins = state_bins(norm[:, : m.conventions.prompt_state_dims]).tolist()
        tokens, token_masks, instr = m.tokenizer.encode([g.meta["instruction"]], style="state", bins=bins)
    else:
        tokens, token_masks, instr = m.tokenizer.encode([g.meta["instruction"]], style="lerobot_pi0")
    return images, masks, norm, tokens, token_masks, instr


@pytest.mark.parametrize("case", LEROBOT_CASES)
def test_lerobot_golden_case_end_to_end(loaded, case: str) -> None:
    """Frames, state, prompt ids, raw chunk and final actions equal LeRobot's whole pipeline."""
    g, m = loaded(case)
    t = g.tensors
    images, masks, norm, tokens, token_masks, instr = model_inputs(g, m)
    assert masks[0].tolist() == t["model_img_masks"].bool().tolist()  # the views the case has, none masked wrongly
    assert_golden(images[0], t["model_images"], f"{case} model images")
    assert_golden(torch.from_numpy(norm[:, :8]), t["pre.observation.state"], f"{case} normalised state")
    assert torch.equal(tokens, t["pre.observation.language.tokens"])
    assert torch.equal(token_masks.to(torch.uint8), t["pre.observation.language.attention_mask"])
    if not m.config.is_pi05:
        assert_golden(torch.from_numpy(norm), t["model_state"], f"{case} model state (padded to 32)")
    chunk = m.sample_actions(images, masks, tokens, token_masks, torch.from_numpy(norm), noise=t["noise"],
                             instruction_mask=instr)
    assert_golden(chunk, t["sample_actions_out"], f"{case} sample_actions")
    fixed_noise(m, t["noise"])
    try:
        final = torch.from_numpy(m.predict_action(g.frames(), g.meta["instruction"], g.raw_state()))
    finally:
        del m.sample_actions
    assert_golden(final, t["actions_postprocessed"][0], f"{case} final actions")
    assert_golden(final[0], t["select_action_first_postprocessed"][0], f"{case} first executed action")


@pytest.mark.parametrize("case", ["lerobot_pi0_abs", "lerobot_pi05"])
def test_lerobot_intermediates_and_time_grid(loaded, case: str) -> None:
    """SigLIP, the projector, every layer's K/V, each step's velocity from the stored x_t, and
    LeRobot's float64 time grid (0.80000001, not openpi's accumulated 0.79999995)."""
    g, m = loaded(case)
    t = g.tensors
    images, masks, norm, tokens, token_masks, instr = model_inputs(g, m)
    seen: list[float] = []
    euler_sample(lambda x, tt: (seen.append(float(tt[0])), torch.zeros_like(x))[1], torch.zeros(1, 2, 3), 10,
                 float64_grid=True)
    assert torch.tensor(seen, dtype=torch.float32).equal(t["timesteps"])
    with torch.inference_mode():
        assert_golden(m.vision(t["model_images"]), t["siglip_last_hidden_state"], "siglip")
        cache = m.run_prefix(t["model_images"][None], masks, tokens, token_masks, instr)
        assert_golden(cache.image_tokens[0], t["image_embeddings"], "image_embeddings")
        for layer, kv in enumerate(cache.kv):
            assert_golden(kv.key[0], t["prefix_kv_keys"][layer, 0][:, t["prefix_pad_masks"][0].bool()], f"K {layer}")
        assert torch.equal(cache.suffix_start[0] + torch.arange(m.config.suffix_len), t["suffix_position_ids"][0])
        state = torch.from_numpy(norm)
        for k in range(10):
            v = m.denoise_step(cache, state, t["x_t_steps"][k][None], t["timesteps"][k].expand(1))
            assert_golden(v[0], t["v_t_steps"][k], f"{case} v_t step {k}")


def test_relative_actions_follow_use_relative_actions(loaded) -> None:
    """use_relative_actions False: the model's raw (un-normalised) actions are executed; True
    (0.6.1): the raw state is added to the dims the case's relative mask keeps (gripper
    excluded by name). Each case is checked on its own raw chunk and state."""
    (ga, ma), (gr, mr) = loaded("lerobot_pi0_abs"), loaded("lerobot_pi0_rel")
    assert not ma.conventions.delta_actions and mr.conventions.delta_actions
    mask = tuple(gr.meta["relative_mask"])
    assert mr.conventions.delta_mask == mask
    executed = ma.norm_stats.unnormalize_actions(ga.tensors["sample_actions_out"].numpy())[0]
    assert_golden(torch.from_numpy(executed), ga.tensors["actions_postprocessed"][0], "abs = un-normalised raw")
    raw = mr.norm_stats.unnormalize_actions(gr.tensors["sample_actions_out"].numpy())[0].astype(np.float32)
    dims = len(mask)
    shift = gr.raw_state().astype(np.float32)[:dims] * np.array(mask, np.float32)
    assert np.abs(shift).max() > 0, "the case's state is zero on its relative dims: it cannot tell rel from abs"
    assert_golden(torch.from_numpy(raw + shift), gr.tensors["actions_postprocessed"][0], "rel = raw + masked state")


def test_pi05_prompt_strings_and_bins(loaded) -> None:
    """LeRobot 0.4.4 writes the state padded to 32 (24 x bin 128), 0.5+ the 8 real numbers; the
    string, the bins and the ids through the golden's SentencePiece model are exact."""
    for case in ("lerobot_pi05", "lerobot061_pi05"):
        g, m = loaded(case)
        seen = g.meta["prompt_seen_by_tokenizer"][0]
        dims = len(re.search(r"State: ([\d ]+);", seen).group(1).split())  # the numbers the golden's prompt holds
        task = re.match(r"Task: (.*), State: ", seen).group(1)  # the task text as LeRobot cleaned it
        assert m.conventions.state_in_prompt and m.conventions.prompt_state_dims == dims
        norm = m.norm_stats.normalize_state(g.raw_state()[None], 32)
        bins = state_bins(norm[:, :dims])[0].tolist()
        assert len(bins) == dims and (dims == 8 or bins[8:] == [128] * 24)
        prompt, (lo, hi) = format_prompt(g.meta["instruction"], "state", bins)
        assert [prompt] == g.meta["prompt_seen_by_tokenizer"]
        assert prompt[lo:hi] == task
        tokens, masks, instr = m.tokenizer.encode([g.meta["instruction"]], style="state", bins=[bins])
        assert torch.equal(tokens, g.tensors["pre.observation.language.tokens"])
        assert int(masks.sum()) == int(g.tensors["pre.observation.language.attention_mask"].sum())
        text_ids = tokens[0][instr[0]].tolist()
        assert m.tokenizer._sp.decode(text_ids).strip() == task


def test_pi0_prompt_is_uncleaned_task_plus_newline(loaded) -> None:
    g, m = loaded("lerobot_pi0_abs")
    assert g.meta["prompt_seen_by_tokenizer"] == [g.meta["instruction"] + "\n"]
    t_lr, _, _ = m.tokenizer.encode(["open_the drawer"], style="lerobot_pi0")
    t_op, _, _ = m.tokenizer.encode(["open_the drawer"], style="openpi")
    sp = m.tokenizer._sp
    assert t_lr[0, : len(sp.encode("open_the drawer\n")) + 1].tolist() == [2] + sp.encode("open_the drawer\n")
    assert not torch.equal(t_lr, t_op)  # openpi cleans "_" to a space, LeRobot does not


def test_synthetic_tokenizer_state_prompt_roles() -> None:
    tok = SyntheticTokenizer(1024, 48)
    ids, masks, instr = tok.encode(["open the drawer"], style="state", bins=[[1, 2, 3, 4, 5, 6, 7, 8]])
    n = int(masks.sum())
    assert ids[0, 0] == 2 and n == 1 + 1 + 3 + 8 + 1 + 1 and int(instr.sum()) == 3
    assert 108 in ids[0, :n].tolist()
    with pytest.raises(ValueError, match="one row of state bins per instruction"):
        tok.encode(["a", "b"], style="state", bins=[[1]])


# ---------------------------------------------------------------------- openpi folders, overrides
@pytest.fixture(scope="module")
def tiny() -> Pi0:
    return Pi0.random(Pi0Config.tiny(), seed=3)


def _query(model: Pi0) -> np.ndarray:
    frames = [np.full((256, 256, 3), 90, np.uint8), np.full((256, 256, 3), 30, np.uint8)]
    return model.predict_action(frames, "open the drawer", np.linspace(-0.5, 0.5, 8),
                                generator=torch.Generator().manual_seed(0))


def test_openpi_folder_keeps_pi0_libero_and_accepts_overrides(tiny: Pi0, tmp_path: Path) -> None:
    libero = save_folder(tiny, tmp_path / "libero", "openpi", synthetic_norm_stats())  # assets/physical-intelligence/libero
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a LIBERO folder: no warning
        m = Pi0.from_pretrained(libero, config=tiny.config, dtype=torch.float32)
    m.tokenizer = tiny.tokenizer
    assert m.conventions.delta_actions and m.conventions.delta_mask == (True,) * 6 + (False,)
    assert m.conventions.label() == "openpi-libero"
    with_delta = _query(m)
    m2 = Pi0.from_pretrained(libero, config=tiny.config, dtype=torch.float32, delta_actions=False)
    m2.tokenizer = tiny.tokenizer
    plain = _query(m2)
    state = np.linspace(-0.5, 0.5, 8)
    np.testing.assert_allclose(with_delta[:, :6] - plain[:, :6], np.broadcast_to(state[:6], (50, 6)), atol=1e-9)
    np.testing.assert_array_equal(with_delta[:, 6], plain[:, 6])
    assert m2.conventions.label(overridden=True) == (
        "openpi;delta_actions=False;state_in_prompt=False;prompt_state_dims=8")


def test_undeterminable_openpi_folder_warns_once_naming_the_assumption(tiny: Pi0, tmp_path: Path) -> None:
    folder = save_folder(tiny, tmp_path / "other", "openpi", synthetic_norm_stats())
    (folder / "assets" / "physical-intelligence" / "libero").rename(folder / "assets" / "physical-intelligence" / "droid")
    with pytest.warns(UserWarning, match=r"assuming delta_actions=True and state_in_prompt=False \(openpi's pi0_libero") as rec:
        Pi0.from_pretrained(folder, config=tiny.config, dtype=torch.float32)
    assert len([r for r in rec if issubclass(r.category, UserWarning)]) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # explicit overrides: nothing assumed
        Pi0.from_pretrained(folder, config=tiny.config, dtype=torch.float32, delta_actions=True, state_in_prompt=False)


def test_state_prompt_override_on_openpi_pi05(tmp_path: Path) -> None:
    model = Pi0.random(Pi0Config.tiny(pi05=True), seed=2)
    folder = save_folder(model, tmp_path / "p05", "openpi", synthetic_norm_stats())
    m = Pi0.from_pretrained(folder, config=model.config, dtype=torch.float32, state_in_prompt=True)
    assert m.conventions.state_in_prompt and not m.conventions.delta_actions
    m.tokenizer = model.tokenizer
    out = _query(m)
    assert out.shape == (10, 7) and np.isfinite(out).all()
    with pytest.raises(ValueError, match="prompt_state_dims must be 8 or 32"):
        Pi0.from_pretrained(folder, config=model.config, dtype=torch.float32, prompt_state_dims=7)


# ---------------------------------------------------------------------- LeRobot's key fixes
def _rewrite(folder: Path, edit) -> None:
    from safetensors.torch import load_file, save_file

    path = folder / "model.safetensors"
    t = load_file(str(path))
    edit(t)
    save_file(t, str(path))


@pytest.mark.parametrize("fix", ["pi0_time_mlp", "pi05_action_time_mlp", "pi05_state_proj", "pi05_expert_norms"])
def test_each_lerobot_key_fix_loads_and_reproduces_the_model(tmp_path: Path, fix: str) -> None:
    pi05 = fix.startswith("pi05")
    model = Pi0.random(Pi0Config.tiny(pi05=pi05), seed=4)
    folder = save_folder(model, tmp_path / fix, "openpi", synthetic_norm_stats())
    e = model.config.expert.width

    def edit(t: dict) -> None:
        if fix == "pi0_time_mlp":
            for k in [k for k in t if k.startswith("action_time_mlp_")]:
                t[k[len("action_") :]] = t.pop(k)
        elif fix == "pi05_action_time_mlp":
            for k in [k for k in t if k.startswith("time_mlp_")]:
                t["action_" + k] = t.pop(k)
        elif fix == "pi05_state_proj":
            t["state_proj.weight"], t["state_proj.bias"] = torch.zeros(e, 32), torch.zeros(e)
        else:
            pre = "paligemma_with_expert.gemma_expert.model."
            for i in range(model.config.expert.depth):
                t[f"{pre}layers.{i}.input_layernorm.weight"] = torch.zeros(e)
                t[f"{pre}layers.{i}.post_attention_layernorm.weight"] = torch.zeros(e)
            t[pre + "norm.weight"] = torch.zeros(e)

    _rewrite(folder, edit)
    loaded = Pi0.from_pretrained(folder, config=model.config, dtype=torch.float32)
    assert len(loaded.checkpoint_fixes) == 1 and loaded.checkpoint_fixes[0].startswith("LeRobot key fix")
    ours, ref = loaded.state_dict(), model.state_dict()
    assert ours.keys() == ref.keys() and all(torch.equal(ours[k], ref[k]) for k in ref)


def test_key_fixes_do_not_hide_a_wrong_file(tmp_path: Path) -> None:
    """A LeRobot-saved folder's names are not fixed (as in LeRobot), a pi0 file with a pi0.5
    tensor still fails, and a fix that would collide is refused."""
    model = Pi0.random(Pi0Config.tiny(), seed=5)
    folder = save_folder(model, tmp_path / "lr", "lerobot", synthetic_norm_stats())
    _rewrite(folder, lambda t: t.__setitem__("model.time_mlp_in.weight", t.pop("model.action_time_mlp_in.weight")))
    with pytest.raises(ValueError, match=r"missing 1 tensor\(s\): \['action_time_mlp_in.weight'\].*unexpected 1 "
                                         r"tensor\(s\): \['time_mlp_in.weight'\]"):
        Pi0.from_pretrained(folder, config=model.config, dtype=torch.float32)
    op = save_folder(model, tmp_path / "op", "openpi", synthetic_norm_stats())
    _rewrite(op, lambda t: t.__setitem__("time_mlp_in.weight", t["action_time_mlp_in.weight"].clone()))
    with pytest.raises(ValueError, match="both time_mlp_in.weight and action_time_mlp_in.weight are stored"):
        Pi0.from_pretrained(op, config=model.config, dtype=torch.float32)
    op2 = save_folder(model, tmp_path / "op2", "openpi", synthetic_norm_stats())
    _rewrite(op2, lambda t: t.__setitem__("state_proj.extra", torch.zeros(3)))
    with pytest.raises(ValueError, match=r"unexpected 1 tensor\(s\): \['state_proj.extra'\]"):
        Pi0.from_pretrained(op2, config=model.config, dtype=torch.float32)


def test_lerobot_config_errors_name_the_field(lerobot_golden, tmp_path: Path) -> None:
    import shutil

    g = lerobot_golden("lerobot_pi0_rel")
    for field, value, match in (
        ("use_proprioceptive_memory", True, "use_proprioceptive_memory=True"),
        ("use_relative_actions", "yes", "use_relative_actions must be true or false"),
        ("action_feature_names", ["x", "y"], "action_feature_names must list 7 names"),
        ("input_features", {"observation.images.top": {"type": "VISUAL", "shape": [3, 256, 256]}},
         r"camera feature\(s\) \['observation.images.top'\]"),
    ):
        folder = tmp_path / field
        shutil.copytree(g.folder, folder)
        cfg = json.loads((folder / "config.json").read_text())
        (folder / "config.json").write_text(json.dumps({**cfg, field: value}))
        with pytest.raises(ValueError, match=match):
            Pi0.from_pretrained(folder, config=g.config(), dtype=torch.float32)
