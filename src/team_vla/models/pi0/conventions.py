"""The pre- and post-processing conventions a pi0 / pi0.5 checkpoint was trained with.

Two pipelines exist in the wild and a checkpoint only works with its own:

* **openpi** (``pi0_libero`` / ``pi05_libero``, ``pi0-libero.md`` section 1): PIL
  ``resize_with_pad`` on uint8, three camera slots (the third masked), norm eps 1e-6 in all
  four formulas, the prompt cleaned (``_`` and ``\\n`` to spaces) and encoded as
  ``encode(text) + encode("\\n")``, the accumulated float32 time grid; pi0_libero adds the
  raw state to action dims 0-5 (``extra_delta_transform=True``), pi05_libero does not and
  keeps the state out of its prompt (``discrete_state_input=False``).
* **LeRobot** (``pi0_golden/lerobot/README.md``): ``F.interpolate`` bilinear without
  antialias on the [0, 1] frame, only the configured cameras (plus ``empty_cameras``
  masked ones), eps 1e-8 (MEAN_STD ``(x - mean) / (std + eps)``, un-normalised ``x * std +
  mean``; QUANTILES with eps only where ``q99 == q01``), pi0's prompt ``task + "\\n"``
  uncleaned in one encode call, pi0.5's ``"Task: ..., State: <bins>;\\nAction: "`` (LeRobot
  <= 0.4 writes the state padded to 32 numbers, 0.5+ the 8 real ones), the time grid
  ``1 + k * dt`` computed in float64; relative actions only when ``use_relative_actions``
  (0.5.1+), added back on the raw state of the dims ``relative_exclude_joints`` leaves.

openpi's converter writes no convention into ``config.json``, so an openpi folder gets the
LIBERO defaults and, when nothing marks it as a LIBERO checkpoint, one warning naming them.
Every convention can be overridden (``Pi0.from_pretrained(..., delta_actions=...,
state_in_prompt=...)``, ``team-vla eval --pi0-option key=value``).
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal, Mapping

__all__ = ["Pi0Conventions", "OVERRIDABLE", "parse_option", "relative_mask"]

Pipeline = Literal["openpi", "lerobot"]

#: keys ``--pi0-option`` accepts, with their types
OVERRIDABLE: dict[str, type] = {"delta_actions": bool, "state_in_prompt": bool, "prompt_state_dims": int}

#: LeRobot's LIBERO camera keys -> index of the env frame (``[agent_view, wrist_view]``)
LEROBOT_LIBERO_CAMERAS = {"observation.images.image": 0, "observation.images.image2": 1}


@dataclass(frozen=True)
class Pi0Conventions:
    """How frames, state, prompt and actions are turned into model inputs and back.

    Attributes:
        pipeline: ``openpi`` or ``lerobot`` (resize, camera slots, norm formulas, prompt
            encoding, time grid).
        delta_actions: add the raw state back to the actions (openpi pi0_libero:
            ``extra_delta_transform``; LeRobot: ``use_relative_actions``).
        delta_mask: per action dim (7), whether it gets the state (openpi: dims 0-5;
            LeRobot: every dim not excluded by ``relative_exclude_joints``).
        state_in_prompt: pi0.5's discrete-state prompt ``"Task: ..., State: ...;\\nAction: "``.
        prompt_state_dims: state numbers written into that prompt (8, or 32 for LeRobot <= 0.4,
            which pads the state first; the padding writes bin 128).
        camera_frames: for each camera slot, the index of the env frame it shows (``None`` =
            an ``empty_cameras`` slot, always masked; a frame the caller does not give is masked
            too); openpi: ``(0, 1, 2)``, and LIBERO gives two frames, so the third slot is masked.
        resize_pad: LeRobot's padding value for non-square frames, before ``* 2 - 1``.
        assumed: what could not be read from the folder (one warning names them).
    """

    pipeline: Pipeline = "openpi"
    delta_actions: bool = True
    delta_mask: tuple[bool, ...] = (True,) * 6 + (False,)
    state_in_prompt: bool = False
    prompt_state_dims: int = 8
    camera_frames: tuple[int | None, ...] = (0, 1, 2)
    resize_pad: float = 0.0  # LeRobot: value padding a non-square [0, 1] frame (0.4.x: -1.0, 0.5+: 0.0)
    assumed: tuple[str, ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        if self.pipeline not in ("openpi", "lerobot"):
            raise ValueError(f"pipeline must be 'openpi' or 'lerobot', got {self.pipeline!r}")
        for name in ("delta_actions", "state_in_prompt"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        if len(self.delta_mask) != 7 or not all(isinstance(m, bool) for m in self.delta_mask):
            raise ValueError(f"delta_mask must be 7 booleans (one per LIBERO action dim), got {self.delta_mask!r}")
        if self.prompt_state_dims not in (8, 32):
            raise ValueError(f"prompt_state_dims must be 8 or 32, got {self.prompt_state_dims!r}")

    # ------------------------------------------------------------------ defaults
    @classmethod
    def openpi_libero(cls, pi05: bool, num_views: int = 3) -> "Pi0Conventions":
        """openpi's ``pi0_libero`` (delta actions) or ``pi05_libero`` (plain deltas, no state prompt)."""
        return cls(pipeline="openpi", delta_actions=not pi05, state_in_prompt=False,
                   camera_frames=tuple(range(num_views)))

    @property
    def norm_eps(self) -> float:
        return 1e-8 if self.pipeline == "lerobot" else 1e-6

    @property
    def num_views(self) -> int:
        return len(self.camera_frames)

    def with_overrides(self, overrides: Mapping[str, Any] | None) -> "Pi0Conventions":
        """These conventions with ``overrides`` (keys of :data:`OVERRIDABLE`) applied; an
        overridden value is no longer an assumption."""
        if not overrides:
            return self
        unknown = sorted(set(overrides) - set(OVERRIDABLE))
        if unknown:
            raise ValueError(f"unknown pi0 option(s) {unknown}; allowed: {sorted(OVERRIDABLE)}")
        changes = dict(overrides)
        for key, value in changes.items():
            want = OVERRIDABLE[key]
            if isinstance(value, bool) != (want is bool) or not isinstance(value, want):
                raise ValueError(f"pi0 option {key} must be {want.__name__}, got {value!r}")
        assumed = tuple(a for a in self.assumed if not any(a.startswith(k) for k in changes))
        return replace(self, **changes, assumed=assumed)

    def label(self, overridden: bool = False) -> str:
        """A run-key tag: ``openpi-libero`` for openpi's LIBERO defaults, else every convention
        that changes actions, e.g. ``lerobot;delta_actions=True;state_in_prompt=False;prompt_state_dims=8``."""
        if self.pipeline == "openpi" and not overridden:
            return "openpi-libero"
        return (f"{self.pipeline};delta_actions={self.delta_actions};state_in_prompt={self.state_in_prompt};"
                f"prompt_state_dims={self.prompt_state_dims}")

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["delta_mask"] = list(self.delta_mask)
        d["camera_frames"] = list(self.camera_frames)
        d["assumed"] = list(self.assumed)
        return d

    def warn_assumptions(self, where: str) -> None:
        """One warning naming every convention that was assumed rather than read."""
        if self.assumed:
            warnings.warn(
                f"{where}: cannot tell from the folder which conventions it was trained with; assuming "
                + "; ".join(self.assumed)
                + " (override with Pi0.from_pretrained(..., key=value) or team-vla eval --pi0-option key=value)",
                UserWarning,
                stacklevel=3,
            )


def parse_option(text: str) -> tuple[str, Any]:
    """``key=value`` of ``--pi0-option`` -> (key, typed value); a clear error otherwise."""
    if not isinstance(text, str) or "=" not in text:
        raise ValueError(f"--pi0-option must be key=value (keys: {', '.join(sorted(OVERRIDABLE))}), got {text!r}")
    key, _, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if key not in OVERRIDABLE:
        raise ValueError(f"--pi0-option {key!r} is not known; allowed: {', '.join(sorted(OVERRIDABLE))}")
    if OVERRIDABLE[key] is bool:
        low = raw.lower()
        if low not in ("true", "false", "1", "0"):
            raise ValueError(f"--pi0-option {key} must be true or false, got {raw!r}")
        return key, low in ("true", "1")
    try:
        value = int(raw)
    except ValueError:
        raise ValueError(f"--pi0-option {key} must be an integer (8 or 32), got {raw!r}") from None
    if value not in (8, 32):
        raise ValueError(f"--pi0-option {key} must be 8 or 32, got {value}")
    return key, value


def relative_mask(config_json: Mapping[str, Any], action_dims: int = 7) -> tuple[bool, ...]:
    """LeRobot's relative-action mask: every dim whose ``action_feature_names`` entry contains
    none of ``relative_exclude_joints`` (default ``["gripper"]``) as a substring; without
    names, every dim."""
    names = config_json.get("action_feature_names")
    exclude = config_json.get("relative_exclude_joints", ["gripper"]) or []
    if names is None:
        return (True,) * action_dims
    if not isinstance(names, list) or len(names) != action_dims:
        raise ValueError(f"config.json action_feature_names must list {action_dims} names, got {names!r}")
    return tuple(not any(str(ex) in str(n) for ex in exclude) for n in names)


def from_lerobot_config(config_json: Mapping[str, Any], pi05: bool, where: str) -> Pi0Conventions:
    """Conventions a LeRobot ``config.json`` states (its processor's behaviour where it does not)."""
    if config_json.get("use_proprioceptive_memory"):
        raise ValueError(f"{where}: use_proprioceptive_memory=True (state history in the model) is not supported")
    cameras = [k for k, v in (config_json.get("input_features") or {}).items()
               if isinstance(v, Mapping) and v.get("type") == "VISUAL"]
    if not cameras:
        cameras = list(LEROBOT_LIBERO_CAMERAS)
    unknown = [c for c in cameras if c not in LEROBOT_LIBERO_CAMERAS]
    if unknown:
        raise ValueError(
            f"{where}: camera feature(s) {unknown} are not LeRobot's LIBERO keys {sorted(LEROBOT_LIBERO_CAMERAS)} "
            "(observation.images.image = agent view, image2 = wrist view)"
        )
    empty = config_json.get("empty_cameras", 0) or 0
    if isinstance(empty, bool) or not isinstance(empty, int) or empty < 0:
        raise ValueError(f"{where}: empty_cameras must be an integer >= 0, got {empty!r}")
    frames: tuple[int | None, ...] = tuple(LEROBOT_LIBERO_CAMERAS[c] for c in cameras) + (None,) * empty
    relative = config_json.get("use_relative_actions", False)
    if not isinstance(relative, bool):
        raise ValueError(f"{where}: use_relative_actions must be true or false, got {relative!r}")
    assumed: tuple[str, ...] = ()
    # use_relative_actions arrived in 0.5.1, and from 0.5.0 the pi0.5 prompt holds the 8 real
    # state numbers instead of the state padded to 32 (0.4.x).
    new_format = "use_relative_actions" in config_json
    if pi05 and not new_format:
        assumed = ("prompt_state_dims=32 (LeRobot <= 0.4 pads the state to 32 before writing it into the "
                   "prompt; a LeRobot 0.5.0 folder writes 8)",)
    return Pi0Conventions(
        pipeline="lerobot",
        delta_actions=relative,
        delta_mask=relative_mask(config_json),  # applies once delta_actions is on (or overridden)
        state_in_prompt=pi05,
        prompt_state_dims=8 if (new_format or not pi05) else 32,
        camera_frames=frames,
        assumed=assumed,
    )
