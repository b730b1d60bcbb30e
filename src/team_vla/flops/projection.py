"""What a run's kept tokens would cost on the real 7B OpenVLA-OFT: FLOPs % of the full model.

A tiny random-weight run (the quickstart, the ablation tables) measures how many visual
tokens a method keeps on its own queries; its latency says nothing about the 7B model
(the towers dominate a tiny model). This module prices those kept counts at the real 7B
shape: the method's per-layer token schedule, rebuilt from the two counts a run stores
(visual tokens entering layer 0, and after the method's mid-backbone cut) and the layer
where the cut happens (its options, moved from the run's depth to 32 layers), through
:func:`team_vla.flops.oft.trace_flops` on a meta-device 7B (vision towers included,
TEAM's own matmuls included).

A run at the 7B depth itself (a real checkpoint, or a random model with 32 layers) stores
what each query really ran: the tokens entering every layer and the keys each layer
attended to. Those are priced as they are, for every method (SparseVLM's several pruning
points, ToMe's per-layer merges and VLA-Cache's reused keys included), at the run's real
prompt lengths. A shallower run's schedule cannot be stretched to 32 layers faithfully for
such methods: they get ``None`` there, no number rather than a wrong one.
Prompt length: the word-level synthetic tokenizer's count of the run's instructions
(the real Llama tokenizer gives more; 10 more prompt tokens add 0.8 points at the paper
budget: 42.6 % at 25 prompt tokens, 43.5 % at 35).
"""

from __future__ import annotations

import functools
from typing import Any, Sequence

from team_vla.flops.oft import team_method_flops, trace_flops

#: decoder layers of the 7B backbone the published layer indices refer to
SEVEN_B_DEPTH = 32
_STAGE1_ONLY = ("none", "random", "uniform")


@functools.lru_cache(maxsize=1)
def seven_b_model() -> Any:
    """OpenVLA-OFT at the 7B shape on the meta device (no memory, no weights)."""
    from team_vla.flops.oft import oft_meta_model
    from team_vla.models.openvla_oft import OFTConfig

    return oft_meta_model(OFTConfig.full_size())


@functools.lru_cache(maxsize=256)
def prompt_tokens(instruction: str) -> tuple[int, int]:
    """(prompt tokens after BOS, instruction tokens) of an instruction (synthetic tokenizer)."""
    tok = _processor().tokenize(instruction)
    return len(tok.input_ids) - 1, int(sum(tok.instruction_mask))


@functools.lru_cache(maxsize=1)
def _processor() -> Any:
    from team_vla.models.prismatic.processor import OFTProcessor

    return OFTProcessor.synthetic()


def _to_7b(layer: int, run_depth: int) -> int:
    return layer if run_depth == SEVEN_B_DEPTH else round(layer * SEVEN_B_DEPTH / run_depth)


def visual_schedule(
    method: str, config: dict[str, Any], kept_stage1: float, kept_stage2: float, run_depth: int
) -> list[float] | None:
    """Visual tokens entering each of the 7B's 32 layers, or None if the two counts do not
    determine the method's schedule. ``config`` is the run's stored options (at ``run_depth``)."""
    if run_depth < 1:
        raise ValueError(f"run_depth must be >= 1, got {run_depth}")
    if method in _STAGE1_ONLY:
        return [kept_stage1] * SEVEN_B_DEPTH
    from team_vla.compress.api import registry

    entry = registry().get(method)
    if entry is None or entry.cut_layer is None:  # its stage 2 is no one cut (or no method we know)
        return None
    option, offset = entry.cut_layer
    if method == "team" and config.get("merge_budget") is None:
        return [kept_stage1] * SEVEN_B_DEPTH
    if not isinstance(config.get(option), int):
        return None  # a stored config without the layer: the cut cannot be placed
    cut = min(SEVEN_B_DEPTH - 1, _to_7b(int(config[option]), run_depth) + offset)
    out = [kept_stage1 if i < cut else kept_stage2 for i in range(SEVEN_B_DEPTH)]
    for skipped in config.get("skip_layers") or ():
        out[min(SEVEN_B_DEPTH - 1, _to_7b(int(skipped), run_depth))] = -1  # a skipped layer costs nothing
    return out


def flops_percent_7b(
    method: str,
    config: dict[str, Any],
    kept_stage1: float | None,
    kept_stage2: float | None,
    run_depth: int,
    instructions: Sequence[str],
) -> float | None:
    """FLOPs % of the full 7B model that the kept counts cost (mean over ``instructions``)."""
    if kept_stage1 is None or not instructions:
        return None
    kept_stage2 = kept_stage1 if kept_stage2 is None else kept_stage2
    schedule = visual_schedule(method, config, kept_stage1, kept_stage2, run_depth)
    if schedule is None:
        return None
    model = seven_b_model()
    visual = seven_b_visual_tokens()
    actions = model.config.chunk * model.config.action_dim
    shares = []
    for instruction in instructions:
        prompt, instr = prompt_tokens(instruction)
        non_visual = 1 + 1 + prompt + actions + 1  # BOS, proprio, prompt after BOS, actions, stop
        full = trace_flops(model, [non_visual + visual] * SEVEN_B_DEPTH).total
        lengths = [0 if v < 0 else int(round(non_visual + v)) for v in schedule]
        flops = trace_flops(model, lengths)
        if method == "team":
            flops.method = _team_own_flops(config, kept_stage1, instr)
        shares.append(100.0 * flops.total / full)
    return sum(shares) / len(shares)


def measured_flops_percent_7b(
    method: str,
    config: dict[str, Any],
    kept_stage1: float,
    layer_lengths: dict[str, Any],
    instructions: Sequence[str],
) -> float:
    """FLOPs % of the full 7B model for a run at the 7B depth, from its measured per-layer
    lengths (``{"seq": [...], "kv": [...], "mlp": [...]}``, means over queries, see
    ``mean_layer_lengths_json``; a missing ``kv`` or ``mlp`` means the sequence lengths).

    The full model's length is the run's own non-visual tokens (layer 0's length minus the
    visual tokens kept there) plus every patch of both views.
    """
    model = seven_b_model()
    seq = [int(round(x)) for x in layer_lengths["seq"]]
    kv = [int(round(x)) for x in layer_lengths.get("kv") or seq]
    mlp = [int(round(x)) for x in layer_lengths.get("mlp") or seq]
    if {len(seq), len(kv), len(mlp)} != {SEVEN_B_DEPTH}:
        raise ValueError(
            f"layer_lengths needs {SEVEN_B_DEPTH} layers (the 7B depth), got {len(seq)}, {len(kv)} and {len(mlp)}"
        )
    visual = seven_b_visual_tokens()
    non_visual = float(layer_lengths["seq"][0]) - kept_stage1
    if non_visual < 0:
        raise ValueError(
            f"layer 0 holds {layer_lengths['seq'][0]} tokens, fewer than the {kept_stage1} visual ones kept"
        )
    full = trace_flops(model, [int(round(non_visual + visual))] * SEVEN_B_DEPTH).total
    flops = trace_flops(model, seq, kv_len_per_layer=kv, mlp_len_per_layer=mlp)
    if method == "team" and instructions:
        own = [_team_own_flops(config, kept_stage1, prompt_tokens(i)[1]) for i in instructions]
        flops.method = sum(own) / len(own)
    return 100.0 * flops.total / full


def _team_own_flops(config: dict[str, Any], kept_stage1: float, instruction_tokens: int) -> float:
    """TEAM's own matmuls at the 7B shape (its anchors over all 512 patches, its merge ranking
    against the task text and the action tokens)."""
    cfg = seven_b_model().config
    return team_method_flops(instruction_tokens, seven_b_visual_tokens(), int(round(kept_stage1)),
                             config.get("merge_budget"), instruction_tokens + cfg.chunk * cfg.action_dim,
                             cfg.text.hidden_size)


def seven_b_visual_tokens() -> int:
    """Visual tokens the 7B LIBERO model produces: 2 views x 256 patches."""
    model = seven_b_model()
    return model.config.num_images * model.vision_backbone.patches_per_image


def pi0_family_of(model_id: str) -> str | None:
    """``pi0`` / ``pi05`` for a stored pi0-family run (``[pi0;...]``, ``[pi05;...]`` or a random
    pi0 model), else None (an older checkpoint run tagged only ``[openpi-libero]`` says neither)."""
    if "[pi05;" in model_id or model_id.startswith("random:pi05"):
        return "pi05"
    if "[pi0;" in model_id or model_id.startswith("random:pi0"):
        return "pi0"
    return None


@functools.lru_cache(maxsize=2)
def pi0_full_model(family: str) -> Any:
    """pi0 (``pi0_libero``'s shape) or pi0.5 (``pi05_libero``'s) at full size on the meta device."""
    from team_vla.flops.pi0 import pi0_meta_model
    from team_vla.models.pi0 import Pi0Config

    return pi0_meta_model(Pi0Config.pi05() if family == "pi05" else Pi0Config.pi0())


def pi0_flops_percent(family: str, method: str, config: dict[str, Any], kept_stage1: float | None,
                      layer_lengths: dict[str, Any] | None) -> float | None:
    """FLOPs % of the full pi0 / pi0.5 (3.5 B, LIBERO shape: horizon 50 / 10, 10 steps) that a
    pi0-family run's measured per-layer prefix lengths cost, vs the uncompressed model (masked
    camera slot dropped, which is exact); SigLIP on the valid views, the prefix, the expert's
    steps over the compressed keys and TEAM's own matmuls included. None without measured lengths
    of the real depth (18)."""
    from team_vla.flops.pi0 import pi0_trace_flops

    model = pi0_full_model(family)
    depth = model.config.vlm.depth
    if kept_stage1 is None or not layer_lengths or len(layer_lengths.get("seq") or ()) != depth:
        return None
    visual_in = layer_lengths.get("visual_in")
    patches = model.config.vision.num_patches
    per_view = None if visual_in is None else float(visual_in) / patches
    if per_view is None or per_view <= 0 or abs(per_view - round(per_view)) > 1e-6:
        return None  # no record of the views SigLIP ran on
    views = int(round(per_view))
    seq = [int(round(x)) for x in layer_lengths["seq"]]
    kv = [int(round(x)) for x in layer_lengths.get("kv") or layer_lengths["seq"]]
    mlp = [int(round(x)) for x in layer_lengths["mlp"]] if layer_lengths.get("mlp") else None  # None: last K/V only
    non_visual = float(layer_lengths["seq"][0]) - kept_stage1
    if non_visual < 0:
        raise ValueError(f"layer 0 holds {layer_lengths['seq'][0]} tokens, fewer than the {kept_stage1} visual ones kept")
    full_len = int(round(non_visual + float(visual_in)))
    full = pi0_trace_flops(model, [full_len] * depth, views=views)
    flops = pi0_trace_flops(model, seq, kv_len_per_layer=kv, mlp_len_per_layer=mlp, views=views)
    if method == "team":
        text = max(0, int(round(non_visual)) - 2)  # the prompt without BOS and the closing "\n"
        flops.method = team_method_flops(text, int(round(float(visual_in))), int(round(kept_stage1)),
                                         config.get("merge_budget"), text, model.config.vlm.width)
    return 100.0 * flops.total / full.total


def run_depth_of(model_id: str) -> int | None:
    """Backbone depth of a stored run's OpenVLA-OFT model, or None if it is not one.

    ``random:tiny:seed=S`` is the tiny preset (2 layers) unless it carries ``:layers=N``;
    a checkpoint folder is the 7B (32); pi0 runs (``[openpi-libero]``, ``[pi0;...]``,
    ``[pi05;...]``) and original-OpenVLA runs (``[openvla]``, priced by
    ``flops.openvla``) are another model.
    """
    if "[openvla]" in model_id:
        return None
    if "[openpi-libero]" in model_id or pi0_family_of(model_id) is not None:
        return None
    if model_id.startswith("random:"):
        for part in model_id.split("[")[0].split(":"):
            if part.startswith("layers="):
                return int(part.split("=", 1)[1])
        from team_vla.models.openvla_oft import OFTConfig

        return OFTConfig.tiny().text.num_hidden_layers
    return SEVEN_B_DEPTH


def uses_measured_lengths(model_id: str, layer_lengths: dict[str, Any] | None) -> bool:
    """True if a run's FLOPs are priced from its measured per-layer lengths (a run at the 7B depth
    that stored them), False if from the schedule rebuilt from its two kept counts."""
    return (run_depth_of(model_id) == SEVEN_B_DEPTH and bool(layer_lengths)
            and len((layer_lengths or {}).get("seq") or ()) == SEVEN_B_DEPTH)


def run_flops_percent(method: str, config: dict[str, Any], model_id: str, kept_stage1: float | None,
                      kept_stage2: float | None, instructions: Sequence[str],
                      layer_lengths: dict[str, Any] | None = None) -> float | None:
    """FLOPs % at the 7B shape of a stored run (``team-vla report``); None where it does not apply.

    ``layer_lengths``: the run's measured per-layer lengths; used as they are when the run
    had the 7B depth, else the schedule is rebuilt from the two kept counts. A run whose
    model produced another number of visual tokens than the 7B's 512 (another camera
    layout) gets None: the 2-view 7B would price it wrongly.
    """
    family = pi0_family_of(model_id)
    if family is not None:
        return pi0_flops_percent(family, method, config, kept_stage1, layer_lengths)
    if "[openvla]" in model_id:  # the original OpenVLA: prefill + 6 decode steps at its own 7B shape
        if kept_stage1 is None or not (layer_lengths or {}).get("seq"):
            return None
        from team_vla.flops.openvla import openvla_flops_percent_7b

        return openvla_flops_percent_7b(dict(layer_lengths or {}), kept_stage1)
    depth = run_depth_of(model_id)
    if depth is None:
        return None
    visual_in = (layer_lengths or {}).get("visual_in")
    if visual_in is not None and abs(float(visual_in) - seven_b_visual_tokens()) > 1e-6:
        return None  # another image layout (e.g. one camera): the 2-view 7B does not price it
    if kept_stage1 is not None and uses_measured_lengths(model_id, layer_lengths):
        assert layer_lengths is not None
        return measured_flops_percent_7b(method, config, kept_stage1, layer_lengths, instructions)
    return flops_percent_7b(method, config, kept_stage1, kept_stage2, depth, instructions)


def tower_summary(model_id: str) -> dict[str, Any] | None:
    """What a stored run's tower method (its model id's ``[towers=...]`` tag, docs/towers.md)
    does at the real shape (7B OpenVLA-OFT, or pi0 / pi0.5): per tower, the tokens each
    block's attention and MLP run on for one image, and the towers' FLOPs of one query
    stock and merged (2 views). None for a run without a tower method."""
    from team_vla.compress.towers import make_tower_method, towers_of

    spec = towers_of(model_id)
    if spec is None:
        return None
    family = pi0_family_of(model_id)
    model = pi0_full_model(family) if family is not None else seven_b_model()
    host = model.tower_module()
    if family is not None:
        from team_vla.flops.stages import siglip_tower_flops

        def vision() -> float:
            return 2 * siglip_tower_flops(model.config.vision, host.tower_method)
    else:
        from team_vla.flops.oft import oft_analytic_flops

        def vision() -> float:
            return oft_analytic_flops(model, [1] * model.config.text.num_hidden_layers).vision
    previous = host.tower_method
    try:
        host.tower_method = None
        stock = vision()
        host.tower_method = make_tower_method(spec)
        merged = vision()
        lengths = host.tower_lengths()
    finally:
        host.tower_method = previous
    return {"method": spec[0], "options": {k: list(v) if isinstance(v, tuple) else v for k, v in spec[1].items()},
            "lengths": {name: {"attn": [a for a, _ in blocks], "mlp": [m for _, m in blocks]}
                        for name, blocks in lengths.items()},
            "vision_flops_stock": stock, "vision_flops_merged": merged}
