"""pi0 model behaviour: config round trip and errors, batches, the exact masked-slot drop."""

from __future__ import annotations

import pytest
import torch

from team_vla.compress import Compressor
from team_vla.config import TeamConfig
from team_vla.models.pi0 import GemmaConfig, Pi0, Pi0Config, SiglipConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make_inputs(batch: int, config: Pi0Config, seed: int = 0, libero: bool = False) -> dict[str, torch.Tensor]:
    """Random inputs in openpi's format: varied prompt lengths and (unless ``libero``, where the
    third slot is always masked) varied camera masks per sample."""
    g = torch.Generator().manual_seed(seed)
    s = config.vision.image_size
    images = torch.randint(0, 256, (batch, config.num_views, 3, s, s), generator=g).float() / 255 * 2 - 1
    masks = torch.tensor([[True, True, False], [True, True, True], [True, False, False]])[torch.arange(batch) % 3]
    if libero:
        masks = torch.tensor([[True, True, False]]).expand(batch, 3).clone()
    images[~masks] = -1.0
    tokens = torch.zeros(batch, config.max_token_len, dtype=torch.long)
    for b in range(batch):
        n = 6 + 3 * b
        tokens[b, : n + 2] = torch.tensor([2] + torch.randint(3, config.vlm.vocab_size, (n,), generator=g).tolist() + [108])
    state = torch.zeros(batch, config.action_dim)
    state[:, :8] = torch.rand(batch, 8, generator=g) * 2 - 1
    noise = torch.randn(batch, config.action_horizon, config.action_dim, generator=g)
    return {"images": images, "image_masks": masks, "tokens": tokens, "token_masks": tokens != 0, "state": state, "noise": noise}


@pytest.fixture(scope="module", params=[False, True], ids=["pi0", "pi05"])
def tiny(request: pytest.FixtureRequest) -> Pi0:
    return Pi0.random(Pi0Config.tiny(pi05=request.param), seed=3)


def test_config_round_trip_and_presets() -> None:
    for cfg in (Pi0Config.pi0(), Pi0Config.pi05(), Pi0Config.tiny(), Pi0Config.tiny(pi05=True)):
        assert Pi0Config.from_dict(cfg.to_dict()) == cfg
    assert Pi0Config.pi0().prefix_slots == 816 and Pi0Config.pi05().prefix_slots == 968
    assert Pi0Config.pi0().suffix_len == 51 and Pi0Config.pi05().suffix_len == 10
    assert Pi0Config.pi05().is_pi05 and not Pi0Config.pi0().is_pi05


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: Pi0Config.from_dict({"vlm_width": 3}), "unknown Pi0Config field"),
        (lambda: Pi0Config(action_horizon=0), "action_horizon must be an integer >= 1"),
        (lambda: Pi0Config(is_pi05=1), "is_pi05 must be True or False"),
        (lambda: GemmaConfig(num_heads=3, num_kv_heads=2), "multiple of num_kv_heads"),
        (lambda: SiglipConfig(image_size=225), "multiple of patch_size"),
        (lambda: Pi0Config(expert=GemmaConfig(depth=17)), "vlm.depth .* must equal expert.depth"),
        (lambda: Pi0Config.from_openpi({"paligemma_variant": "gemma_7b"}), "not a known Gemma variant"),
    ],
)
def test_config_errors_name_the_field(make, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make()


def assert_batch_equals_singles(model: Pi0, x: dict[str, torch.Tensor]) -> None:
    """Per sample: the same kept tokens, the same K/V in every layer, the same velocity at every
    step of the batch's trajectory.

    Velocities are compared step by step from the same ``x_t`` (as the golden README advises):
    a random-weight flow can amplify the ~5e-5 float32 noise of a differently padded batch to
    0.3 over 10 Euler steps (measured on a tiny random model), which says nothing about the code.
    """
    names = ("images", "image_masks", "tokens", "token_masks")
    b = x["tokens"].shape[0]
    with torch.inference_mode():
        batch = model.run_prefix(*(x[k] for k in names))
        singles = [model.run_prefix(*(x[k][i : i + 1] for k in names)) for i in range(b)]
        for i, one in enumerate(singles):
            assert torch.equal(batch.suffix_start[i : i + 1], one.suffix_start)
            for layer, (kb, ks) in enumerate(zip(batch.kv, one.kv)):
                v = kb.valid[i]
                assert torch.equal(v.sum(), ks.valid[0].sum()), f"sample {i} layer {layer}: kept count"
                # batch vs single: reordered float32 sums through 18 layers (tests/bounds.py: 18 * sqrt(800) * 2**-24 = 3e-5)
                torch.testing.assert_close(kb.key[i][:, v], ks.key[0][:, ks.valid[0]], rtol=1e-4, atol=1e-4)
                torch.testing.assert_close(kb.value[i][:, v], ks.value[0][:, ks.valid[0]], rtol=1e-4, atol=1e-4)
        xt, t, dt = x["noise"].clone(), torch.tensor(1.0), torch.tensor(-0.1)
        for _ in range(10):
            vb = model.denoise_step(batch, x["state"], xt, t.expand(b))
            for i, one in enumerate(singles):
                vs = model.denoise_step(one, x["state"][i : i + 1], xt[i : i + 1], t.expand(1))
                torch.testing.assert_close(vb[i : i + 1], vs, rtol=1e-4, atol=2e-4)  # the same, through the expert too
            xt, t = xt + dt * vb, t + dt


def test_batch_of_three_equals_three_single_calls(tiny: Pi0) -> None:
    x = make_inputs(3, tiny.config)
    assert_batch_equals_singles(tiny, x)


def test_keep_everything_equals_plain_model_bit_for_bit(tiny: Pi0) -> None:
    from team_vla.compress import compressed

    x = make_inputs(3, tiny.config, libero=True)
    plain = tiny.sample_actions(**x)
    with compressed(tiny, TeamConfig.keep_all()):
        kept = tiny.sample_actions(**x)
    with compressed(tiny, Compressor()):
        ident = tiny.sample_actions(**x)
    assert torch.equal(kept, plain) and torch.equal(ident, plain)


def test_dropping_masked_slots_equals_not_dropping(tiny: Pi0) -> None:
    x = make_inputs(3, tiny.config)
    with torch.inference_mode():
        dropped = tiny.run_prefix(x["images"], x["image_masks"], x["tokens"], x["token_masks"])
        full = tiny.run_prefix(x["images"], x["image_masks"], x["tokens"], x["token_masks"], drop_masked_slots=False)
        assert dropped.kv[0].key.shape[2] < full.kv[0].key.shape[2]
        for k in range(3):
            t = torch.full((3,), 1.0 - 0.3 * k)
            xt = x["noise"] * (1 - 0.2 * k)
            torch.testing.assert_close(
                tiny.denoise_step(dropped, x["state"], xt, t), tiny.denoise_step(full, x["state"], xt, t),
                rtol=1e-4, atol=1e-4,  # masked vs dropped keys: reordered sums (tests/bounds.py)
            )
    # sample 0 (LIBERO: base + wrist, 8 + 2 text tokens) keeps 2 x 256 patches... of a tiny grid
    p = tiny.config.vision.num_patches
    assert dropped.layout.lengths().tolist() == [2 * p + 8, 3 * p + 11, 1 * p + 14]
    assert torch.equal(dropped.suffix_start, full.suffix_start)


def test_same_seed_same_actions_and_noise_generator(tiny: Pi0) -> None:
    x = make_inputs(2, tiny.config)
    del x["noise"]
    a = tiny.sample_actions(**x, generator=torch.Generator().manual_seed(5))
    b = tiny.sample_actions(**x, generator=torch.Generator().manual_seed(5))
    c = tiny.sample_actions(**x, generator=torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.shape == (2, tiny.config.action_horizon, tiny.config.action_dim)


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda x: x.update(images=(x["images"] * 127 + 128).to(torch.uint8)), "floating point"),
        (lambda x: x.update(images=x["images"] * 3), r"in \[-1, 1\]"),
        (lambda x: x.update(images=x["images"][:, :2]), "3 views"),
        (lambda x: x.update(image_masks=x["image_masks"].long()), "image_masks must be bool"),
        (lambda x: x.update(tokens=x["tokens"] + 10**7), "tokens must be ids in"),
        (lambda x: x.update(token_masks=x["token_masks"][:, :5]), "token_masks must be bool"),
        (lambda x: x.update(state=x["state"][:, :8]), "state must be"),
        (lambda x: x.update(noise=x["noise"][:, :3]), "noise must have shape"),
        (lambda x: x.update(num_steps=0), "num_steps must be"),
    ],
)
def test_bad_inputs_raise_clear_errors(tiny: Pi0, change, match: str) -> None:
    x = make_inputs(2, tiny.config)
    change(x)
    with pytest.raises(ValueError, match=match):
        tiny.sample_actions(**x)
