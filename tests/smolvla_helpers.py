"""The SmolVLA golden cases (``smolvla_golden/``) as test inputs: the folder, one case's files,
and our model run over the case's own inputs with every intermediate the golden holds recorded."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from team_vla.compress import Compressor, SequenceState

CASES = ["smolvla_small", "smolvla_small_3cam"]


def golden_dir() -> Path:
    """``$TEAM_VLA_SMOLVLA_GOLDEN_DIR``, else ``<repo>/../shared/reference/smolvla_golden``;
    fails (never skips) when it is missing."""
    env = os.environ.get("TEAM_VLA_SMOLVLA_GOLDEN_DIR")
    path = Path(env) if env else Path(__file__).resolve().parents[1] / ".." / "shared" / "reference" / "smolvla_golden"
    if not (path / "README.md").is_file():
        pytest.fail(f"SmolVLA golden data not found at {path}: put shared/ beside the repository or set "
                    "TEAM_VLA_SMOLVLA_GOLDEN_DIR", pytrace=False)
    return path


@dataclass
class Case:
    """One golden case: its JSON, its tensors, its checkpoint folder, the model loaded from it."""

    name: str
    folder: Path
    meta: dict[str, Any]
    tensors: dict[str, torch.Tensor]
    model: Any
    recorded: dict[str, Any] = field(default_factory=dict)

    @property
    def cameras(self) -> list[str]:
        """The checkpoint's image features in order, as the raw-frame keys name them (``image``...)."""
        feats = self.meta["lerobot_config_json"]["input_features"]
        return [k.rsplit(".", 1)[-1] for k, v in feats.items() if v["type"] == "VISUAL"]

    def frames(self) -> list[np.ndarray]:
        return [self.tensors[f"raw_image_{c}_uint8"][0].numpy() for c in self.cameras]

    def raw_state(self) -> np.ndarray:
        """The 8-d state as LeRobot's ``LiberoProcessorStep`` builds it (float32 maths)."""
        t = self.tensors
        quat = t["raw_robot_state.eef.quat"][0].to(torch.float32)
        w = quat[3].clamp(-1, 1)
        den = torch.sqrt(torch.clamp(1 - w * w, min=0.0))
        axis = quat[:3] / den * (2 * torch.acos(w)) if den > 1e-10 else torch.zeros(3)
        pos = t["raw_robot_state.eef.pos"][0].to(torch.float32)
        grip = t["raw_robot_state.gripper.qpos"][0].to(torch.float32)
        return torch.cat([pos, axis, grip]).numpy()


class Recorder(Compressor):
    """Keeps nothing out, records each prefix layer's input and the last layer's output."""

    name = "recorder"

    def __init__(self) -> None:
        super().__init__()
        self.layer_inputs: list[SequenceState] = []
        self.final: SequenceState | None = None

    def before_layer(self, layer: int, state: SequenceState) -> SequenceState:
        self.layer_inputs.append(state)
        return state

    def end(self, state: SequenceState) -> None:
        self.final = state


def load_case(name: str) -> Case:
    from safetensors.torch import load_file

    from team_vla.models.smolvla import SmolVLA

    root = golden_dir()
    meta = json.loads((root / f"config_{name}.json").read_text())
    tensors = load_file(str(root / f"{name}.safetensors"))
    model = SmolVLA.from_pretrained(root / name, vlm_config=root / "hf_repo" / "config.json", tokenizer=root / "hf_repo")
    return Case(name, root / name, meta, tensors, model)


def run_recorded(case: Case) -> dict[str, Any]:
    """The whole pipeline on the case's raw inputs with the golden's noise; every intermediate."""
    model, t = case.model, case.tensors
    rec: dict[str, Any] = {}
    x = model.preprocess([case.frames()], [case.meta["instruction"]], case.raw_state()[None])
    rec["inputs"] = x
    hooks = []
    expert = model.expert

    def keep(name: str, what: str):
        def hook(mod, args, out=None):
            if name not in rec:
                rec[name] = (args[0] if what == "in" else out).detach().clone()
        return hook

    for i, layer in enumerate(expert.layers):
        hooks.append(layer.input_layernorm.register_forward_pre_hook(keep(f"expert_in_{i}", "in")))
        hooks.append(layer.self_attn.k_proj.register_forward_pre_hook(keep(f"expert_step0_layer{i}_k_proj_in", "in")))
        hooks.append(layer.self_attn.k_proj.register_forward_hook(keep(f"expert_step0_layer{i}_k_proj_out", "out")))
        hooks.append(layer.self_attn.v_proj.register_forward_hook(keep(f"expert_step0_layer{i}_v_proj_out", "out")))
    hooks.append(expert.norm.register_forward_pre_hook(keep("expert_hidden_before_norm_step0", "in")))
    hooks.append(model.vision.embeddings.register_forward_hook(keep("vision_embeddings", "out")))
    hooks.append(model.vision.register_forward_hook(keep("vision_last_hidden_state", "out")))
    hooks.append(model.connector.modality_projection.proj.register_forward_pre_hook(keep("pixel_shuffle_out", "in")))
    hooks.append(model.connector.register_forward_hook(keep("image_embeddings", "out")))
    steps: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    plain_step = model.denoise_step

    def step(cache, x_t, t_):
        v = plain_step(cache, x_t, t_)
        steps.append((t_.clone(), x_t.clone(), v.clone()))
        rec.setdefault("cache", cache)
        return v

    recorder = Recorder()
    model.denoise_step = step
    try:
        from team_vla.compress import compressed

        with compressed(model, recorder):
            chunk = model.sample_actions(**x, noise=t["noise"])
    finally:
        del model.denoise_step
        for h in hooks:
            h.remove()
    rec["recorder"] = recorder
    rec["steps"] = steps
    rec["chunk"] = chunk
    return rec
