"""SmolVLA (``smolvla``): LeRobot's SmolVLM2 prefix with a flow-matching action expert.

A LeRobot ``save_pretrained`` folder loads (``team_vla.models.smolvla``); the VLM geometry is
SmolVLM2-500M's, built in code, and the tokenizer is SmolVLM2's ``tokenizer.json`` (``--tokenizer``
or the folder's own). The policy is LeRobot's LIBERO protocol for SmolVLA (``smolvla.md``
section 3): frames flipped in H and W, the 8-d state (eef pos, axis-angle, gripper qpos), the
chunk's first ``n_action_steps`` actions executed before the next query (the checkpoint's
config: 50 for ``smolvla_base``), actions sent as predicted. Its wire payload (``smolvla``) is
not one ``team-vla serve`` speaks yet: the server refuses it by name (as pi0's).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from team_vla.families.registry import Family, Lengths, register


def _ready(net: Any) -> Any:
    """A missing tokenizer or statistics file surfaces now (``FileNotFoundError``)."""
    if net.tokenizer is None:
        raise FileNotFoundError(net._tokenizer_error)
    if net.norm_stats is None:
        raise FileNotFoundError(net._norm_stats_error)
    return net


def _load(folder: Path, spec: Any, dtype: Any) -> Any:
    import torch

    from team_vla.models.smolvla import SmolVLA

    if dtype != torch.float32:
        raise ValueError("SmolVLA runs in float32 here (LeRobot's bfloat16 VLM is not reproduced)")
    return _ready(SmolVLA.from_pretrained(folder, tokenizer=spec.tokenizer, device=spec.device))


def _random(spec: Any, dtype: Any) -> Any:
    from team_vla.models.smolvla import SmolVLA, SmolVLAConfig

    # smolvla-full: SmolVLA's real shape (SmolVLM2-500M geometry, ~450 M parameters), the benchmarks' model
    config = SmolVLAConfig.full() if spec.random_model.endswith("-full") else SmolVLAConfig.tiny()
    if spec.layers is not None:
        config = config.with_(num_vlm_layers=spec.layers)
    net = SmolVLA.random(config, seed=spec.model_seed, device=spec.device)
    if spec.tokenizer is not None:
        from team_vla.models.smolvla.processor import SmolVLATokenizer

        net.tokenizer = SmolVLATokenizer(spec.tokenizer, config.tokenizer_max_length, config.pad_language_to)
    return _ready(net)


def _tag(net: Any) -> str:
    return f"[smolvla;n_action_steps={net.config.n_action_steps}]"


def _policy(model: Any, key: str | None, info: Any) -> Any:
    # LeRobot's action queue = the openpi client's chunking with n_action_steps actions a query
    from team_vla.eval.pi0_policy import Pi0Policy

    return Pi0Policy(model, info, replan_steps=int(model.config.n_action_steps))


def _preset(model: Any, preset: str, options: Mapping[str, Any]) -> Any:
    return model.team_preset(preset).replace(**dict(options))  # merge at layer 8 of 16, M scaled to 128 tokens


def _flops(model: Any, lengths: Lengths, views: int) -> float:
    from team_vla.flops.smolvla import smolvla_trace_flops

    seq, kv, mlp = lengths
    return smolvla_trace_flops(model, list(seq), kv_len_per_layer=list(kv), mlp_len_per_layer=list(mlp), views=views).total


def _prompt_room(model: Any) -> int:
    return int(model.config.tokenizer_max_length) - 1  # the closing "\n" takes one slot


def _view_pixels(model: Any, frames: Any) -> list[Any]:
    """What the tower reads of each view: flipped in H and W, resized with padding (uint8 for the figure)."""
    import numpy as np
    import torch

    from team_vla.models.smolvla.processor import frame_to_model_image

    size = int(model.config.vision.image_size)
    images = [((frame_to_model_image(f, size) + 1) * 127.5).round().clamp(0, 255).to(torch.uint8) for f in frames]
    return [np.asarray(img.permute(1, 2, 0)) for img in images]


def _one_query(model: Any, frames: Any, instruction: str, state: Any, key: str | None) -> Any:
    """One ``predict_action`` (the prefix, then the expert's steps); the zero state when unknown."""
    import numpy as np

    raw = np.zeros(8) if state is None else state
    return lambda: model.predict_action(list(frames), instruction, raw)


SMOLVLA = register(Family(
    name="smolvla", title="SmolVLA", models="team_vla.models.smolvla", random_models=("smolvla-tiny", "smolvla-full"),
    views=("agent view", "wrist view"), wire="smolvla", load=_load, random=_random, model_tag=_tag, make_policy=_policy,
    team_preset=_preset, unnorm_key=lambda model, suite: None, forward_flops=_flops, prompt_room=_prompt_room,
    view_pixels=_view_pixels, one_query=_one_query,
    dtypes=("float32",), checkpoint_dtype="float32", random_dtype="float32",
    takes=frozenset({"tokenizer", "layers"}), studies=("layer", "tau", "budget"),
))
