"""Read a pi0 golden case (``config_<case>.json`` + ``<case>.safetensors``) made by openpi.

Any case made the same way (``pi0_golden/README.md``) works: the config gives openpi's
``Pi0Config``, the Gemma variants and the SigLIP overrides; the tensors give the inputs,
intermediates and outputs. The model is the recipe model (``Pi0.random(config, seed=0)``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from team_vla.models.pi0.config import Pi0Config

__all__ = ["GoldenCase", "LEROBOT_CASES", "LeRobotGoldenCase", "load_golden_case", "load_lerobot_case", "golden_config", "VIEWS"]

#: openpi's camera slot names, in prefix order
VIEWS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")


@dataclass
class GoldenCase:
    name: str
    meta: dict[str, Any]
    tensors: dict[str, Tensor]
    config: Pi0Config
    model: Any  # Pi0 (recipe weights, float32)

    def inputs(self) -> dict[str, Tensor]:
        """``sample_actions`` keyword arguments of the stored call."""
        g = self.tensors
        return {
            "images": torch.stack([g[f"image_{v}"] for v in VIEWS], dim=1),
            "image_masks": g["image_masks"].bool()[None],
            "tokens": g["tokenized_prompt"],
            "token_masks": g["tokenized_prompt_mask"].bool(),
            "state": g["state"],
            "noise": g["noise"],
        }


def golden_config(meta: dict[str, Any]) -> Pi0Config:
    """Our config from a golden ``config_<case>.json``."""
    return Pi0Config.from_openpi(meta["pi0_config"], meta.get("gemma_variants"), meta.get("small_vision_override"))


def load_golden_case(folder: str | Path, case: str) -> GoldenCase:
    from safetensors.torch import load_file

    from team_vla.models.pi0.model import Pi0

    folder = Path(folder)
    meta_path, data_path = folder / f"config_{case}.json", folder / f"{case}.safetensors"
    for p in (meta_path, data_path):
        if not p.is_file():
            raise FileNotFoundError(f"golden case {case!r}: {p} is missing")
    meta = json.loads(meta_path.read_text())
    config = golden_config(meta)
    model = Pi0.random(config, seed=0, fast=False)
    return GoldenCase(case, meta, load_file(str(data_path)), config, model)


#: the LeRobot cases of ``pi0_golden/lerobot/`` (LeRobot 0.4.4: abs, pi05; 0.6.1: rel, 061 pi05)
LEROBOT_CASES = ("lerobot_pi0_abs", "lerobot_pi05", "lerobot_pi0_rel", "lerobot061_pi05")


@dataclass
class LeRobotGoldenCase:
    """A LeRobot case: its JSON, its tensors, and LeRobot's own saved checkpoint folder."""

    name: str
    meta: dict[str, Any]
    tensors: dict[str, Tensor]
    folder: Path  # the checkpoint folder LeRobot wrote
    tokenizer: Path  # the golden's small SentencePiece model

    def config(self) -> Pi0Config:
        """The small sizes the case was built with (``small_overrides``); the rest from the folder."""
        from team_vla.models.pi0.checkpoint import config_from_folder, inspect_folder
        from team_vla.models.pi0.config import GemmaConfig, SiglipConfig

        o = self.meta["small_overrides"]
        vocab = int(o["vocab_size"])
        vision = {k: v for k, v in o["siglip"].items() if k != "projection_dim"}
        base = config_from_folder(inspect_folder(self.folder))
        return base.with_(vlm=GemmaConfig(**o["gemma_2b"], vocab_size=vocab),
                          expert=GemmaConfig(**o["gemma_300m"], vocab_size=vocab), vision=SiglipConfig(**vision))

    def load(self, **overrides: Any) -> Any:
        from team_vla.models.pi0.model import Pi0

        return Pi0.from_pretrained(self.folder, config=self.config(), dtype=torch.float32, tokenizer=self.tokenizer,
                                   **overrides)

    def frames(self) -> list[Any]:
        """The env frames (agent view, wrist view) as uint8 H x W x 3."""
        return [self.tensors[k][0].numpy() for k in ("raw_image_agentview_uint8", "raw_image_wrist_uint8")]

    def raw_state(self) -> Any:
        """The 8-d state after LeRobot's LIBERO env processor (eef pos, axis-angle, gripper)."""
        return self.tensors["env_pre.observation.state"][0].double().numpy()


def load_lerobot_case(folder: str | Path, case: str) -> LeRobotGoldenCase:
    """``folder`` is ``pi0_golden/lerobot`` (config_<case>.json, <case>.safetensors, <case>/, tokenizer/)."""
    from safetensors.torch import load_file

    folder = Path(folder)
    paths = [folder / f"config_{case}.json", folder / f"{case}.safetensors", folder / case / "model.safetensors",
             folder / "tokenizer" / "tokenizer.model"]
    for p in paths:
        if not p.is_file():
            raise FileNotFoundError(f"LeRobot golden case {case!r}: {p} is missing")
    meta = json.loads(paths[0].read_text())
    return LeRobotGoldenCase(case, meta, load_file(str(paths[1])), folder / case, paths[3])
