"""Strict, read-only loading of pi0 / pi0.5 folders: openpi PyTorch, LeRobot, and our own.

Formats (``pi0-libero.md`` section 3):

* **openpi** (``convert_jax_model_to_pytorch.py``): ``model.safetensors`` with the golden's
  state_dict names, the tied embedding stored once as ``paligemma.lm_head.weight``;
  ``config.json`` with ``action_dim, action_horizon, paligemma_variant,
  action_expert_variant, precision``; norm stats at ``assets/<asset_id>/norm_stats.json``
  (the converter forgets to copy them, openpi #638: copy ``<ckpt>/assets`` by hand).
  pi0 vs pi0.5 is read from the tensors (``time_mlp_in`` = pi0.5), never from the path.
* **LeRobot**: the same tensors under ``model.``; ``config.json`` with ``type`` (pi0 / pi05),
  ``chunk_size``, ``tokenizer_max_length``, ``normalization_mapping``; statistics in
  ``policy_preprocessor_step_*_normalizer_processor.safetensors`` (``observation.state.mean``,
  ``action.std``, ...).
* **ours** (:meth:`Pi0.save_pretrained`): openpi's layout with ``config.json`` =
  ``Pi0Config.to_dict()`` (key ``team_vla_pi0``).

Every tensor the model needs must be present exactly once with its shape; any other tensor
is an error naming the file. The only exceptions are LeRobot's own key fixes
(``_fix_pytorch_state_dict_keys``, LeRobot 0.4.4 ``modeling_pi0.py`` / ``modeling_pi05.py``),
applied as LeRobot applies them, to names without the ``model.`` prefix (openpi-converted
files; a LeRobot-saved folder's names pass unchanged), each listed in :data:`KEY_FIXES` and
recorded in ``Pi0.checkpoint_fixes``. LeRobot >= 0.5 stores ``lm_head`` untied from the
embedding (unused at inference): it is skipped. Nothing in the folder is ever written.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from team_vla.models.pi0.config import Pi0Config
from team_vla.models.pi0.conventions import LEROBOT_LIBERO_CAMERAS, Pi0Conventions, from_lerobot_config
from team_vla.models.pi0.precision import keeps_float32
from team_vla.models.pi0.protocol import NormStats

__all__ = ["CheckpointFolder", "KEY_FIXES", "conventions_from_folder", "inspect_folder", "key_fixes", "load_state",
           "read_norm_stats", "save_folder"]

_EXPERT_NORM_WEIGHT = re.compile(
    r"^paligemma_with_expert\.gemma_expert\.model\.(layers\.\d+\.(input_layernorm|post_attention_layernorm)|norm)\.weight$"
)
#: LeRobot's key fixes (``_fix_pytorch_state_dict_keys``) on names without ``model.``:
#: (model family, what, how). Renamed names must then match the model exactly.
KEY_FIXES = (
    ("pi0", "time_mlp_* -> action_time_mlp_*", "renamed"),
    ("pi05", "action_time_mlp_* -> time_mlp_*", "renamed"),
    ("pi05", "state_proj.* (pi0.5 has no state token)", "dropped"),
    ("pi05", "expert input_layernorm / post_attention_layernorm / norm .weight (adaRMS norms have none)", "dropped"),
)

_PG = "paligemma_with_expert.paligemma."
_EMBED = _PG + "model.language_model.embed_tokens.weight"
_LM_HEAD = _PG + "lm_head.weight"


@dataclass
class CheckpointFolder:
    folder: Path
    kind: str  # "openpi" | "lerobot" | "team_vla"
    weights: Path
    config_json: dict[str, Any]
    prefix: str  # "" or "model."
    tensor_names: list[str]


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path} is not valid JSON: {e}") from e


def _tensor_names(path: Path) -> list[str]:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return list(f.keys())
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"{path} is not a readable safetensors file: {e}") from e


def inspect_folder(path: str | Path) -> CheckpointFolder:
    folder = Path(path)
    if not folder.is_dir():
        raise FileNotFoundError(f"checkpoint folder {folder} does not exist")
    weights = folder / "model.safetensors"
    if not weights.is_file():
        found = sorted(p.name for p in folder.iterdir())[:12]
        raise FileNotFoundError(
            f"{folder} has no model.safetensors (an openpi PyTorch or LeRobot pi0 folder has one; a JAX "
            f"orbax 'params/' folder must be converted first); found: {found}"
        )
    cfg_path = folder / "config.json"
    config_json = _read_json(cfg_path) if cfg_path.is_file() else {}
    if not isinstance(config_json, dict):
        raise ValueError(f"{cfg_path} must hold a JSON object")
    names = _tensor_names(weights)
    prefix = "model." if names and all(n.startswith("model.") for n in names) else ""
    if "team_vla_pi0" in config_json:
        kind = "team_vla"
    elif prefix or config_json.get("type") in ("pi0", "pi05"):
        kind = "lerobot"
    else:
        kind = "openpi"
    return CheckpointFolder(folder, kind, weights, config_json, prefix, names)


def is_pi05_folder(ck: CheckpointFolder) -> bool:
    """pi0.5 iff the expert's norms are adaRMS (``...input_layernorm.dense.weight``); a LeRobot
    ``type`` must agree. (``time_mlp_*`` names alone do not decide: LeRobot renames them.)"""
    names = {n[len(ck.prefix) :] for n in ck.tensor_names}
    pi05 = "paligemma_with_expert.gemma_expert.model.layers.0.input_layernorm.dense.weight" in names
    typ = ck.config_json.get("type") if ck.kind == "lerobot" else None
    if typ is not None and (typ == "pi05") != pi05:
        raise ValueError(f"{ck.folder}/config.json says type={typ!r} but the tensors are {'pi0.5' if pi05 else 'pi0'}")
    return pi05


def conventions_from_folder(ck: CheckpointFolder, config: Pi0Config) -> Pi0Conventions:
    """The conventions the folder states; openpi's LIBERO defaults where it states none."""
    pi05 = config.is_pi05
    if ck.kind == "lerobot":
        conv = from_lerobot_config(ck.config_json, pi05, str(ck.folder))
        res = ck.config_json.get("image_resolution")
        if res is not None and list(res) != [config.vision.image_size] * 2:
            raise ValueError(f"{ck.folder}/config.json: image_resolution {res} but the model takes "
                             f"{config.vision.image_size} x {config.vision.image_size}")
        if "use_relative_actions" not in ck.config_json and "pretrained_revision" not in ck.config_json:
            from dataclasses import replace

            conv = replace(conv, resize_pad=-1.0)  # LeRobot <= 0.4 pads the [0, 1] frame with -1
    elif ck.kind == "team_vla" and "conventions" in ck.config_json:
        d = dict(ck.config_json["conventions"])
        d["delta_mask"] = tuple(d.get("delta_mask", ()))
        d["camera_frames"] = tuple(d.get("camera_frames", ()))
        d["assumed"] = ()
        conv = Pi0Conventions(**d)
    else:
        conv = Pi0Conventions.openpi_libero(pi05)
        libero = (ck.folder / "assets" / "physical-intelligence" / "libero").is_dir()
        if ck.kind == "openpi" and not libero:
            from dataclasses import replace

            conv = replace(conv, assumed=(
                f"delta_actions={conv.delta_actions} and state_in_prompt=False (openpi's "
                f"{'pi05_libero' if pi05 else 'pi0_libero'}; the folder has no assets/physical-intelligence/libero)",))
    if conv.num_views != config.num_views:
        raise ValueError(f"{ck.folder}: its cameras fill {conv.num_views} slot(s) {list(conv.camera_frames)} but the "
                         f"config has num_views={config.num_views}")
    return conv


def key_fixes(names: list[str], pi05: bool) -> tuple[dict[str, str | None], list[str]]:
    """LeRobot's key fixes on un-prefixed names: ``{stored name: model name or None (dropped)}``
    for the names a fix touches, and one line per fix applied (with its count)."""
    out: dict[str, str | None] = {}
    counts: dict[str, int] = {}
    for n in names:
        new: str | None = n
        if not pi05 and n.startswith("time_mlp_"):
            new, what = "action_" + n, KEY_FIXES[0][1]
        elif pi05 and n.startswith("action_time_mlp_"):
            new, what = n[len("action_") :], KEY_FIXES[1][1]
        elif pi05 and n.startswith("state_proj."):
            new, what = None, KEY_FIXES[2][1]
        elif pi05 and _EXPERT_NORM_WEIGHT.match(n):
            new, what = None, KEY_FIXES[3][1]
        else:
            continue
        out[n] = new
        counts[what] = counts.get(what, 0) + 1
    return out, [f"LeRobot key fix: {what} ({k} tensor(s))" for what, k in counts.items()]


def config_from_folder(ck: CheckpointFolder) -> Pi0Config:
    """The model config a folder describes (tensor names decide pi0 vs pi0.5)."""
    c = ck.config_json
    if ck.kind == "team_vla":
        return Pi0Config.from_dict({k: v for k, v in c.items() if k != "conventions"})
    pi05 = is_pi05_folder(ck)
    if ck.kind == "lerobot":
        base = Pi0Config.pi05() if pi05 else Pi0Config.pi0()
        changes: dict[str, Any] = {"num_views": from_lerobot_config(c, pi05, str(ck.folder)).num_views}
        if "chunk_size" in c:
            changes["action_horizon"] = int(c["chunk_size"])
        if "tokenizer_max_length" in c:
            changes["max_token_len"] = int(c["tokenizer_max_length"])
        return base.with_(**changes)
    for key in ("paligemma_variant", "action_expert_variant"):
        if key in c and c[key] not in ("gemma_2b", "gemma_300m"):
            raise ValueError(
                f"{ck.folder}/config.json: {key}={c[key]!r} is not a released size; pass config=Pi0Config(...)"
            )
    base = Pi0Config.pi05() if pi05 else Pi0Config.pi0()
    changes = {}
    if "action_horizon" in c:
        changes["action_horizon"] = int(c["action_horizon"])
    if "action_dim" in c:
        changes["action_dim"] = int(c["action_dim"])
    return base.with_(**changes)


def expected_shapes(model: nn.Module) -> dict[str, tuple[int, ...]]:
    """Names a checkpoint must hold (the tied ``lm_head`` alias excluded) and their shapes."""
    return {n: tuple(t.shape) for n, t in model.state_dict().items() if n != _LM_HEAD}


def load_state(model: nn.Module, ck: CheckpointFolder, dtype: torch.dtype, device: torch.device) -> list[str]:
    """Assign every tensor (cast per openpi's precision policy) into a meta-built model; returns
    the LeRobot key fixes that were applied."""
    from safetensors import safe_open

    want = expected_shapes(model)
    stored_names = [n[len(ck.prefix) :] for n in ck.tensor_names]
    fixes: list[str] = []
    source = {n: n for n in stored_names}  # model name -> stored name (without the prefix)
    if not ck.prefix and ck.kind != "team_vla":
        renames, fixes = key_fixes(stored_names, model.config.is_pi05)  # type: ignore[attr-defined]
        for old, new in renames.items():
            del source[old]
            if new is not None:
                if new in source:
                    raise ValueError(f"{ck.weights}: both {old} and {new} are stored (LeRobot's key fix maps one onto the other)")
                source[new] = old
    have = set(source)
    # The tied embedding may be stored as lm_head (openpi, save_model), embed_tokens, or both.
    alias = None
    check_tie = False
    if _EMBED not in have and _LM_HEAD in have:
        alias = _LM_HEAD
    elif _EMBED in have and _LM_HEAD in have:
        have.discard(_LM_HEAD)
        check_tie = ck.kind != "lerobot"
        if not check_tie:
            fixes.append("LeRobot >= 0.5 untied lm_head.weight (unused at inference): skipped, embed_tokens kept")
    missing = sorted(set(want) - have - ({_EMBED} if alias else set()))
    unknown = sorted(have - set(want) - ({_LM_HEAD} if alias else set()))
    problems = []
    if missing:
        problems.append(f"missing {len(missing)} tensor(s): {missing[:6]}{' ...' if len(missing) > 6 else ''}")
    if unknown:
        problems.append(f"unexpected {len(unknown)} tensor(s): {unknown[:6]}{' ...' if len(unknown) > 6 else ''}")
    if problems:
        raise ValueError(f"{ck.weights} does not match a {type(model).__name__} of this config: " + "; ".join(problems))
    with safe_open(str(ck.weights), framework="pt") as f:
        for name, shape in want.items():
            stored = source[alias] if (name == _EMBED and alias) else source[name]
            t = f.get_tensor(ck.prefix + stored)
            if tuple(t.shape) != shape:
                raise ValueError(f"{ck.weights}: {stored} has shape {tuple(t.shape)}, the model needs {shape}")
            if not t.is_floating_point():
                raise ValueError(f"{ck.weights}: {stored} has dtype {t.dtype}, expected a floating-point tensor")
            target = torch.float32 if keeps_float32(name) else dtype
            owner, _, leaf = name.rpartition(".")
            setattr(model.get_submodule(owner), leaf, nn.Parameter(t.to(device=device, dtype=target), requires_grad=False))
        if check_tie:
            head = f.get_tensor(ck.prefix + source[_LM_HEAD])
            embed = model.get_parameter(_EMBED)
            if not torch.equal(head.to(embed.dtype), embed.data.to(head.device)):
                raise ValueError(f"{ck.weights}: lm_head.weight and embed_tokens.weight differ, but PaliGemma ties them")
    return fixes


def read_norm_stats(ck: CheckpointFolder, config: Pi0Config, asset_id: str | None = None) -> NormStats | None:
    """The folder's statistics (None if it has none: ``predict_action`` then says so)."""
    mode = "quantile" if config.is_pi05 else "zscore"
    if ck.kind == "lerobot":
        return _lerobot_stats(ck, mode)
    assets = ck.folder / "assets"
    found = sorted(assets.rglob("norm_stats.json")) if assets.is_dir() else []
    if asset_id is not None:
        path = assets / asset_id / "norm_stats.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found; available: {[str(p.parent.relative_to(assets)) for p in found]}")
        found = [path]
    if not found:
        return None
    if len(found) > 1:
        raise ValueError(
            f"{ck.folder} has several norm stats {[str(p.parent.relative_to(assets)) for p in found]}; pass asset_id="
        )
    return NormStats.from_openpi(_read_json(found[0]), mode, source=str(found[0]))


def _lerobot_stats(ck: CheckpointFolder, default_mode: str) -> NormStats | None:
    from safetensors.torch import load_file

    eps = 1e-8  # LeRobot's default; the processor JSON says which
    files = sorted(ck.folder.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    pre = ck.folder / "policy_preprocessor.json"
    if pre.is_file():
        steps = (_read_json(pre) or {}).get("steps", [])
        norm = [st for st in steps if isinstance(st, dict) and st.get("registry_name") == "normalizer_processor"]
        if norm:
            eps = float(norm[0].get("config", {}).get("eps", eps))
            if norm[0].get("state_file"):
                files = [ck.folder / norm[0]["state_file"]]
                if not files[0].is_file():
                    raise FileNotFoundError(f"{pre} names {files[0].name}, which is not in the folder")
    if not files:
        return None
    if len(files) > 1:
        raise ValueError(f"{ck.folder} has several normalizer files: {[p.name for p in files]}")
    try:
        t = load_file(str(files[0]))
    except Exception as e:
        raise ValueError(f"{files[0]} is not a readable safetensors file: {e}") from e
    mapping = ck.config_json.get("normalization_mapping", {}) or {}
    modes = {"MEAN_STD": "zscore", "QUANTILES": "quantile"}
    state_mode = modes.get(str(mapping.get("STATE", "")), default_mode)
    action_mode = modes.get(str(mapping.get("ACTION", "")), default_mode)
    if state_mode != action_mode:
        raise ValueError(f"{ck.folder}: STATE and ACTION normalisations differ ({mapping}); not supported")

    def group(prefix: str) -> dict[str, Any]:
        return {k[len(prefix) :]: t[k].double().numpy() for k in t if k.startswith(prefix)}

    data = {"state": group("observation.state."), "actions": group("action.")}
    stats = NormStats.from_openpi(data, state_mode, source=str(files[0]))  # type: ignore[arg-type]
    return NormStats(stats.state, stats.actions, stats.mode, eps=eps, formula="lerobot")


def save_folder(
    model: nn.Module, folder: str | Path, kind: str = "team_vla", norm_stats: dict[str, Any] | None = None,
    tokenizer: str | Path | None = None,
) -> Path:
    """Write a folder in ``kind`` format (``team_vla``, ``openpi``, ``lerobot``); for tests and exports."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cfg: Pi0Config = model.config  # type: ignore[assignment]
    sd = {n: t.detach().contiguous() for n, t in model.state_dict().items() if n != _EMBED}  # tied: stored as lm_head
    prefix = "model." if kind == "lerobot" else ""
    save_file({prefix + n: t for n, t in sd.items()}, str(folder / "model.safetensors"))
    if kind == "team_vla":
        config_json: dict[str, Any] = cfg.to_dict()
        conv = getattr(model, "conventions", None)
        if conv is not None:
            config_json["conventions"] = {k: v for k, v in conv.as_dict().items() if k != "assumed"}
    elif kind == "openpi":
        config_json = {"action_dim": cfg.action_dim, "action_horizon": cfg.action_horizon,
                       "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "precision": "float32"}
    elif kind == "lerobot":
        cams = {k: {"type": "VISUAL", "shape": [3, 256, 256]} for k in list(LEROBOT_LIBERO_CAMERAS)[: cfg.num_views]}
        config_json = {"type": "pi05" if cfg.is_pi05 else "pi0", "chunk_size": cfg.action_horizon,
                       "input_features": {**cams, "observation.state": {"type": "STATE", "shape": [8]}},
                       "empty_cameras": max(0, cfg.num_views - len(cams)),
                       "n_action_steps": cfg.action_horizon, "tokenizer_max_length": cfg.max_token_len,
                       "normalization_mapping": {"STATE": "QUANTILES" if cfg.is_pi05 else "MEAN_STD",
                                                 "ACTION": "QUANTILES" if cfg.is_pi05 else "MEAN_STD"}}
    else:
        raise ValueError(f"kind must be 'team_vla', 'openpi' or 'lerobot', got {kind!r}")
    (folder / "config.json").write_text(json.dumps(config_json, indent=1))
    if norm_stats is not None:
        if kind == "lerobot":
            tensors = {}
            for what, key in (("state", "observation.state"), ("actions", "action")):
                for stat, values in norm_stats["norm_stats"][what].items():
                    tensors[f"{key}.{stat}"] = torch.tensor(values, dtype=torch.float32)
            save_file(tensors, str(folder / "policy_preprocessor_step_3_normalizer_processor.safetensors"))
        else:
            path = folder / "assets" / "physical-intelligence" / "libero" / "norm_stats.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(norm_stats))
    if tokenizer is not None:
        (folder / "tokenizer.model").write_bytes(Path(tokenizer).read_bytes())
    return folder
