"""predict_action follows openpi's LIBERO protocol: images, state, prompt, actions (pi0 / pi0.5)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from team_vla.models.pi0 import Pi0, Pi0Config
from team_vla.models.pi0.protocol import NormStats, libero_frame, resize_with_pad

pytestmark = pytest.mark.usefixtures("one_torch_thread")

STATS = {
    "norm_stats": {
        "state": {"mean": [0.1 * i for i in range(8)], "std": [1.0 + i for i in range(8)],
                  "q01": [-1.0 - i for i in range(8)], "q99": [2.0 + i for i in range(8)]},
        "actions": {"mean": [0.5] * 7, "std": [2.0] * 7, "q01": [-3.0] * 7, "q99": [1.0] * 7},
    }
}


def test_resize_with_pad_is_pil_bilinear_with_centred_zero_bars() -> None:
    rng = np.random.default_rng(0)
    square = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    expected = np.asarray(Image.fromarray(square).resize((224, 224), resample=Image.BILINEAR))
    assert np.array_equal(resize_with_pad(square, 224, 224), expected)
    wide = rng.integers(1, 256, (100, 200, 3), dtype=np.uint8)
    out = resize_with_pad(wide, 224, 224)
    assert out.shape == (224, 224, 3)
    assert not out[:56].any() and not out[168:].any() and out[56:168].all()
    assert resize_with_pad(expected, 224, 224) is expected
    assert np.array_equal(libero_frame(square, 224), resize_with_pad(square[::-1, ::-1].copy(), 224, 224))
    with pytest.raises(ValueError, match="uint8 H x W x 3"):
        libero_frame(square.astype(np.float32), 224)


@pytest.mark.parametrize("pi05", [False, True], ids=["pi0", "pi05"])
def test_predict_action_pipeline(pi05: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    model = Pi0.random(Pi0Config.tiny(pi05=pi05), seed=0)
    mode = "quantile" if pi05 else "zscore"
    model.norm_stats = NormStats.from_openpi(STATS, mode)
    rng = np.random.default_rng(1)
    agent = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    wrist = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    raw_state = rng.normal(size=8)
    h = model.config.action_horizon
    normalized = torch.from_numpy(rng.normal(size=(1, h, 32)).astype(np.float32))
    seen = {}

    def fake_sample(images, image_masks, tokens, token_masks, state, instruction_mask=None, generator=None, noise=None):
        seen.update(images=images, masks=image_masks, tokens=tokens, token_masks=token_masks, state=state, instr=instruction_mask)
        return normalized

    monkeypatch.setattr(model, "sample_actions", fake_sample)
    out = model.predict_action([agent, wrist], "put the bowl_on the plate\n", raw_state)

    for v, frame in enumerate((agent, wrist)):  # rotated 180 degrees, resized 256 -> 224, no crop, /255*2-1
        img = resize_with_pad(frame[::-1, ::-1].copy(), 224, 224)
        want = torch.from_numpy(img).permute(2, 0, 1).float() / 255 * 2 - 1
        assert torch.equal(seen["images"][0, v], want)
    assert bool((seen["images"][0, 2] == -1).all()) and seen["masks"].tolist() == [[True, True, False]]
    st = STATS["norm_stats"]["state"]
    if pi05:
        lo, hi = np.array(st["q01"]), np.array(st["q99"])
        want_state = (raw_state - lo) / (hi - lo + 1e-6) * 2 - 1
    else:
        want_state = (raw_state - np.array(st["mean"])) / (np.array(st["std"]) + 1e-6)
    np.testing.assert_allclose(seen["state"][0, :8].numpy(), want_state, rtol=1e-6)  # float32 of a float64 map: 6e-8 each
    assert not seen["state"][0, 8:].any() and seen["state"].shape == (1, 32)
    expected_tokens, _, _ = model.tokenizer.encode(["put the bowl on the plate"])
    assert torch.equal(seen["tokens"], expected_tokens) and seen["tokens"][0, 0] == 2
    a = normalized[0, :, :7].double().numpy()
    if pi05:  # quantile un-normalisation, plain deltas
        want = (a + 1) / 2 * (1.0 - -3.0 + 1e-6) + -3.0
    else:  # z-score, then extra_delta_transform adds the raw state to dims 0..5
        want = a * (2.0 + 1e-6) + 0.5
        want[:, :6] += raw_state[:6]
    np.testing.assert_allclose(out, want, rtol=1e-6, atol=1e-9)  # float32 actions into a float64 map: 6e-8 relative each
    assert out.shape == (h, 7)


def test_predict_action_errors_name_the_input() -> None:
    model = Pi0.random(Pi0Config.tiny(), seed=0)
    frame = np.zeros((256, 256, 3), np.uint8)
    with pytest.raises(ValueError, match="state must be"):
        model.predict_action([frame, frame], "open the drawer", np.zeros(7))
    with pytest.raises(ValueError, match="camera frames"):
        model.predict_action([frame] * 4, "open the drawer", np.zeros(8))
    with pytest.raises(ValueError, match="instruction must be a str"):
        model.predict_action([[frame, frame]], [3], np.zeros((1, 8)))
