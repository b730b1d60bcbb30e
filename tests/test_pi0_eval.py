"""pi0 under the openpi LIBERO protocol: 5 actions per query, actions sent as predicted, and a
real capped episode through ``team-vla eval --random-model pi0-tiny`` with TEAM."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from team_vla.eval import protocol as P
from team_vla.eval.pi0_policy import REPLAN_STEPS, Pi0Policy, pi0_action_transform
from team_vla.families import PolicySpec, build_policy

from store_rows import episode_rows
from test_eval_libero_run import _cli, _env

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(seed: int = 0) -> P.PolicyInput:
    rng = np.random.default_rng(seed)
    frame = lambda: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)  # noqa: E731
    return P.PolicyInput(frame(), frame(), rng.normal(size=8))


def test_policy_returns_five_actions_and_sends_them_unchanged() -> None:
    policy = build_policy(PolicySpec(suite="libero_goal", random_model="pi0-tiny", method="team"))
    assert isinstance(policy, Pi0Policy) and policy.info.config["merge_layer"] == 9
    assert policy.info.config["merge_budget"] == 80  # libero_goal's M
    q = policy.query(_inputs(), "open the middle drawer of the cabinet")
    assert q.actions.shape == (REPLAN_STEPS, 7) and q.latency_ms > 0
    assert q.kept_stage2 == 80 and 80 < q.kept_stage1 < 512
    a = np.array([0.1, -0.2, 0.3, 0.0, 0.05, -0.05, 0.37])
    assert np.array_equal(Pi0Policy.action_transform(a), a)  # no gripper binarisation
    with pytest.raises(ValueError, match="finite"):
        pi0_action_transform(np.full(7, np.nan))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(random_model="pi0-huge"), "random model must be one of"),
        (dict(), "exactly one of checkpoint"),
        (dict(random_model="pi0-tiny", method="fastv!"), "method must be"),
        (dict(random_model="pi0-tiny", dtype="float16"), "dtype for pi0 must be one of bfloat16, float32"),
        (dict(random_model="pi0-tiny", method="none", preset="libero_goal"), "--preset only applies"),
    ],
)
def test_build_errors(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build_policy(PolicySpec(suite="libero_goal", **kwargs))


@pytest.mark.libero
def test_real_episode_chunks_of_five_and_raw_gripper() -> None:
    """In-process: a real env, the tiny pi0; each query's 5 actions reach env.step unchanged."""
    from team_vla.eval.libero_env import close_env, list_tasks, load_init_states, make_env
    from team_vla.eval.rollout import run_episode

    policy = build_policy(PolicySpec(suite="libero_spatial", random_model="pi0-tiny", method="none"))
    answers: list[np.ndarray] = []
    real_query = policy.query

    def spy_query(inputs: P.PolicyInput, instruction: str) -> Any:
        q = real_query(inputs, instruction)
        answers.append(q.actions)
        return q

    policy.query = spy_query  # type: ignore[method-assign]
    task = list_tasks("libero_spatial")[0]
    env = make_env(task)
    sent: list[list[float]] = []
    real_step = env.step
    env.step = lambda action: (sent.append(list(action)), real_step(action))[1]  # type: ignore[method-assign]
    try:
        result = run_episode(env, policy, task.language, load_init_states(task)[0], seed=0, max_steps=7)
    finally:
        close_env(env)
    policy_steps = sent[P.NUM_NOOP_STEPS :]
    assert result.steps == 7 and len(answers) == 2  # 5 + 2 steps: re-queried after 5
    np.testing.assert_array_equal(np.array(policy_steps), np.concatenate(answers)[:7])
    assert not np.isin(np.array(policy_steps)[:, 6], [-1.0, 1.0]).all()  # the gripper is not binarised


def test_pi0_options_change_the_conventions_and_the_run_key() -> None:
    default = build_policy(PolicySpec(suite="libero_goal", random_model="pi0-tiny", method="none"))
    plain = build_policy(PolicySpec(suite="libero_goal", random_model="pi0-tiny", method="none",
                             conventions={"delta_actions": False}))
    assert default.info.model_id == "random:pi0-tiny:seed=0[pi0;openpi-libero]"
    assert plain.info.model_id == ("random:pi0-tiny:seed=0[pi0;openpi;delta_actions=False;state_in_prompt=False;"
                                   "prompt_state_dims=8]")
    assert default.model.conventions.delta_actions and not plain.model.conventions.delta_actions
    x = _inputs(3)
    import torch

    torch.manual_seed(0)
    a = default.query(x, "open the drawer").actions
    torch.manual_seed(0)
    b = plain.query(x, "open the drawer").actions
    np.testing.assert_allclose(a[:, :6] - b[:, :6], np.broadcast_to(x.proprio[:6], (REPLAN_STEPS, 6)), atol=1e-9)  # float64 adds: ulps
    with pytest.raises(ValueError, match="unknown pi0 option"):
        build_policy(PolicySpec(suite="libero_goal", random_model="pi0-tiny", conventions={"colour": 1}))


@pytest.mark.libero
def test_cli_runs_a_real_pi0_episode_with_team(tmp_path: Path) -> None:
    db = tmp_path / "results.sqlite"
    proc = subprocess.run(
        _cli("eval", "--suite", "libero_spatial", "--random-model", "pi0-tiny", "--method", "team", "--tasks", "0",
             "--trials", "1", "--max-steps", "10", "--db", str(db), "--no-progress",
             "--pi0-option", "delta_actions=false"),
        cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=400,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "libero_spatial: 0/1 successful" in proc.stdout
    (row,) = episode_rows(db)
    assert row["status"] == "finished" and row["steps"] == 10 and row["max_steps"] == 10
    assert row["num_queries"] == 2  # 10 steps, 5 actions per query
    assert 0 < row["kept_stage1_mean"] < 512 and row["kept_stage2_mean"] == 50  # libero_spatial: M = 50
    assert all(x > 0 for x in json.loads(row["latencies_ms"]))
    report = subprocess.run(_cli("report", "--db", str(db), "--json"), cwd=tmp_path, env=_env(),
                            capture_output=True, text=True, timeout=120)
    assert report.returncode == 0 and "pi0-tiny" in report.stdout
    assert "delta_actions=False" in report.stdout  # the convention override is part of the run key
    (run,) = json.loads(report.stdout)["runs"]
    assert 0 < run["flops_percent_7b"] < 100  # priced at the real pi0 shape from the measured lengths
    text = subprocess.run(_cli("report", "--db", str(db)), cwd=tmp_path, env=_env(), capture_output=True, text=True,
                          timeout=120)
    assert "[pi0;openpi;delta_actions=False" in text.stdout
    assert f"FLOPs at the real pi0 shape for these kept tokens: {run['flops_percent_7b']:.1f} %" in text.stdout


def test_cli_rejects_bad_pi0_arguments(tmp_path: Path) -> None:
    from team_vla import cli

    procs: list[tuple[list[str], str, subprocess.Popen]] = []
    for args, match in (
        (["--random-model", "pi0-tiny", "--model", "pi1"], "--model 'pi1'"),
        (["--random-model", "pi0-large"], "--random-model 'pi0-large'"),
        (["--random-model", "pi0-tiny", "--tokenizer", str(tmp_path / "none.model")], "--tokenizer"),
        (["--random-model", "pi05-tiny", "--unnorm-key", "libero_goal_no_noops"], "--unnorm-key applies to OpenVLA-OFT"),
        (["--random-model", "pi0-tiny", "--pi0-option", "delta_actions=maybe"], "must be true or false"),
    ):
        # the real entry point, all five started at once (each is an import, then an error)
        procs.append((args, match, subprocess.Popen(
            [sys.executable, "-m", "team_vla.cli", "eval", "--suite", "libero_goal", *args],
            cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )))
    for args, match, proc in procs:
        _, stderr = proc.communicate(timeout=120)
        assert proc.returncode != 0 and match in stderr, (args, stderr[-500:])
    args = cli.build_parser().parse_args(["eval", "--suite", "libero_goal", "--random-model", "pi0-tiny"])
    assert args.model is None and cli.validate_eval_args(args) and args.spec.family == "pi0"  # the name picks it
