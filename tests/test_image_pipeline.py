"""The LIBERO image pipeline against TensorFlow's output (``oft_golden/preprocess_tf.npz``)."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from team_vla.models.prismatic import image as im

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
FRAMES = [f"{s}_{v}" for s in SUITES for v in ("agentview", "wrist")]




@pytest.fixture(scope="module")
def golden(tf_frames: dict) -> dict[str, np.ndarray]:
    return tf_frames


def _diff(a: np.ndarray, b: np.ndarray) -> tuple[int, float]:
    assert a.shape == b.shape and a.dtype == b.dtype == np.uint8
    d = np.abs(a.astype(np.int16) - b.astype(np.int16))
    return int(d.max()), float(np.mean(d > 0))


# ---------------------------------------------------------------------------- golden parity
@pytest.mark.parametrize("key", FRAMES)
def test_jpeg_roundtrip_matches_tf_exactly(golden, key):
    out = im.jpeg_roundtrip(golden[f"{key}_input"])
    np.testing.assert_array_equal(out, golden[f"{key}_jpeg"])


@pytest.mark.parametrize("key", FRAMES)
def test_lanczos_resize_within_one_level(golden, key):
    out = im.resize_lanczos3_antialias(golden[f"{key}_jpeg"], 224)
    max_diff, frac = _diff(out, golden[f"{key}_resized"])
    # Measured: 0 on 5 frames, 1 on 3 pixels in total (float ties at x.5 decided by the last ulp).
    assert max_diff <= 1
    assert frac < 1e-4


@pytest.mark.parametrize("key", FRAMES)
def test_center_crop_within_one_level(golden, key):
    out = im.center_crop_resize(golden[f"{key}_resized"], 0.9, 224)
    max_diff, frac = _diff(out, golden[f"{key}_cropped"])
    assert max_diff <= 1  # measured: exact on all 8 frames
    assert frac < 1e-4


@pytest.mark.parametrize("key", FRAMES)
def test_full_chain_from_raw_env_frame(golden, key):
    raw = golden[f"{key}_input"][::-1, ::-1]  # the golden input is already rotated
    out = im.libero_pipeline(raw)
    max_diff, frac = _diff(out, golden[f"{key}_cropped"])
    assert max_diff <= 1  # measured: exact on all 8 frames
    assert frac < 1e-4


def test_crop_rounding_is_tf_saturate_cast(golden):
    """TF converts float -> uint8 as trunc(x * 255.5): exact, where round-half-up is not."""
    src = golden["libero_spatial_agentview_resized"]
    ref = golden["libero_spatial_agentview_cropped"]
    np.testing.assert_array_equal(im.center_crop_resize(src), ref)
    # The same bilinear samples converted with round half up (x * 255 + 0.5): ~25 % of pixels off.
    lo, hi, lerp, _ = im._crop_samples(src.shape[0], 224, 0.9)
    x = src.astype(np.float32) * np.float32(1.0 / 255.0)
    xl = lerp[None, :, None]
    top = x[lo][:, lo] + (x[lo][:, hi] - x[lo][:, lo]) * xl
    bottom = x[hi][:, lo] + (x[hi][:, hi] - x[hi][:, lo]) * xl
    val = np.clip(top + (bottom - top) * lerp[:, None, None], 0, 1)
    half_up = (val * np.float32(255.0) + np.float32(0.5)).astype(np.uint8)
    assert np.mean(half_up != ref) > 0.1
    np.testing.assert_array_equal((val * np.float32(255.5)).astype(np.uint8), ref)


# ---------------------------------------------------------------------------- properties
def test_rotate_180_maps_corners_and_is_an_involution():
    frame = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    out = im.rotate_180(frame)
    assert out.shape == frame.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[0, 0], frame[-1, -1])
    np.testing.assert_array_equal(out[-1, 0], frame[0, -1])
    np.testing.assert_array_equal(im.rotate_180(out), frame)
    assert out.flags["C_CONTIGUOUS"]


@pytest.mark.parametrize("in_size,out_size", [(256, 224), (224, 224), (100, 224), (57, 31)])
def test_resize_weights_are_normalised_and_keep_constants(in_size, out_size):
    starts, weights = im._resize_spans(in_size, out_size)
    assert weights.dtype == np.float32 and starts.shape == (out_size,)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)  # float32 taps (<= 30 terms) normalised: a few ulps of 1
    assert im._resize_spans(in_size, out_size)[1] is weights  # cached once per size pair
    frame = np.full((in_size, in_size, 3), 137, dtype=np.uint8)
    out = im.resize_lanczos3_antialias(frame, out_size)
    assert out.shape == (out_size, out_size, 3) and out.dtype == np.uint8
    assert np.all(out == 137)


def test_resize_to_same_size_is_identity():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
    np.testing.assert_array_equal(im.resize_lanczos3_antialias(frame, 224), frame)


def test_center_crop_of_constant_and_shapes():
    frame = np.full((224, 224, 3), 201, dtype=np.uint8)
    out = im.center_crop_resize(frame)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert np.all(out == 201)
    rect = np.zeros((120, 80, 3), dtype=np.uint8)
    assert im.center_crop_resize(rect, 0.5, 64).shape == (64, 64, 3)


def test_center_crop_area_one_is_identity():
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, (50, 50, 3), dtype=np.uint8)
    np.testing.assert_array_equal(im.center_crop_resize(frame, 1.0, 50), frame)


def test_pipeline_output_type_and_determinism():
    rng = np.random.default_rng(2)
    raw = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    a, b = im.libero_pipeline(raw), im.libero_pipeline(raw.copy())
    assert a.shape == (224, 224, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)
    no_crop = im.libero_pipeline(raw, center_crop=False)
    expected = im.resize_lanczos3_antialias(im.jpeg_roundtrip(im.rotate_180(raw)))
    np.testing.assert_array_equal(no_crop, expected)


def test_normalize_for_towers_values_and_order():
    frame = np.zeros((224, 224, 3), dtype=np.uint8)
    frame[..., 0], frame[..., 1], frame[..., 2] = 255, 0, 51
    out = im.normalize_for_towers(frame)
    assert isinstance(out, torch.Tensor) and out.shape == (6, 224, 224) and out.dtype == torch.float32
    rgb = np.array([1.0, 0.0, 0.2], dtype=np.float32)
    dino = (rgb - np.array(im.DINOV2_MEAN, np.float32)) / np.array(im.DINOV2_STD, np.float32)
    siglip = (rgb - 0.5) / 0.5
    np.testing.assert_allclose(out[:, 0, 0].numpy(), np.concatenate([dino, siglip]), rtol=1e-6, atol=1e-6)  # one float32 affine map: an ulp or two
    assert torch.all(out == out[:, :1, :1])  # constant frame -> constant planes


def test_torch_frames_are_accepted():
    frame = torch.randint(0, 256, (30, 40, 3), dtype=torch.uint8)
    np.testing.assert_array_equal(im.rotate_180(frame), frame.numpy()[::-1, ::-1])


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "frame,match",
    [
        (np.zeros((8, 8, 3), dtype=np.float32), "dtype uint8"),
        (np.zeros((8, 8), dtype=np.uint8), r"shape \(H, W, 3\)"),
        (np.zeros((2, 8, 8, 3), dtype=np.uint8), r"shape \(H, W, 3\)"),
        (np.zeros((8, 8, 4), dtype=np.uint8), "3 \\(RGB\\) channels"),
        (np.zeros((0, 8, 3), dtype=np.uint8), "height and width"),
        ([[1, 2, 3]], "numpy uint8 array"),
    ],
)
@pytest.mark.parametrize(
    "fn",
    [im.rotate_180, im.jpeg_roundtrip, im.resize_lanczos3_antialias, im.center_crop_resize, im.libero_pipeline],
)
def test_bad_frames_raise(fn, frame, match):
    with pytest.raises(ValueError, match=match):
        fn(frame)


def test_bad_parameters_raise():
    frame = np.zeros((16, 16, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="quality"):
        im.jpeg_roundtrip(frame, quality=0)
    with pytest.raises(ValueError, match="size"):
        im.resize_lanczos3_antialias(frame, 0)
    with pytest.raises(ValueError, match="area"):
        im.center_crop_resize(frame, area=1.5)
    with pytest.raises(ValueError, match="area"):
        im.center_crop_resize(frame, area=0.0)
    with pytest.raises(ValueError, match="224 x 224"):
        im.normalize_for_towers(frame)
