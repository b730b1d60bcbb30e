"""The LIBERO protocol pieces that need no simulator: state, actions, seeds, the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from team_vla.eval import protocol as P
from team_vla.eval.policy import QueryResult, fit_to_depth, kept_tokens
from team_vla.eval.rollout import run_episode
from team_vla.eval.runner import EvalPlan
from team_vla.compress.base import CompressionStats


# ---------------------------------------------------------------------- robot state
def _axis_angle_reference(q: np.ndarray) -> np.ndarray:
    """The textbook conversion, written independently: angle 2 acos(w), axis xyz / sin(angle/2)."""
    x, y, z, w = q
    angle = 2.0 * math.acos(max(-1.0, min(1.0, w)))
    s = math.sin(angle / 2.0)
    return np.zeros(3) if s == 0 else np.array([x, y, z]) / s * angle


@pytest.mark.parametrize(
    "axis, angle",
    [((1, 0, 0), 0.3), ((0, 1, 0), 1.2), ((0, 0, 1), math.pi - 1e-3), ((1, 2, 3), 2.5), ((0.3, -0.1, 0.9), 1e-4)],
)
def test_quat2axisangle_recovers_axis_times_angle(axis: tuple[float, ...], angle: float) -> None:
    a = np.asarray(axis, dtype=np.float64)
    a /= np.linalg.norm(a)
    q = np.concatenate([a * math.sin(angle / 2), [math.cos(angle / 2)]])  # x, y, z, w
    # float64 throughout; acos near angle ~ pi loses digits (1e-3 from pi: ~1e-13 relative), 1e-6 is ample
    np.testing.assert_allclose(P.quat2axisangle(q), a * angle, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(P.quat2axisangle(q), _axis_angle_reference(q), rtol=1e-9, atol=1e-12)


def test_quat2axisangle_identity_and_clipping() -> None:
    np.testing.assert_array_equal(P.quat2axisangle(np.array([0.0, 0.0, 0.0, 1.0])), np.zeros(3))
    # |w| slightly above 1 from numerical drift is clipped, not a math domain error
    np.testing.assert_array_equal(P.quat2axisangle(np.array([0.0, 0.0, 0.0, 1.0 + 1e-9])), np.zeros(3))
    np.testing.assert_array_equal(P.quat2axisangle(np.array([0.0, 0.0, 0.0, -1.0 - 1e-9])), np.zeros(3))
    with pytest.raises(ValueError, match=r"quat must have shape \(4,\)"):
        P.quat2axisangle(np.zeros(3))


def test_proprio_is_pos_axisangle_gripper() -> None:
    quat = np.array([0.0, 0.0, math.sin(0.25), math.cos(0.25)])  # 0.5 rad about z
    obs = {
        P.EEF_POS_KEY: np.array([0.1, -0.2, 1.05]),
        P.EEF_QUAT_KEY: quat,
        P.GRIPPER_QPOS_KEY: np.array([0.039, -0.038]),
    }
    state = P.proprio_from_obs(obs)
    assert state.shape == (P.PROPRIO_DIM,) and state.dtype == np.float64
    np.testing.assert_allclose(state, [0.1, -0.2, 1.05, 0.0, 0.0, 0.5, 0.039, -0.038], atol=1e-12)  # float64: ulps
    with pytest.raises(ValueError, match="robot0_gripper_qpos"):
        P.proprio_from_obs({P.EEF_POS_KEY: np.zeros(3), P.EEF_QUAT_KEY: quat})


def test_policy_input_checks_frames() -> None:
    frame = np.zeros((256, 256, 3), np.uint8)
    obs = {P.AGENT_VIEW_KEY: frame, P.WRIST_VIEW_KEY: frame + 1, P.EEF_POS_KEY: np.zeros(3),
           P.EEF_QUAT_KEY: np.array([0, 0, 0, 1.0]), P.GRIPPER_QPOS_KEY: np.zeros(2)}
    inp = P.policy_input(obs)
    assert inp.images[0] is frame and int(inp.images[1][0, 0, 0]) == 1  # agent view first, raw
    with pytest.raises(ValueError, match="uint8"):
        P.policy_input({**obs, P.AGENT_VIEW_KEY: frame.astype(np.float32)})


def test_upright_is_a_180_degree_rotation() -> None:
    f = np.arange(2 * 3 * 3).reshape(2, 3, 3).astype(np.uint8)
    np.testing.assert_array_equal(P.upright(f), np.rot90(f, 2))


# ---------------------------------------------------------------------- actions
@pytest.mark.parametrize(
    "g, expected",
    [(1.0, -1.0), (0.9, -1.0), (0.51, -1.0), (0.49, 1.0), (0.0, 1.0), (-0.3, 1.0), (1.7, -1.0), (0.5, -0.0)],
)
def test_gripper_transform(g: float, expected: float) -> None:
    """[0, 1] (1 = open in the data) -> 2g-1 -> sign -> negate: -1 open, +1 close."""
    arm = [0.1, -0.2, 0.3, 0.01, -0.02, 0.03]
    out = P.gripper_transform(np.array(arm + [g]))
    np.testing.assert_array_equal(out[:6], arm)
    assert out[6] == expected


def test_gripper_transform_does_not_modify_its_input() -> None:
    a = np.array([0, 0, 0, 0, 0, 0, 0.8])
    P.gripper_transform(a)
    assert a[6] == 0.8
    with pytest.raises(ValueError, match="7 values"):
        P.gripper_transform(np.zeros(6))


def test_check_chunk() -> None:
    assert P.check_chunk(np.zeros((8, 7))).shape == (8, 7)
    with pytest.raises(ValueError, match=r"\(K, 7\)"):
        P.check_chunk(np.zeros((8, 6)))
    with pytest.raises(ValueError, match="non-finite"):
        P.check_chunk(np.full((8, 7), np.nan))


# ---------------------------------------------------------------------- suites, seeds, shards
def test_suites_and_step_caps() -> None:
    assert {k: v.max_steps for k, v in P.SUITES.items()} == {
        "libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520,
    }
    assert all(v.num_tasks == 10 for v in P.SUITES.values())
    assert P.get_suite("libero_goal").unnorm_key == "libero_goal_no_noops"
    assert P.NOOP_ACTION == (0, 0, 0, 0, 0, 0, -1) and P.NUM_NOOP_STEPS == 10
    with pytest.raises(ValueError, match="unknown suite 'libero_90'"):
        P.get_suite("libero_90")


def test_episode_seeds_are_stable_distinct_and_base_dependent() -> None:
    seeds = {P.episode_seed(7, s, t, k) for s in P.SUITES for t in range(10) for k in range(50)}
    assert len(seeds) == 4 * 10 * 50
    assert all(0 <= s < 2**31 for s in seeds)
    assert P.episode_seed(7, "libero_spatial", 3, 4) == P.episode_seed(7, "libero_spatial", 3, 4)
    assert P.episode_seed(7, "libero_spatial", 0, 1) != P.episode_seed(8, "libero_spatial", 0, 0)
    assert P.episode_seed(7, "libero_spatial", 0, 0) == 1566009208  # pinned: stored seeds must not drift


def test_shards_partition_the_episodes() -> None:
    full = EvalPlan("libero_goal", tasks=(0, 3, 7), trials=5).episodes()
    assert len(full) == 15 and full[0].task_id == 0 and full[-1].task_id == 7
    shards = [EvalPlan("libero_goal", (0, 3, 7), 5, i, 4).episodes() for i in range(4)]
    flat = [e for s in shards for e in s]
    assert sorted(flat, key=lambda e: (e.task_id, e.trial)) == full  # disjoint and complete
    assert [len(s) for s in shards] == [4, 4, 4, 3]
    assert shards == [EvalPlan("libero_goal", (0, 3, 7), 5, i, 4).episodes() for i in range(4)]
    assert EvalPlan("libero_10", (0,), 1).step_cap == 520
    assert EvalPlan("libero_10", (0,), 1, max_steps=12).step_cap == 12


# ---------------------------------------------------------------------- policy adapter helpers
def test_kept_tokens_from_stats() -> None:
    team = CompressionStats(visual_in=[512], visual_after_stage1=[[70, 76]], visual_after_stage2=[50])
    assert kept_tokens(team) == (146.0, 50.0)
    plain = CompressionStats(visual_in=[512])
    assert kept_tokens(plain) == (512.0, 512.0)
    assert kept_tokens(None) == (None, None)


def test_kept_tokens_of_each_batch_row() -> None:
    """The server reports per request: row r reads row r, never row 0."""
    stats = CompressionStats(visual_in=[512, 512], visual_after_stage1=[[70, 76], [10, 20]], visual_after_stage2=[50, 25])
    assert kept_tokens(stats, 0) == (146.0, 50.0)
    assert kept_tokens(stats, 1) == (30.0, 25.0)
    assert kept_tokens(CompressionStats(visual_in=[512, 256]), 1) == (256.0, 256.0)


def test_fit_to_depth_moves_the_merge_layer_to_the_same_relative_depth() -> None:
    from team_vla.config import TeamConfig

    cfg = TeamConfig.preset("libero_spatial")
    assert fit_to_depth(cfg, 32) is cfg
    assert fit_to_depth(cfg, 2).merge_layer == 1
    assert fit_to_depth(cfg, 4).merge_layer == 2
    assert fit_to_depth(cfg, 2).merge_budget == cfg.merge_budget


# ---------------------------------------------------------------------- the episode loop
class FakeEnv:
    """Records what a rollout does; succeeds at step ``succeed_at`` (counting policy steps)."""

    def __init__(self, succeed_at: int | None = None) -> None:
        self.calls: list[tuple[str, object]] = []
        self.actions: list[list[float]] = []
        self.succeed_at = succeed_at

    def _obs(self) -> dict[str, np.ndarray]:
        n = len(self.actions)
        frame = np.full((256, 256, 3), n % 256, np.uint8)
        return {P.AGENT_VIEW_KEY: frame, P.WRIST_VIEW_KEY: frame, P.EEF_POS_KEY: np.array([n, 0.0, 0.0]),
                P.EEF_QUAT_KEY: np.array([0, 0, 0, 1.0]), P.GRIPPER_QPOS_KEY: np.zeros(2)}

    def seed(self, s: int) -> None:
        self.calls.append(("seed", s))

    def reset(self) -> dict[str, np.ndarray]:
        self.calls.append(("reset", None))
        return self._obs()

    def set_init_state(self, state: np.ndarray) -> dict[str, np.ndarray]:
        self.calls.append(("init", state.tolist()))
        return self._obs()

    def step(self, action: list[float]) -> tuple[dict[str, np.ndarray], float, bool, dict[str, object]]:
        assert isinstance(action, list) and len(action) == 7
        self.actions.append(action)
        policy_steps = len(self.actions) - P.NUM_NOOP_STEPS
        done = self.succeed_at is not None and policy_steps >= self.succeed_at
        return self._obs(), float(done), done, {}


class ScriptedPolicy:
    """Chunk i has gripper value 0.9 (open) on even rows and 0.1 (close) on odd rows."""

    def __init__(self, chunk: int = 8) -> None:
        self.chunk, self.queries, self.resets = chunk, [], 0

    def reset(self) -> None:
        self.resets += 1

    def query(self, inputs: P.PolicyInput, instruction: str) -> QueryResult:
        self.queries.append(float(inputs.proprio[0]))
        rows = np.zeros((self.chunk, 7))
        rows[:, 0] = len(self.queries)  # tag the chunk
        rows[:, 1] = np.arange(self.chunk) * 0.01
        rows[:, 6] = [0.9 if i % 2 == 0 else 0.1 for i in range(self.chunk)]
        return QueryResult(rows, latency_ms=5.0 + len(self.queries), kept_stage1=146, kept_stage2=50)


def test_rollout_follows_the_protocol() -> None:
    env, policy = FakeEnv(), ScriptedPolicy()
    res = run_episode(env, policy, "do it", np.array([1.0, 2.0]), seed=123, max_steps=20)
    assert env.calls == [("seed", 123), ("reset", None), ("init", [1.0, 2.0])]
    assert policy.resets == 1
    assert env.actions[:10] == [list(P.NOOP_ACTION)] * 10  # the no-ops come first, not counted
    assert res.steps == 20 and not res.success and len(env.actions) == 30
    # chunks of 8 run open loop: queries at policy steps 0, 8, 16, each seeing the state then
    assert policy.queries == [10.0, 18.0, 26.0] and res.num_queries == 3
    executed = np.array(env.actions[10:])
    assert executed[:, 0].tolist() == [1] * 8 + [2] * 8 + [3] * 4
    np.testing.assert_allclose(executed[:8, 1], np.arange(8) * 0.01)
    # the gripper transform reached the env: 0.9 (open) -> -1, 0.1 (close) -> +1
    assert executed[:, 6].tolist() == [-1.0, 1.0] * 10
    assert res.latencies_ms == [6.0, 7.0, 8.0] and res.kept_stage1 == [146] * 3 and res.kept_stage2 == [50] * 3


def test_rollout_stops_at_success_and_feeds_frames() -> None:
    env, policy = FakeEnv(succeed_at=11), ScriptedPolicy()
    frames: list[int] = []
    res = run_episode(env, policy, "do it", np.zeros(2), seed=0, max_steps=220,
                      on_frame=lambda f: frames.append(int(f[0, 0, 0])))
    assert res.success and res.steps == 11 and res.num_queries == 2
    assert len(frames) == 12  # the frame seen before each step, and the last one
    assert frames[0] == 10 and frames[-1] == 21


def test_rollout_open_loop_steps_and_bad_caps() -> None:
    env, policy = FakeEnv(), ScriptedPolicy()
    res = run_episode(env, policy, "x", np.zeros(1), seed=0, max_steps=9, open_loop_steps=4)
    assert res.num_queries == 3 and res.steps == 9
    with pytest.raises(ValueError, match="max_steps must be >= 1"):
        run_episode(env, policy, "x", np.zeros(1), seed=0, max_steps=0)


# ---------------------------------------------------------------------- interrupts
def test_a_signal_during_deferral_stops_at_the_next_checkpoint() -> None:
    import os
    import signal

    from team_vla.eval import interrupts

    before = signal.getsignal(signal.SIGINT)  # Python's default_int_handler, or SIG_IGN in a background job
    with interrupts.deferred_interrupts():
        os.kill(os.getpid(), signal.SIGINT)  # recorded, not raised
        assert interrupts.requested()
        with pytest.raises(KeyboardInterrupt):
            interrupts.checkpoint()
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)  # a second signal raises at once
    assert not interrupts.requested()
    interrupts.checkpoint()  # outside: a no-op
    assert signal.getsignal(signal.SIGINT) is before  # the handler it found is back


def test_rollout_stops_right_after_the_step_that_got_the_signal() -> None:
    import os
    import signal

    from team_vla.eval import interrupts

    class SignalledEnv(FakeEnv):
        def step(self, action: list[float]) -> tuple[dict[str, np.ndarray], float, bool, dict[str, object]]:
            out = super().step(action)
            if len(self.actions) == P.NUM_NOOP_STEPS + 5:
                os.kill(os.getpid(), signal.SIGINT)
            return out

    env = SignalledEnv()
    with interrupts.deferred_interrupts(), pytest.raises(KeyboardInterrupt):
        run_episode(env, ScriptedPolicy(), "x", np.zeros(1), seed=0, max_steps=50)
    assert len(env.actions) == P.NUM_NOOP_STEPS + 5


# ---------------------------------------------------------------------- headless GL choice
def test_gl_backend_choice() -> None:
    from team_vla.eval.libero_env import LiberoUnavailable, choose_gl_backend

    yes, no = (lambda: True), (lambda: False)
    env: dict[str, str] = {}
    assert choose_gl_backend(env, egl_works=yes, osmesa_works=yes) == "egl"
    assert env == {"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    env = {}
    assert choose_gl_backend(env, egl_works=no, osmesa_works=yes) == "osmesa"
    assert env == {"MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}
    env = {"MUJOCO_GL": "glfw"}  # the user's choice is kept, whatever the probes say
    assert choose_gl_backend(env, egl_works=no, osmesa_works=no) == "glfw" and env == {"MUJOCO_GL": "glfw"}
    with pytest.raises(LiberoUnavailable, match="libosmesa6"):
        choose_gl_backend({}, egl_works=no, osmesa_works=no)
