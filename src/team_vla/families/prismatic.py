"""OpenVLA-OFT (``oft``) and the original OpenVLA (``openvla``): the two Prismatic families.

Both load an official folder and share the vision towers, the projector and the Llama-2
backbone; they differ in their views (OFT: agent + wrist, OpenVLA: agent), their heads
(OFT: a parallel chunk, OpenVLA: seven action tokens decoded), their LIBERO protocol and
their wire payload.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Mapping

from team_vla.families.registry import Family, Lengths, register


def _ready(model: Any) -> Any:
    """A missing tokenizer surfaces now (``FileNotFoundError``), not at the first query."""
    if isinstance(getattr(type(model), "processor", None), property):
        model.processor  # noqa: B018
    return model


def _config(spec: Any, tiny: Any) -> Any:
    if spec.layers is None:
        return tiny
    return tiny.with_(text=dataclasses.replace(tiny.text, num_hidden_layers=spec.layers))


def _unnorm_key(model: Any, suite: str) -> str:
    from team_vla.models.prismatic.stats import suite_unnorm_key

    return suite_unnorm_key(model.norm_stats, suite)  # as the official eval resolves it


def _prompt_room(model: Any) -> int:
    """Prompt tokens (after BOS) that fit the positions beside the visual, proprio, action and
    stop tokens (OFT), or beside the visual tokens and the decode steps (OpenVLA)."""
    from team_vla.models.openvla.config import OpenVLAConfig

    config = model.config
    side = int(config.image_sizes[0]) // 14  # both towers' patch size
    visual = int(config.num_images) * side * side
    if isinstance(config, OpenVLAConfig):  # the first action token reads the prompt's last position
        fixed = 1 + visual + int(config.action_dim) - 1
    else:
        fixed = 1 + visual + 1 + int(config.num_readout) + 1
    return int(config.text.max_position_embeddings) - fixed


def _view_pixels(model: Any, frames: Any) -> list[Any]:
    """The frames its towers read: LIBERO's pipeline (rotate, JPEG, resize, centre crop)."""
    from team_vla.models.prismatic.image import libero_pipeline

    proc = model.processor
    return [libero_pipeline(f, proc.image_size, center_crop=proc.center_crop) for f in frames]


# ---------------------------------------------------------------------- OpenVLA-OFT
def _oft_query(model: Any, frames: Any, instruction: str, state: Any, key: str | None) -> Any:
    """One ``forward_tokens`` on the processor's output; the state normalised with ``key``'s
    statistics (the normalised zero state when it is unknown, e.g. for a picture)."""
    import torch

    proc = model.processor([list(frames)], [instruction])
    if state is None:
        proprio = torch.zeros(1, model.config.proprio_dim, dtype=torch.float32)
    else:
        key = model.resolve_unnorm_key(key)
        proprio = torch.from_numpy(model.normalize_proprio(state[None], key)).to(torch.float32)

    def forward() -> Any:
        return model.forward_tokens(proc["input_ids"], proc["pixel_values"], proprio,
                                    attention_mask=proc["attention_mask"], instruction_mask=proc["instruction_mask"])

    return forward



def _oft_load(folder: Path, spec: Any, dtype: Any) -> Any:
    from team_vla.models.openvla_oft import OpenVLAOFT

    return _ready(OpenVLAOFT.from_pretrained(folder, dtype=dtype, device=spec.device))


def _oft_random(spec: Any, dtype: Any) -> Any:
    from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT

    return OpenVLAOFT.random(_config(spec, OFTConfig.tiny()), seed=spec.model_seed, dtype=dtype, device=spec.device)


def _oft_policy(model: Any, key: str | None, info: Any) -> Any:
    from team_vla.eval.policy import OFTPolicy

    return OFTPolicy(model, str(key), info)


def _oft_preset(model: Any, preset: str, options: Mapping[str, Any]) -> Any:
    from team_vla.compress.api import make_options

    return make_options("team", preset=preset, **dict(options))  # the paper's presets are OFT's own


def _oft_flops(model: Any, lengths: Lengths, views: int) -> float:
    from team_vla.flops.oft import trace_flops

    seq, kv, mlp = lengths
    return trace_flops(model, list(seq), kv_len_per_layer=list(kv), mlp_len_per_layer=list(mlp)).total


OFT = register(Family(
    name="oft", title="OpenVLA-OFT", models="team_vla.models.openvla_oft", random_models=("tiny",),
    views=("agent view", "wrist view"), wire="oft", load=_oft_load, random=_oft_random, model_tag=lambda m: "",
    make_policy=_oft_policy, team_preset=_oft_preset, unnorm_key=_unnorm_key, forward_flops=_oft_flops,
    prompt_room=_prompt_room, view_pixels=_view_pixels, one_query=_oft_query,
    takes=frozenset({"layers", "unnorm_key"}),
))


# ---------------------------------------------------------------------- the original OpenVLA
def _openvla_query(model: Any, frames: Any, instruction: str, state: Any, key: str | None) -> Any:
    """One ``predict_action`` on the agent view: the prefill, then the decode steps."""
    return lambda: model.predict_action(frames[0], instruction, unnorm_key=key)



def _openvla_load(folder: Path, spec: Any, dtype: Any) -> Any:
    from team_vla.models.openvla import OpenVLA

    return _ready(OpenVLA.from_pretrained(folder, dtype=dtype, device=spec.device))


def _openvla_random(spec: Any, dtype: Any) -> Any:
    from team_vla.models.openvla import OpenVLA, OpenVLAConfig

    return OpenVLA.random(_config(spec, OpenVLAConfig.tiny()), seed=spec.model_seed, dtype=dtype, device=spec.device)


def _openvla_policy(model: Any, key: str | None, info: Any) -> Any:
    from team_vla.eval.policy import OpenVLAPolicy

    return OpenVLAPolicy(model, str(key), info)


def _openvla_preset(model: Any, preset: str, options: Mapping[str, Any]) -> Any:
    return model.team_preset(preset, **dict(options))  # M scaled to one view, read-out guides


def _openvla_flops(model: Any, lengths: Lengths, views: int) -> float:
    from team_vla.flops.openvla import openvla_analytic_flops

    seq, kv, mlp = lengths
    return openvla_analytic_flops(model, list(seq), list(kv), list(mlp)).total


OPENVLA = register(Family(
    name="openvla", title="OpenVLA", models="team_vla.models.openvla", random_models=("openvla-tiny",),
    views=("agent view",), wire="openvla", load=_openvla_load, random=_openvla_random,
    model_tag=lambda m: "[openvla]", make_policy=_openvla_policy, team_preset=_openvla_preset,
    unnorm_key=_unnorm_key, forward_flops=_openvla_flops, prompt_room=_prompt_room, view_pixels=_view_pixels,
    one_query=_openvla_query, takes=frozenset({"layers", "unnorm_key"}), studies=("layer", "tau", "budget"),
))
