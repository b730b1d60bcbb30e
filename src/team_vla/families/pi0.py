"""pi0 (``pi0``) and pi0.5 (``pi05``): PaliGemma with a flow-matching action expert (openpi).

One model class serves both (``Pi0Config.is_pi05``); a folder is checked to hold the
family it is loaded as. The policy is the openpi LIBERO client's (5 actions executed per
query, actions sent as predicted); the checkpoint conventions in force join the model id.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from team_vla.families.registry import Family, Lengths, register


def _ready(net: Any) -> Any:
    """A missing tokenizer or norm statistics surface now (``FileNotFoundError``)."""
    if net.tokenizer is None:
        raise FileNotFoundError(net._tokenizer_error)
    if not hasattr(net.norm_stats, "mode"):
        raise FileNotFoundError(net._norm_stats_error)
    return net


def _loader(pi05: bool) -> Any:
    def load(folder: Path, spec: Any, dtype: Any) -> Any:
        from team_vla.models.pi0 import Pi0

        net = Pi0.from_pretrained(folder, dtype=dtype, device=spec.device, tokenizer=spec.tokenizer,
                                  **dict(spec.conventions))
        if net.config.is_pi05 != pi05:
            raise ValueError(f"--model {spec.family} but {folder} holds a {'pi0.5' if net.config.is_pi05 else 'pi0'} "
                             "checkpoint")
        return _ready(net)

    return load


def _random(spec: Any, dtype: Any) -> Any:
    from team_vla.models.pi0 import Pi0, Pi0Config

    pi05 = spec.family == "pi05"
    if spec.random_model.endswith("-full"):  # openpi's LIBERO shape (3.5 B): the benchmarks' model
        config = Pi0Config.pi05() if pi05 else Pi0Config.pi0()
    else:
        config = Pi0Config.tiny(pi05=pi05)
    net = Pi0.random(config, seed=spec.model_seed, dtype=dtype, device=spec.device)
    if spec.tokenizer is not None:
        from team_vla.models.pi0.tokenizer import Pi0Tokenizer

        net.tokenizer = Pi0Tokenizer(spec.tokenizer, config.max_token_len)
    net.conventions = net.conventions.with_overrides(dict(spec.conventions) or None)
    net.convention_overrides = dict(spec.conventions)
    return _ready(net)


def _tag(net: Any) -> str:
    """The family the run priced (report FLOPs) and the conventions in force."""
    label = net.conventions.label(overridden=bool(net.convention_overrides))
    return f"[{'pi05' if net.config.is_pi05 else 'pi0'};{label}]"


def _policy(model: Any, key: str | None, info: Any) -> Any:
    from team_vla.eval.pi0_policy import Pi0Policy

    return Pi0Policy(model, info)


def _preset(model: Any, preset: str, options: Mapping[str, Any]) -> Any:
    return model.team_preset(preset).replace(**dict(options))  # the merge at the middle prefix layer


def _flops(model: Any, lengths: Lengths, views: int) -> float:
    from team_vla.flops.pi0 import pi0_trace_flops

    seq, kv, mlp = lengths
    return pi0_trace_flops(model, list(seq), kv_len_per_layer=list(kv), mlp_len_per_layer=list(mlp), views=views).total


def _prompt_room(model: Any) -> int:
    return int(model.config.max_token_len) - 2  # BOS and the closing "\n" take two of the prompt's slots


def _view_pixels(model: Any, frames: Any) -> list[Any]:
    """openpi's LIBERO images: rotated 180 degrees, resized with padding."""
    from team_vla.models.pi0.protocol import libero_frame

    return [libero_frame(f, int(model.config.vision.image_size)) for f in frames]


def _one_query(model: Any, frames: Any, instruction: str, state: Any, key: str | None) -> Any:
    """One ``predict_action`` (the prefix, then the expert's steps); the raw zero state when
    it is unknown (it enters the expert, and pi0.5's prompt only with ``state_in_prompt``)."""
    import numpy as np

    raw = np.zeros(8) if state is None else state
    return lambda: model.predict_action(list(frames), instruction, raw)


def _entry(name: str, title: str, pi05: bool) -> Family:
    return Family(
        name=name, title=title, models="team_vla.models.pi0", random_models=(f"{name}-tiny", f"{name}-full"),
        views=("agent view", "wrist view"), wire="pi0", load=_loader(pi05), random=_random, model_tag=_tag,
        make_policy=_policy, team_preset=_preset, unnorm_key=lambda model, suite: None, forward_flops=_flops,
        prompt_room=_prompt_room, view_pixels=_view_pixels, one_query=_one_query, dtypes=("bfloat16", "float32"),
        takes=frozenset({"tokenizer", "conventions"}), studies=("layer", "tau", "budget"),
    )


PI0 = register(_entry("pi0", "pi0", pi05=False))
PI05 = register(_entry("pi05", "pi0.5", pi05=True))
