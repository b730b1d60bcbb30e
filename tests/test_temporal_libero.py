"""Per-episode state in a rollout: the rollout resets the policy at every episode start and the
temporal methods' state is gone at that moment (fake env, real tiny policy); and a real capped
LIBERO episode through the CLI with each temporal method (9 steps: two queries, the second
using the first's frames and cache), in one child process as tests/test_methods_libero.py does."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from team_vla.compress.api import make_options
from team_vla.eval.policy import fit_to_depth
from team_vla.families import PolicySpec, build_policy
from team_vla.eval.protocol import AGENT_VIEW_KEY, EEF_POS_KEY, EEF_QUAT_KEY, GRIPPER_QPOS_KEY, WRIST_VIEW_KEY
from team_vla.eval.rollout import run_episode

from libero_cli import run_cli_episodes
from store_rows import episode_rows

TEMPORAL = ("vla_cache", "specprune")


class StillEnv:
    """Never succeeds; every observation shows the same (non-black) frames."""

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self.frame = np.kron(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), np.ones((16, 16, 1), np.uint8))

    def _obs(self) -> dict[str, Any]:
        return {AGENT_VIEW_KEY: self.frame, WRIST_VIEW_KEY: self.frame, EEF_POS_KEY: np.zeros(3),
                EEF_QUAT_KEY: np.array([0.0, 0.0, 0.0, 1.0]), GRIPPER_QPOS_KEY: np.zeros(2)}

    def seed(self, seed: int) -> None:
        pass

    def reset(self) -> dict[str, Any]:
        return self._obs()

    def set_init_state(self, state: np.ndarray) -> dict[str, Any]:
        return self._obs()

    def step(self, action: list[float]) -> tuple[dict[str, Any], float, bool, dict]:
        return self._obs(), 0.0, False, {}


@pytest.mark.usefixtures("one_torch_thread")
@pytest.mark.parametrize("method", TEMPORAL)
def test_the_rollout_resets_the_state_at_every_episode_start(method: str) -> None:
    policy = build_policy(PolicySpec(suite="libero_spatial", random_model="tiny", method=method))
    c = policy.model.compressor
    events: list[tuple[str, bool]] = []
    reset, begin = c.reset, c.begin

    def holds() -> bool:
        return c._prev_frames is not None

    def spy_reset() -> None:
        reset()
        events.append(("reset", holds()))

    def spy_begin(state: Any) -> None:
        events.append(("query", holds()))
        begin(state)

    c.reset, c.begin = spy_reset, spy_begin
    env = StillEnv()
    infos = []
    for seed in (0, 1):
        result = run_episode(env, policy, "open the drawer", np.zeros(3), seed=seed, max_steps=24, num_noops=1)
        assert result.num_queries == 3
        infos.append(dict(c.stats.resolve().info))
    # reset first at every episode start, and it clears the state; the first query sees none
    assert events == [("reset", False), ("query", False), ("query", True), ("query", True)] * 2
    if method == "vla_cache":
        assert infos[-1]["fresh"] is False and infos[-1]["reusable"] > 0  # still frames: the cache is used
        assert policy.model.last_stats.kv_reused_per_layer[1][0] > 0
    else:
        assert infos[-1]["steps_since_query"] == 8  # the policy handed the executed chunk over


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int], str]:
    cases: dict[str, list[str]] = {m: [] for m in TEMPORAL}
    return run_cli_episodes(tmp_path_factory.mktemp("temporal_episodes"), cases, max_steps=9, one_thread=True)


@pytest.mark.libero
@pytest.mark.parametrize("method", TEMPORAL)
def test_cli_runs_a_two_query_libero_episode_with_each_temporal_method(episodes, method: str) -> None:
    folder, codes, log = episodes
    assert codes.get(method) == 0, log
    section = log.split(f"=== {method}", 1)[1].split("===", 1)[0]
    assert "libero_spatial: 0/1 successful" in section
    (row,) = episode_rows(folder / f"{method}.sqlite")
    assert row["status"] == "finished" and row["steps"] == 9 and row["num_queries"] == 2
    # specprune compares with env-step frames: without the 7 steps' frames its second query raises
    assert row["error_type"] is None, row["error_message"]
    assert row["method"] == method and row["latency_mean_ms"] > 0
    assert json.loads(row["config_json"]) == json.loads(json.dumps(fit_to_depth(make_options(method), 2).to_dict()))
    assert 0 < row["kept_stage2_mean"] <= 512
