"""A checkpoint's preprocessor_config.json: its normalisation is read, and any setting our
image pipeline cannot honour is an error naming the field (never built-in constants used
silently)."""

from __future__ import annotations

import copy
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from team_vla.models.prismatic.image import TOWER_NORMS
from team_vla.models.prismatic.processor import OFTProcessor
from team_vla.models.prismatic.preprocessor_config import read_tower_norms

#: the fields of the released OpenVLA-OFT preprocessor_config.json that matter here
OFFICIAL = {
    "image_processor_type": "PrismaticImageProcessor",
    "image_resize_strategy": "resize-naive",
    "input_sizes": [[3, 224, 224], [3, 224, 224]],
    "interpolations": ["bicubic", "bicubic"],
    "means": [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]],
    "stds": [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]],
    "tvf_crop_params": [{"output_size": [224, 224]}, {"output_size": [224, 224]}],
    "tvf_do_letterbox": False,
    "tvf_letterbox_fill": None,
    "tvf_normalize_params": [
        {"inplace": False, "mean": [0.484375, 0.455078125, 0.40625], "std": [0.228515625, 0.2236328125, 0.224609375]},
        {"inplace": False, "mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5]},
    ],
    "tvf_resize_params": [
        {"antialias": True, "interpolation": 3, "max_size": None, "size": [224, 224]},
        {"antialias": True, "interpolation": 3, "max_size": None, "size": [224, 224]},
    ],
    "use_fused_vision_backbone": True,
}


def _folder(tmp_path: Path, tokenizer_dir: Path, config: dict | str | None) -> Path:
    folder = tmp_path / "ckpt"
    folder.mkdir()
    shutil.copy(tokenizer_dir / "tokenizer.json", folder / "tokenizer.json")
    if config is not None:
        text = config if isinstance(config, str) else json.dumps(config)
        (folder / "preprocessor_config.json").write_text(text)
    return folder


def test_official_settings_are_read_and_equal_the_built_in_pipeline(tmp_path: Path, llama2_tokenizer_dir: Path) -> None:
    assert read_tower_norms(_write(tmp_path, OFFICIAL), 224) == TOWER_NORMS
    with_file = OFTProcessor.from_pretrained(_folder(tmp_path, llama2_tokenizer_dir, OFFICIAL))
    frames = [np.random.default_rng(0).integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(2)]
    plain = OFTProcessor.synthetic()
    assert np.array_equal(with_file.encode_images([frames]).numpy(), plain.encode_images([frames]).numpy())


def test_read_normalisation_is_the_one_used(tmp_path: Path) -> None:
    """Within tolerance of the expected values, the folder's numbers are what the pixels see."""
    cfg = copy.deepcopy(OFFICIAL)
    cfg["tvf_normalize_params"][1]["mean"] = [0.5000004, 0.5, 0.5]
    norms = read_tower_norms(_write(tmp_path, cfg), 224)
    assert norms[1][0] == (0.5000004, 0.5, 0.5)
    frame = np.full((224, 224, 3), 128, dtype=np.uint8)
    proc = OFTProcessor.synthetic(tower_norms=norms, center_crop=False)
    from team_vla.models.prismatic.image import normalize_for_towers

    out = normalize_for_towers(frame, norms=norms)
    assert float(out[3, 0, 0]) == pytest.approx((128 / 255 - 0.5000004) / 0.5, abs=1e-7)
    assert proc.tower_norms == norms


def _write(tmp_path: Path, cfg: dict) -> Path:
    path = tmp_path / "preprocessor_config.json"
    path.write_text(json.dumps(cfg))
    return path


def _edit(path: str, value: object) -> dict:
    cfg = copy.deepcopy(OFFICIAL)
    node: object = cfg
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[int(k)] if k.isdigit() else node[k]  # type: ignore[index]
    last = keys[-1]
    node[int(last) if last.isdigit() else last] = value  # type: ignore[index]
    return cfg


@pytest.mark.parametrize(
    "edit, value, field",
    [
        ("tvf_normalize_params.0.mean", [0.485, 0.456, 0.406], "tvf_normalize_params[0].mean"),
        ("tvf_normalize_params.1.std", [0.25, 0.25, 0.25], "tvf_normalize_params[1].std"),
        ("tvf_normalize_params.0.std", [0.2, 0.2], "tvf_normalize_params[0].std"),
        ("tvf_resize_params.0.size", [256, 256], "tvf_resize_params[0].size"),
        ("tvf_crop_params.1.output_size", [200, 200], "tvf_crop_params[1].output_size"),
        ("image_resize_strategy", "letterbox", "image_resize_strategy"),
        ("tvf_do_letterbox", True, "tvf_do_letterbox"),
        ("use_fused_vision_backbone", False, "use_fused_vision_backbone"),
    ],
)
def test_a_setting_that_disagrees_is_an_error_naming_the_field(
    tmp_path: Path, llama2_tokenizer_dir: Path, edit: str, value: object, field: str
) -> None:
    with pytest.raises(ValueError, match=re.escape(field)):
        OFTProcessor.from_pretrained(_folder(tmp_path, llama2_tokenizer_dir, _edit(edit, value)))


def test_corrupt_file_names_the_file(tmp_path: Path, llama2_tokenizer_dir: Path) -> None:
    with pytest.raises(ValueError, match="preprocessor_config.json is not a readable JSON"):
        OFTProcessor.from_pretrained(_folder(tmp_path, llama2_tokenizer_dir, "{not json"))


def test_model_load_refuses_a_mismatching_folder(tmp_path: Path, tiny_checkpoint: Path, llama2_tokenizer_dir: Path) -> None:
    from team_vla.models.openvla_oft import OpenVLAOFT

    folder = tmp_path / "copy"
    shutil.copytree(tiny_checkpoint, folder)
    shutil.copy(llama2_tokenizer_dir / "tokenizer.json", folder / "tokenizer.json")
    (folder / "preprocessor_config.json").write_text(json.dumps(_edit("tvf_normalize_params.0.std", [0.3, 0.3, 0.3])))
    with pytest.raises(ValueError, match=r"tvf_normalize_params\[0\]\.std"):
        OpenVLAOFT.from_pretrained(folder, dtype=torch.float32)
    (folder / "preprocessor_config.json").write_text(json.dumps(OFFICIAL))
    model = OpenVLAOFT.from_pretrained(folder, dtype=torch.float32)
    assert model.processor.tower_norms == TOWER_NORMS
