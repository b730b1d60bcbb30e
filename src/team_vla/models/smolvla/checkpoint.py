"""Strict, read-only loading of LeRobot SmolVLA folders (and writing them).

A folder is what LeRobot's ``policy.save_pretrained`` and the processors' ``save_pretrained``
write (``smolvla_golden/README.md``): ``config.json`` (``type: smolvla``, features,
``chunk_size``, ``n_action_steps``, ...), ``model.safetensors`` (names with ``model.``),
``policy_preprocessor.json`` (its ``tokenizer_processor`` and ``normalizer_processor``
steps; the latter's ``state_file`` holds ``observation.state.{mean,std,...}``) and
``policy_postprocessor.json`` (``unnormalizer_processor``, ``action.{mean,std,...}``).

The VLM geometry is not in the folder (LeRobot reads SmolVLM2's from the hub): pass its HF
``config.json`` as ``vlm_config``; without one the folder's ``team_vla_vlm_config.json``
(written by :func:`save_folder`) is used, else SmolVLM2-500M's built in code. Every tensor
the model has must be stored exactly once with its shape; anything else is an error naming
the file. Nothing in the folder is ever written.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from team_vla.models.smolvla.config import SmolVLAConfig, vlm_from_hf_config
from team_vla.models.smolvla.processor import NormStats, SmolVLATokenizer

__all__ = ["config_from_lerobot", "load_folder", "save_folder", "VLM_CONFIG_FILE"]

VLM_CONFIG_FILE = "team_vla_vlm_config.json"
_POLICY_FIELDS = ("chunk_size", "n_action_steps", "max_state_dim", "max_action_dim", "num_steps", "tokenizer_max_length",
                  "pad_language_to", "empty_cameras", "num_vlm_layers", "num_expert_layers", "self_attn_every_n_layers",
                  "expert_width_multiplier", "attention_mode", "min_period", "max_period")


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} not found (a LeRobot SmolVLA folder has config.json, model.safetensors, "
                                "policy_preprocessor.json, policy_postprocessor.json)") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from None


def config_from_lerobot(data: Mapping[str, Any], base: SmolVLAConfig, source: str = "config.json") -> SmolVLAConfig:
    """``base`` (the VLM geometry) with a LeRobot SmolVLA ``config.json``'s policy fields."""
    if data.get("type") != "smolvla":
        raise ValueError(f"{source}: type must be 'smolvla', got {data.get('type')!r}")
    if data.get("add_image_special_tokens"):
        raise ValueError(f"{source}: add_image_special_tokens=True is not supported (smolvla_base uses False)")
    if data.get("prefix_length", -1) not in (-1, None):
        raise ValueError(f"{source}: prefix_length must be -1 (no prefix padding), got {data.get('prefix_length')!r}")
    if data.get("adapt_to_pi_aloha") or data.get("use_delta_joint_actions_aloha"):
        raise ValueError(f"{source}: the ALOHA adaptations are not supported")
    features = data.get("input_features") or {}
    cams = tuple(k for k, v in features.items() if isinstance(v, Mapping) and v.get("type") == "VISUAL")
    states = [v for v in features.values() if isinstance(v, Mapping) and v.get("type") == "STATE"]
    actions = [v for v in (data.get("output_features") or {}).values() if isinstance(v, Mapping) and v.get("type") == "ACTION"]
    if not cams or len(states) != 1 or len(actions) != 1:
        raise ValueError(f"{source}: needs >= 1 VISUAL input feature, one STATE and one ACTION feature")
    norm = data.get("normalization_mapping") or {}
    if norm and (norm.get("STATE") != "MEAN_STD" or norm.get("ACTION") != "MEAN_STD" or norm.get("VISUAL", "IDENTITY") != "IDENTITY"):
        raise ValueError(f"{source}: normalization_mapping must be VISUAL IDENTITY, STATE/ACTION MEAN_STD, got {norm}")
    changes: dict[str, Any] = {k: data[k] for k in _POLICY_FIELDS if k in data}
    changes["cameras"] = cams
    changes["state_dim"] = int(states[0]["shape"][-1])
    changes["action_dim"] = int(actions[0]["shape"][-1])
    if "resize_imgs_with_padding" in data and data["resize_imgs_with_padding"] is not None:
        changes["resize_imgs_with_padding"] = tuple(data["resize_imgs_with_padding"])
    return base.with_(**changes)


def _vlm_base(folder: Path, vlm_config: str | Path | Mapping[str, Any] | None) -> SmolVLAConfig:
    if vlm_config is None and (folder / VLM_CONFIG_FILE).is_file():
        vlm_config = folder / VLM_CONFIG_FILE
    if vlm_config is None:
        return SmolVLAConfig.full()
    data = vlm_config if isinstance(vlm_config, Mapping) else _read_json(Path(vlm_config))
    vision, text, factor = vlm_from_hf_config(data)
    return SmolVLAConfig.full(vision=vision, text=text, scale_factor=factor)


def _step(pipeline: Mapping[str, Any], name: str, source: Path) -> Mapping[str, Any]:
    for s in pipeline.get("steps", []):
        if s.get("registry_name") == name:
            return s
    raise ValueError(f"{source} has no {name!r} step")


def _stats(folder: Path, step: Mapping[str, Any], source: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    cfg = step.get("config", {})
    if float(cfg.get("eps", 1e-8)) != 1e-8:
        raise ValueError(f"{source}: normalizer eps must be 1e-8, got {cfg.get('eps')}")
    file = step.get("state_file")
    if not file or not (folder / file).is_file():
        raise FileNotFoundError(f"{source}: the statistics file {file!r} is missing from {folder}")
    return load_file(str(folder / file))


def load_folder(
    cls: type, path: str | Path, vlm_config: Any, tokenizer: str | Path | None, device: torch.device, changes: Mapping[str, Any],
) -> Any:
    """A ``cls`` (SmolVLA) with the folder's weights, statistics and (if found) tokenizer."""
    from safetensors import safe_open

    folder = Path(path)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder} is not a folder (a LeRobot SmolVLA checkpoint folder)")
    cfg = config_from_lerobot(_read_json(folder / "config.json"), _vlm_base(folder, vlm_config), str(folder / "config.json"))
    pre_path, post_path = folder / "policy_preprocessor.json", folder / "policy_postprocessor.json"
    pre, post = _read_json(pre_path), _read_json(post_path)
    tok_step = _step(pre, "tokenizer_processor", pre_path).get("config", {})
    # the processor is what lerobot-eval runs: its max_length / padding win over config.json
    cfg = cfg.with_(tokenizer_max_length=int(tok_step.get("max_length", cfg.tokenizer_max_length)),
                    pad_language_to=str(tok_step.get("padding", cfg.pad_language_to)))
    if tok_step.get("padding_side", "right") != "right" or tok_step.get("truncation", True) is not True:
        raise ValueError(f"{pre_path}: the tokenizer step must pad on the right and truncate, got {dict(tok_step)}")
    cfg = cfg.with_(**dict(changes)) if changes else cfg
    with torch.device("meta"):
        model = cls(cfg)
    weights = folder / "model.safetensors"
    if not weights.is_file():
        raise FileNotFoundError(f"{weights} not found")
    want = {n: tuple(t.shape) for n, t in model.state_dict().items()}
    with safe_open(str(weights), framework="pt") as f:
        have = set(f.keys())
        missing, unknown = sorted(set(want) - have), sorted(have - set(want))
        if missing or unknown:
            raise ValueError(f"{weights} does not match a SmolVLA of this config: missing {len(missing)} {missing[:5]}, "
                             f"unexpected {len(unknown)} {unknown[:5]} (pass vlm_config= for a VLM other than SmolVLM2-500M)")
        for name, shape in want.items():
            t = f.get_tensor(name)
            if tuple(t.shape) != shape:
                raise ValueError(f"{weights}: {name} has shape {tuple(t.shape)}, the model needs {shape}")
            if not t.is_floating_point():
                raise ValueError(f"{weights}: {name} has dtype {t.dtype}, expected floating point")
            owner, _, leaf = name.rpartition(".")
            setattr(model.get_submodule(owner), leaf, nn.Parameter(t.to(device=device, dtype=torch.float32), requires_grad=False))
    model.eval().requires_grad_(False)
    state_stats = _stats(folder, _step(pre, "normalizer_processor", pre_path), pre_path)
    action_stats = _stats(folder, _step(post, "unnormalizer_processor", post_path), post_path)
    model.norm_stats = NormStats.from_flat({**{k: v for k, v in state_stats.items() if k.startswith("observation.state.")},
                                            **{k: v for k, v in action_stats.items() if k.startswith("action.")}},
                                           f"{pre_path} / {post_path}")
    tok = Path(tokenizer) if tokenizer is not None else folder / "tokenizer.json"
    if tokenizer is not None or tok.is_file():
        model.tokenizer = SmolVLATokenizer(tok, cfg.tokenizer_max_length, cfg.pad_language_to)
        if model.tokenizer.vocab_size > cfg.text.vocab_size:
            raise ValueError(f"tokenizer {tok} has {model.tokenizer.vocab_size} ids, the model only {cfg.text.vocab_size}")
    else:
        model._tokenizer_error = (f"{folder} has no tokenizer.json: pass tokenizer=FILE (--tokenizer FILE), SmolVLM2's "
                                  "tokenizer.json (HuggingFaceTB/SmolVLM2-500M-Video-Instruct)")
    return model


def _features(cfg: SmolVLAConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    s = cfg.vision.image_size
    inputs: dict[str, Any] = {c: {"type": "VISUAL", "shape": [3, s, s]} for c in cfg.cameras}
    inputs["observation.state"] = {"type": "STATE", "shape": [cfg.state_dim]}
    return inputs, {"action": {"type": "ACTION", "shape": [cfg.action_dim]}}


def save_folder(model: Any, folder: str | Path) -> Path:
    """LeRobot's layout for ``model``, plus ``team_vla_vlm_config.json`` (the VLM geometry)."""
    from safetensors.torch import save_file

    cfg: SmolVLAConfig = model.config
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    inputs, outputs = _features(cfg)
    norm_map = {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"}
    config = {"type": "smolvla", "n_obs_steps": 1, "input_features": inputs, "output_features": outputs,
              "normalization_mapping": norm_map, "resize_imgs_with_padding": list(cfg.resize_imgs_with_padding),
              "add_image_special_tokens": False, "prefix_length": -1, "load_vlm_weights": False,
              "vlm_model_name": "HuggingFaceTB/SmolVLM2-500M-Video-Instruct",
              **{k: getattr(cfg, k) for k in _POLICY_FIELDS}}
    (out / "config.json").write_text(json.dumps(config, indent=4))
    save_file({n: t.detach().contiguous().cpu() for n, t in model.state_dict().items()}, str(out / "model.safetensors"))
    ns = model.norm_stats
    if ns is None:
        raise ValueError("save_pretrained needs norm stats (model.norm_stats is None)")
    f32 = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    save_file({"observation.state.mean": f32(ns.state_mean), "observation.state.std": f32(ns.state_std),
               "action.mean": f32(ns.action_mean), "action.std": f32(ns.action_std)},
              str(out / "policy_preprocessor_step_5_normalizer_processor.safetensors"))
    save_file({"action.mean": f32(ns.action_mean), "action.std": f32(ns.action_std)},
              str(out / "policy_postprocessor_step_0_unnormalizer_processor.safetensors"))
    feats = {**inputs, **outputs}
    pre = {"name": "policy_preprocessor", "steps": [
        {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
        {"registry_name": "to_batch_processor", "config": {}},
        {"registry_name": "smolvla_new_line_processor", "config": {}},
        {"registry_name": "tokenizer_processor", "config": {"max_length": cfg.tokenizer_max_length, "task_key": "task",
         "padding_side": "right", "padding": cfg.pad_language_to, "truncation": True,
         "tokenizer_name": "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"}},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
        {"registry_name": "normalizer_processor", "config": {"eps": 1e-8, "features": feats, "norm_map": norm_map},
         "state_file": "policy_preprocessor_step_5_normalizer_processor.safetensors"}]}
    post = {"name": "policy_postprocessor", "steps": [
        {"registry_name": "unnormalizer_processor", "config": {"eps": 1e-8, "features": outputs, "norm_map": norm_map},
         "state_file": "policy_postprocessor_step_0_unnormalizer_processor.safetensors"},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}}]}
    (out / "policy_preprocessor.json").write_text(json.dumps(pre, indent=2))
    (out / "policy_postprocessor.json").write_text(json.dumps(post, indent=2))
    v, t = cfg.vision, cfg.text
    vlm = {"model_type": "smolvlm", "scale_factor": cfg.scale_factor,
           "vision_config": {"hidden_size": v.hidden_size, "intermediate_size": v.intermediate_size,
                             "num_hidden_layers": v.num_hidden_layers, "num_attention_heads": v.num_attention_heads,
                             "patch_size": v.patch_size, "image_size": v.image_size, "layer_norm_eps": v.layer_norm_eps},
           "text_config": {"hidden_size": t.width, "intermediate_size": t.mlp_dim, "num_hidden_layers": t.depth,
                           "num_attention_heads": t.num_heads, "num_key_value_heads": t.num_kv_heads, "head_dim": t.head_dim,
                           "vocab_size": t.vocab_size, "rms_norm_eps": t.rms_norm_eps}}
    (out / VLM_CONFIG_FILE).write_text(json.dumps(vlm, indent=2))
    tok = getattr(model.tokenizer, "path", None)
    if tok is not None:
        (out / "tokenizer.json").write_bytes(Path(tok).read_bytes())
    return out
