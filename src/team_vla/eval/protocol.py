"""The OpenVLA-OFT LIBERO protocol as data and pure functions (no simulator needed).

Everything a rollout does to observations and actions lives here, so it can be tested
without LIBERO: the suites' step caps, the no-op warm-up, the robot state the policy gets
(eef position + axis-angle + gripper fingers), and the gripper transform applied to every
action before it reaches the env.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

#: camera frames the policy sees, in this order (agent view, then wrist)
AGENT_VIEW_KEY = "agentview_image"
WRIST_VIEW_KEY = "robot0_eye_in_hand_image"
EEF_POS_KEY = "robot0_eef_pos"
EEF_QUAT_KEY = "robot0_eef_quat"
GRIPPER_QPOS_KEY = "robot0_gripper_qpos"

#: env camera resolution of the official evaluation
RESOLUTION = 256
#: no-op steps at the start of each episode (objects settle); not counted in max_steps
NUM_NOOP_STEPS = 10
#: the no-op action: arm still, gripper open (-1 is "open" in the env's convention)
NOOP_ACTION: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
ACTION_DIM = 7
PROPRIO_DIM = 8
#: initial states shipped per task; trials index them
NUM_INIT_STATES = 50
DEFAULT_SEED = 7


@dataclass(frozen=True)
class SuiteSpec:
    """One LIBERO suite as the official evaluation runs it."""

    name: str
    num_tasks: int
    max_steps: int  # policy steps after the no-ops (the longest demo of the suite, rounded up)

    @property
    def unnorm_key(self) -> str:
        """Key of the dataset statistics the fine-tuned checkpoint was trained with."""
        return f"{self.name}_no_noops"


SUITES: dict[str, SuiteSpec] = {
    "libero_spatial": SuiteSpec("libero_spatial", 10, 220),
    "libero_object": SuiteSpec("libero_object", 10, 280),
    "libero_goal": SuiteSpec("libero_goal", 10, 300),
    "libero_10": SuiteSpec("libero_10", 10, 520),
}


def get_suite(name: str) -> SuiteSpec:
    """The suite called ``name``; ``ValueError`` naming the known suites otherwise."""
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; expected one of {', '.join(SUITES)}")
    return SUITES[name]


def episode_seed(base_seed: int, suite: str, task_id: int, trial: int) -> int:
    """A 31-bit seed for one episode, derived from the run's base seed.

    Each episode gets its own seed, so an episode replays identically whatever ran before it
    (resumed runs, shards, a subset of tasks), and different base seeds give unrelated
    episodes (a plain ``base + trial`` would make seed 8 replay seed 7 shifted by one).
    """
    text = f"team-vla/libero/{int(base_seed)}/{suite}/{int(task_id)}/{int(trial)}"
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little") & 0x7FFFFFFF


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) of a unit quaternion in (x, y, z, w) order, as robosuite defines it.

    ``w`` is clipped to [-1, 1] first (numerical drift); a rotation of (near) zero angle has
    no axis and maps to the zero vector.
    """
    q = np.asarray(quat, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"quat must have shape (4,) (x, y, z, w), got {q.shape}")
    x, y, z, w = q
    w = float(np.clip(w, -1.0, 1.0))
    den = math.sqrt(1.0 - w * w)
    if math.isclose(den, 0.0):  # exactly zero angle: any axis; robosuite returns zeros
        return np.zeros(3, dtype=np.float64)
    return np.array([x, y, z], dtype=np.float64) * 2.0 * math.acos(w) / den  # robosuite's op order


def proprio_from_obs(obs: Mapping[str, Any]) -> np.ndarray:
    """The raw (8,) robot state: eef position (3), eef axis-angle (3), gripper qpos (2)."""
    for key in (EEF_POS_KEY, EEF_QUAT_KEY, GRIPPER_QPOS_KEY):
        if key not in obs:
            raise ValueError(f"observation lacks {key!r}; keys present: {sorted(obs)}")
    pos = np.asarray(obs[EEF_POS_KEY], dtype=np.float64).reshape(-1)
    grip = np.asarray(obs[GRIPPER_QPOS_KEY], dtype=np.float64).reshape(-1)
    if pos.shape != (3,) or grip.shape != (2,):
        raise ValueError(
            f"expected {EEF_POS_KEY} of 3 values and {GRIPPER_QPOS_KEY} of 2, got {pos.shape} and {grip.shape}"
        )
    return np.concatenate([pos, quat2axisangle(obs[EEF_QUAT_KEY]), grip])


def _frame(obs: Mapping[str, Any], key: str) -> np.ndarray:
    if key not in obs:
        raise ValueError(f"observation lacks {key!r}; keys present: {sorted(obs)}")
    frame = np.asarray(obs[key])
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"{key} must be an (H, W, 3) uint8 frame, got {frame.dtype} {frame.shape}")
    return frame


@dataclass(frozen=True)
class PolicyInput:
    """What the policy gets from one env observation.

    Frames are the env's RAW camera frames (upside down): the model's processor rotates them
    (with JPEG, resize and crop) so the policy sees exactly the official pipeline.
    """

    agent_frame: np.ndarray  # (256, 256, 3) uint8, raw
    wrist_frame: np.ndarray  # (256, 256, 3) uint8, raw
    proprio: np.ndarray  # (8,) float64, raw (the model normalises it)

    @property
    def images(self) -> list[np.ndarray]:
        return [self.agent_frame, self.wrist_frame]


def policy_input(obs: Mapping[str, Any]) -> PolicyInput:
    """Pick the two camera frames and the robot state out of a LIBERO observation dict."""
    return PolicyInput(_frame(obs, AGENT_VIEW_KEY), _frame(obs, WRIST_VIEW_KEY), proprio_from_obs(obs))


def upright(frame: np.ndarray) -> np.ndarray:
    """A raw env frame turned the right way up (rotated 180 degrees), e.g. for videos."""
    return np.ascontiguousarray(np.asarray(frame)[::-1, ::-1])


def gripper_transform(action: np.ndarray) -> np.ndarray:
    """The official post-processing of one predicted action before ``env.step``.

    The model's gripper output lives in [0, 1] (0 = close, 1 = open in the training data);
    the env wants -1 = open, +1 = close. So: map to [-1, 1] (``2g - 1``), binarise with
    ``sign``, then negate. Arm dims pass through unchanged. Returns a new float64 (7,) array.
    """
    a = np.array(action, dtype=np.float64).reshape(-1)
    if a.shape != (ACTION_DIM,):
        raise ValueError(f"action must have {ACTION_DIM} values, got shape {np.shape(action)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {a.tolist()}")
    a[-1] = -np.sign(2.0 * a[-1] - 1.0)
    return a


def check_chunk(chunk: Any) -> np.ndarray:
    """Validate a policy's action chunk: a (K, 7) finite float array, K >= 1."""
    arr = np.asarray(chunk, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] != ACTION_DIM:
        raise ValueError(f"the policy must return a (K, {ACTION_DIM}) action chunk with K >= 1, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("the policy returned non-finite actions")
    return arr
