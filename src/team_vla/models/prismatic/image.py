"""The LIBERO image pipeline of OpenVLA-OFT, reproduced without TensorFlow.

The official evaluation prepares every camera frame with TensorFlow 2.15: rotate 180 degrees,
JPEG round trip (quality 95), ``tf.image.resize(..., "lanczos3", antialias=True)`` to 224,
a centre crop of 90 % of the area resized back with ``tf.image.crop_and_resize`` (bilinear),
then the per-tower normalisation of the HF processor. A policy trained on those pixels is
sensitive to them, so each step here re-implements the TensorFlow maths (sample positions,
kernel, float32 arithmetic, rounding) with numpy: the JPEG step matches TensorFlow exactly,
resize and crop to within one grey level (see ``tests/test_image_pipeline.py``).

Every function takes and returns plain ``uint8`` H x W x 3 arrays, except
:func:`normalize_for_towers`, which returns the float32 tensor the vision towers read.
"""

from __future__ import annotations

import io
import math
from functools import lru_cache
from typing import Any

import numpy as np
import torch
from PIL import Image

__all__ = [
    "DINOV2_MEAN",
    "DINOV2_STD",
    "SIGLIP_MEAN",
    "SIGLIP_STD",
    "TOWER_NORMS",
    "TowerNorm",
    "IMAGE_SIZE",
    "CROP_AREA",
    "JPEG_QUALITY",
    "check_frame",
    "rotate_180",
    "jpeg_roundtrip",
    "resize_lanczos3_antialias",
    "center_crop_resize",
    "normalize_for_towers",
    "libero_pipeline",
    "official_client_frame",
    "official_server_frame",
    "processor_frame",
    "frames_from_pixel_values",
]

# The processor's constants: ImageNet mean/std as the released checkpoint stores them
# (rounded to bfloat16), and SigLIP's 0.5/0.5.
DINOV2_MEAN: tuple[float, float, float] = (0.484375, 0.455078125, 0.40625)
DINOV2_STD: tuple[float, float, float] = (0.228515625, 0.2236328125, 0.224609375)
SIGLIP_MEAN: tuple[float, float, float] = (0.5, 0.5, 0.5)
SIGLIP_STD: tuple[float, float, float] = (0.5, 0.5, 0.5)
TowerNorm = tuple[tuple[float, float, float], tuple[float, float, float]]  # (mean, std)
#: per tower, in pixel-value channel order: DINOv2 then SigLIP
TOWER_NORMS: tuple[TowerNorm, TowerNorm] = ((DINOV2_MEAN, DINOV2_STD), (SIGLIP_MEAN, SIGLIP_STD))
IMAGE_SIZE = 224
CROP_AREA = 0.9
JPEG_QUALITY = 95
_LANCZOS_RADIUS = 3.0
_PI = np.float32(3.14159265359)  # the constant TensorFlow's sampling kernel uses


# ---------------------------------------------------------------------------- checks
def check_frame(frame: Any, name: str = "frame", size: int | None = None) -> np.ndarray:
    """Return ``frame`` as a uint8 (H, W, 3) numpy array or raise a ValueError saying why.

    Torch tensors (H, W, 3) are accepted and moved to numpy. ``size`` (if given) requires a
    square ``size`` x ``size`` frame.
    """
    if isinstance(frame, torch.Tensor):
        frame = frame.detach().cpu().numpy()
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"{name} must be a numpy uint8 array of shape (H, W, 3), got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise ValueError(f"{name} must have dtype uint8 (raw 0..255 pixels), got {frame.dtype}")
    if frame.ndim != 3:
        raise ValueError(f"{name} must have shape (H, W, 3), got shape {tuple(frame.shape)} ({frame.ndim}-D)")
    if frame.shape[2] != 3:
        raise ValueError(f"{name} must have 3 (RGB) channels in the last axis, got shape {tuple(frame.shape)}")
    if frame.shape[0] < 1 or frame.shape[1] < 1:
        raise ValueError(f"{name} must have height and width >= 1, got shape {tuple(frame.shape)}")
    if size is not None and frame.shape[:2] != (size, size):
        raise ValueError(f"{name} must be {size} x {size} x 3, got shape {tuple(frame.shape)}")
    return frame


def _check_size(size: int, name: str = "size") -> int:
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
        raise ValueError(f"{name} must be an int >= 1, got {size!r}")
    return int(size)


# ---------------------------------------------------------------------------- steps
def rotate_180(frame: np.ndarray) -> np.ndarray:
    """Rotate by 180 degrees (LIBERO renders its cameras upside down)."""
    frame = check_frame(frame)
    return np.ascontiguousarray(frame[::-1, ::-1])


def _simplejpeg() -> Any:
    """simplejpeg, imported at the first round trip: the only decoder here with libjpeg's fast
    integer IDCT (Pillow, OpenCV and torchvision decode with the accurate one: other pixels),
    so there is no exact fallback; everything else runs without it."""
    try:
        import simplejpeg
    except ImportError as e:
        raise ImportError(
            "the LIBERO JPEG round trip (TensorFlow's bytes decoded with libjpeg's fast integer IDCT) needs "
            "simplejpeg, which is not installed: pip install 'team-vla[jpeg]' (on a machine without a registry, "
            "carry its wheel: benchmarks/gpu_window.sh installs .whl/simplejpeg-*.whl, docs/gpu.md)"
        ) from e
    return simplejpeg


def jpeg_roundtrip(frame: np.ndarray, quality: int = JPEG_QUALITY) -> np.ndarray:
    """Encode as JPEG and decode again, as ``tf.image.encode_jpeg`` + ``tf.io.decode_image`` do.

    Pillow's encoder (4:2:0 chroma subsampling) writes TensorFlow's bytes; TensorFlow decodes
    with libjpeg's fast integer IDCT, which simplejpeg's ``fastdct=True`` reproduces exactly
    (Pillow's own decoder does not).
    """
    frame = check_frame(frame)
    if isinstance(quality, bool) or not isinstance(quality, (int, np.integer)) or not 1 <= quality <= 100:
        raise ValueError(f"quality must be an int in [1, 100], got {quality!r}")
    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="JPEG", quality=int(quality), subsampling=2)
    decoded = _simplejpeg().decode_jpeg(buffer.getvalue(), colorspace="RGB", fastdct=True, fastupsample=False)
    return np.ascontiguousarray(decoded)


def _lanczos3(x: np.ndarray) -> np.ndarray:
    """TensorFlow's Lanczos-3 sampling kernel, in float32 like the C++ kernel."""
    x = np.abs(x).astype(np.float32)
    r = np.float32(_LANCZOS_RADIUS)
    safe = np.where(x <= np.float32(1e-3), np.float32(1.0), x)  # avoid 0/0 below
    value = r * np.sin(_PI * safe) * np.sin(_PI * safe / r) / (_PI * _PI * safe * safe)
    value = np.where(x <= np.float32(1e-3), np.float32(1.0), value)
    return np.where(x > r, np.float32(0.0), value).astype(np.float32)


@lru_cache(maxsize=32)
def _resize_spans(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """TF's scale-and-translate Lanczos-3 spans: (starts (out,) int64, weights (out, span) float32).

    TF samples output pixel ``x`` at ``(x + 0.5) / scale`` (pixel-centre coordinates) and
    takes the input pixels whose centres lie within the kernel radius, the kernel being
    stretched by ``1 / scale`` when downscaling (antialias). Output ``x`` is
    ``sum_k weights[x, k] * input[starts[x] + k]``, the weights of each output pixel
    normalised to sum 1 (summed in order, in float32, as the C++ loop does); taps past the
    actual span have weight 0. Cached and read-only.
    """
    scale = np.float32(out_size) / np.float32(in_size)
    inv_scale = np.float32(1.0 / float(scale))
    kernel_scale = max(inv_scale, np.float32(1.0))
    one_over_kernel_scale = np.float32(1.0) / kernel_scale
    reach = np.float32(_LANCZOS_RADIUS) * kernel_scale
    span = min(2 * int(math.ceil(float(reach))) + 1, in_size)
    sample = (np.arange(out_size, dtype=np.float32) + np.float32(0.5)) * inv_scale
    start = np.clip(np.ceil(sample - reach - np.float32(0.5)), 0, in_size - 1).astype(np.int64)
    end = np.clip(np.floor(sample + reach - np.float32(0.5)), 0, in_size - 1).astype(np.int64) + 1
    taps = start[:, None] + np.arange(span)[None, :]
    pos = (taps.astype(np.float32) + np.float32(0.5) - sample[:, None]) * one_over_kernel_scale
    raw = np.where(taps < end[:, None], _lanczos3(pos), np.float32(0.0)).astype(np.float32)
    total = np.zeros(out_size, dtype=np.float32)
    for k in range(span):  # sequential float32 sum, like the C++ loop (span <= ~2 * 3 / scale + 1)
        total += raw[:, k]
    valid = (np.abs(total) >= np.float32(1000.0) * np.finfo(np.float32).tiny) & (sample >= 0) & (sample <= in_size)
    safe_total = np.where(valid, total, np.float32(1.0))
    weights = np.where(valid[:, None], raw * (np.float32(1.0) / safe_total)[:, None], np.float32(0.0))
    weights = weights.astype(np.float32)
    start = np.where(valid, start, 0)
    for a in (start, weights):
        a.setflags(write=False)
    return start, weights


def _gather_spans(x: np.ndarray, starts: np.ndarray, weights: np.ndarray, axis: int) -> np.ndarray:
    """Weighted sum of ``x`` along ``axis`` (0 or 1) over the spans, tap by tap in float32.

    Accumulating tap by tap (vectorised over all pixels) keeps TF's summation order, so
    values that land on x.5 round the same way as TensorFlow.
    """
    n = x.shape[axis]
    out_shape = list(x.shape)
    out_shape[axis] = starts.shape[0]
    out = np.zeros(out_shape, dtype=np.float32)
    for k in range(weights.shape[1]):
        idx = np.minimum(starts + k, n - 1)  # taps past the edge carry weight 0
        w = weights[:, k]
        if axis == 0:
            out += w[:, None, None] * x[idx]
        else:
            out += w[None, :, None] * x[:, idx]
    return out


def resize_lanczos3_antialias(frame: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """``tf.image.resize(frame, (size, size), "lanczos3", antialias=True)``, rounded to uint8.

    Separable like TF's kernel: rows (height) first into a float32 intermediate, then
    columns; then round half to even (``tf.round``) and clip to [0, 255] as the official
    eval does.
    """
    frame = check_frame(frame)
    size = _check_size(size)
    h, w, _ = frame.shape
    x = frame.astype(np.float32)
    x = _gather_spans(x, *_resize_spans(h, size), axis=0)
    x = _gather_spans(x, *_resize_spans(w, size), axis=1)
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


@lru_cache(maxsize=32)
def _crop_samples(in_size: int, out_size: int, area: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per output index: (low index, high index, lerp weight, inside-image flag) of crop_and_resize.

    The box is centred with side ``sqrt(area)`` in normalised coordinates, computed in
    float32 as the official code does; ``crop_and_resize`` samples output ``i`` at
    ``y1 * (n - 1) + i * (y2 - y1) * (n - 1) / (out - 1)`` (align-corners convention).
    """
    side = np.clip(np.sqrt(np.float32(area), dtype=np.float32), np.float32(0), np.float32(1))
    y1 = (np.float32(1) - side) / np.float32(2)
    y2 = y1 + side
    n1 = np.float32(in_size - 1)
    if out_size > 1:
        step = (y2 - y1) * n1 / np.float32(out_size - 1)
        pos = y1 * n1 + np.arange(out_size, dtype=np.float32) * step
    else:
        pos = np.full((1,), np.float32(0.5) * (y1 + y2) * n1, dtype=np.float32)
    pos = pos.astype(np.float32)
    inside = (pos >= 0) & (pos <= n1)
    low = np.clip(np.floor(pos), 0, in_size - 1).astype(np.int64)
    high = np.clip(np.ceil(pos), 0, in_size - 1).astype(np.int64)
    lerp = (pos - np.floor(pos)).astype(np.float32)
    for a in (low, high, lerp, inside):
        a.setflags(write=False)
    return low, high, lerp, inside


def center_crop_resize(frame: np.ndarray, area: float = CROP_AREA, size: int = IMAGE_SIZE) -> np.ndarray:
    """The official centre crop: ``area`` of the frame, bilinearly resized to ``size`` x ``size``.

    Reproduces ``convert_image_dtype`` to [0, 1], ``tf.image.crop_and_resize`` with a centred
    box of side ``sqrt(area)``, clip to [0, 1] and ``convert_image_dtype(uint8,
    saturate=True)`` (multiply by 255.5, then truncate), all in float32.
    """
    frame = check_frame(frame)
    size = _check_size(size)
    if not isinstance(area, (int, float, np.floating)) or isinstance(area, bool) or not 0.0 < float(area) <= 1.0:
        raise ValueError(f"area must be a float in (0, 1], got {area!r}")
    h, w, _ = frame.shape
    x = frame.astype(np.float32) * np.float32(1.0 / 255.0)
    ylo, yhi, ylerp, yin = _crop_samples(h, size, float(area))
    xlo, xhi, xlerp, xin = _crop_samples(w, size, float(area))
    xl = xlerp[None, :, None]
    top_left, top_right = x[ylo][:, xlo], x[ylo][:, xhi]
    bottom_left, bottom_right = x[yhi][:, xlo], x[yhi][:, xhi]
    top = top_left + (top_right - top_left) * xl
    bottom = bottom_left + (bottom_right - bottom_left) * xl
    out = top + (bottom - top) * ylerp[:, None, None]
    out = np.where((yin[:, None] & xin[None, :])[:, :, None], out, np.float32(0.0))  # extrapolation 0
    out = np.clip(out, np.float32(0.0), np.float32(1.0)) * np.float32(255.5)
    return np.clip(out, 0, 255).astype(np.uint8)  # astype truncates, as saturate_cast does


def normalize_for_towers(
    frame: np.ndarray, size: int | None = IMAGE_SIZE, norms: tuple[TowerNorm, ...] = TOWER_NORMS
) -> torch.Tensor:
    """(3 * towers, H, W) float32: the frame normalised for DINOv2 (channels 0-2) and SigLIP (3-5).

    Same arithmetic as the HF processor (``ToTensor`` = x / 255, then ``(x - mean) / std``);
    ``norms`` holds (mean, std) per tower (a checkpoint's ``preprocessor_config.json``).
    """
    frame = check_frame(frame, size=size)
    # a decoded request's frame may be read-only (np.frombuffer): torch needs a writable array
    x = torch.from_numpy(np.require(frame, requirements=["C", "W"])).permute(2, 0, 1).to(torch.float32).div(255.0)
    outs = []
    for mean, std in norms:
        m = torch.tensor(mean, dtype=torch.float32).view(3, 1, 1)
        s = torch.tensor(std, dtype=torch.float32).view(3, 1, 1)
        outs.append((x - m) / s)
    return torch.cat(outs, dim=0).contiguous()


def official_client_frame(raw_env_frame: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """What the official LIBERO client sends a policy server: the raw frame rotated 180 degrees,
    JPEG q95 round trip, antialiased Lanczos-3 resize to ``size`` (its ``prepare_observation``:
    ``get_libero_image`` + ``resize_image_for_policy``). No centre crop: the server does that."""
    return resize_lanczos3_antialias(jpeg_roundtrip(rotate_180(raw_env_frame)), size)


def official_server_frame(prepared: np.ndarray, size: int = IMAGE_SIZE, center_crop: bool = True,
                          name: str = "frame") -> np.ndarray:
    """What the official server makes of a prepared ``size`` x ``size`` frame: (by default) the
    90 %-area centre crop, nothing else (its ``prepare_images_for_vla`` resizes only frames of
    another size; we refuse those instead, see ``team-vla serve``'s image modes)."""
    frame = check_frame(prepared, name=name, size=size)
    return center_crop_resize(frame, CROP_AREA, size) if center_crop else frame


def processor_frame(frame: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """What the HF ``PrismaticImageProcessor`` does to an RGB image before normalising: resize
    to ``size`` x ``size`` (torchvision's ``Resize`` on a PIL image: PIL's bicubic, which
    antialiases; the released ``preprocessor_config.json`` says bicubic, antialias) unless it
    already has that size (torchvision then returns it unchanged), then its centre crop of
    ``size`` (crop_pct 1.0: a no-op after the resize). This is all the official OpenVLA
    ``deploy.py`` server does to a client's frame: no rotation, no JPEG, no 90 % crop."""
    frame = check_frame(frame)
    size = _check_size(size)
    if frame.shape[:2] == (size, size):
        return frame
    return np.asarray(Image.fromarray(frame).resize((size, size), Image.BICUBIC), dtype=np.uint8)


def libero_pipeline(raw_env_frame: np.ndarray, size: int = IMAGE_SIZE, center_crop: bool = True) -> np.ndarray:
    """Raw LIBERO camera frame -> the uint8 ``size`` x ``size`` x 3 image the policy sees.

    Rotate 180 degrees, JPEG q95 round trip, antialiased Lanczos-3 resize, then (by default,
    as the official LIBERO eval does) the 90 %-area centre crop: the official client's
    preparation followed by the official server's.
    """
    return official_server_frame(official_client_frame(raw_env_frame, size), size, center_crop)


def frames_from_pixel_values(pixel_values: torch.Tensor, norms: tuple[TowerNorm, ...] = TOWER_NORMS) -> torch.Tensor:
    """(B, 3 * towers * V, H, W) pixel values -> (B, V, 3, H, W) float32 0-255 frames, as the policy saw them.

    The processed uint8 image is recovered from the last tower's channels by undoing its
    normalisation and rounding (exact for float32 pixel values of uint8 images), so
    frame-difference methods (VLA-Cache, SpecPrune-VLA) compare the raw values their code
    compares without the model passing images twice.
    """
    towers = len(norms)
    b, c, h, w = pixel_values.shape
    if c % (3 * towers):
        raise ValueError(f"pixel_values must have a multiple of {3 * towers} channels, got {c}")
    views = c // (3 * towers)
    mean = torch.tensor(norms[-1][0], dtype=torch.float32, device=pixel_values.device).view(1, 1, 3, 1, 1)
    std = torch.tensor(norms[-1][1], dtype=torch.float32, device=pixel_values.device).view(1, 1, 3, 1, 1)
    last = pixel_values.to(torch.float32).view(b, views, towers, 3, h, w)[:, :, -1]
    return ((last * std + mean) * 255.0).round().clamp(0.0, 255.0)
