"""The one query a figure shows: camera frames, task text and robot state, and the model call.

Frames come from PNG files (upright pictures, as a person looks at them) or from LIBERO:
a task's first initial state under the official protocol (the run's episode seed, reset,
initial state, the 10 settling no-ops), i.e. exactly the observation of the policy's first
query in trial 0 of ``team-vla eval``. Either way the model gets frames in the env's
convention (upside down) and its processor turns them upright again, so the panels show
the very 224 x 224 pixels the vision towers read.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from team_vla.models.prismatic.image import check_frame, rotate_180

__all__ = ["Scene", "VIEW_NAMES", "load_png", "scene_from_pngs", "scene_from_libero", "displayed_frames", "model_views",
           "query"]

#: view names in the model's order (agent view, then wrist)
VIEW_NAMES = ("agent view", "wrist view")


@dataclass(frozen=True)
class Scene:
    """Attributes:
    raw: one frame per view in the env's convention (upside down), what the model receives.
    instruction: the task text.
    proprio: the raw robot state (8,), or None when unknown (a PNG): the model then gets
        the normalised zero state, which only moves hidden states, never stage 1.
    source: where the frames came from, for the figure's title.
    """

    raw: tuple[np.ndarray, ...]
    instruction: str
    proprio: np.ndarray | None
    source: str


def load_png(path: str | Path, option: str = "--frame") -> np.ndarray:
    """An image file as a uint8 (H, W, 3) RGB array, or a ValueError naming ``option``."""
    from PIL import Image, UnidentifiedImageError

    p = Path(path).expanduser()
    if not p.is_file():
        raise FileNotFoundError(f"{option} {p}: file not found")
    try:
        with Image.open(p) as img:
            return np.asarray(img.convert("RGB"), dtype=np.uint8).copy()
    except (UnidentifiedImageError, OSError) as e:
        raise ValueError(f"{option} {p}: not an image file PIL can read ({e})") from None


def scene_from_pngs(frames: list[np.ndarray], instruction: str, source: str) -> Scene:
    """Upright pictures (one per view) as a query: turned to the env's convention for the model."""
    if not isinstance(instruction, str) or not instruction.strip():
        raise ValueError(f"--instruction must be a non-empty task text, got {instruction!r}")
    raw = tuple(rotate_180(check_frame(f, name=f"frame {i}")) for i, f in enumerate(frames))
    return Scene(raw, instruction, None, source)


def scene_from_libero(
    suite: str,
    task_id: int,
    seed: int | None = None,
    env_factory: Callable[[Any], Any] | None = None,
) -> Scene:
    """The observation of the first policy query of trial 0 of ``suite`` task ``task_id``.

    Same steps as :func:`team_vla.eval.rollout.run_episode`: the episode's seed (from the
    run's base ``seed``, default the protocol's), reset, initial state 0, the no-ops.
    """
    from team_vla.eval.libero_env import close_env, get_task, load_init_states, make_env, reset_env
    from team_vla.eval.protocol import DEFAULT_SEED, NOOP_ACTION, NUM_NOOP_STEPS, episode_seed, policy_input
    from team_vla.eval.rollout import seed_everything

    base = DEFAULT_SEED if seed is None else seed
    task = get_task(suite, task_id)
    init = load_init_states(task)[0]
    episode = episode_seed(base, suite, task_id, 0)
    env = (env_factory or make_env)(task)
    try:
        seed_everything(episode)
        obs = reset_env(env, init, episode)
        for _ in range(NUM_NOOP_STEPS):
            obs, _, _, _ = env.step(list(NOOP_ACTION))
        inputs = policy_input(obs)
    finally:
        close_env(env)
    return Scene(
        (inputs.agent_frame, inputs.wrist_frame),
        task.language,
        inputs.proprio,
        f"{suite} task {task_id}, initial state 0 after {NUM_NOOP_STEPS} no-ops",
    )


def model_views(scene: Scene, family: str = "oft") -> tuple[np.ndarray, ...]:
    """The scene's frames of the views the family's model reads, in its order (LIBERO's agent
    view alone for OpenVLA); a ValueError when the scene has fewer."""
    from team_vla.families import get

    entry = get(family)
    views = len(entry.views)
    if len(scene.raw) < views:
        raise ValueError(
            f"the model reads {views} view(s) per query, the scene has {len(scene.raw)}"
            + (": give --wrist PNG as well" if views == 2 and len(scene.raw) == 1 else "")
        )
    return scene.raw[:views]


def displayed_frames(scene: Scene, model: Any, family: str = "oft") -> list[np.ndarray]:
    """The uint8 frames the family's towers read, one per view (for OpenVLA-OFT: rotated, JPEG,
    resized, cropped as the processor does)."""
    from team_vla.families import get

    return get(family).view_pixels(model, model_views(scene, family))


def query(model: Any, scene: Scene, unnorm_key: str | None = None, family: str = "oft") -> Callable[[], Any]:
    """A zero-argument call running one query of the family's model on the scene (batch 1).

    Inputs are built once; the state is the scene's (normalised with ``unnorm_key``'s
    statistics) or, when the scene has none (a picture), the family's neutral one.
    """
    from team_vla.families import get

    return get(family).one_query(model, model_views(scene, family), scene.instruction, scene.proprio, unnorm_key)
