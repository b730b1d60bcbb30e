"""SmolVLA on the family registry: ``smolvla`` / ``smolvla-tiny`` build through ``PolicySpec`` and
``build_policy`` like every family (LeRobot's LIBERO protocol: the chunk's first
``n_action_steps`` actions, the checkpoint's), and a real capped LIBERO episode through
``team-vla eval --random-model smolvla-tiny`` with TEAM and FastV (slow)."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from team_vla.eval.protocol import PolicyInput
from team_vla.families import PolicySpec, build_policy, get

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(seed: int = 0) -> PolicyInput:
    rng = np.random.default_rng(seed)
    frame = lambda: rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)  # noqa: E731
    return PolicyInput(frame(), frame(), rng.normal(size=8))


def test_smolvla_is_registered_with_its_tiny_random_model() -> None:
    entry = get("smolvla")
    assert entry.tiny == "smolvla-tiny" and entry.models == "team_vla.models.smolvla"
    assert PolicySpec(random_model="smolvla-tiny").family == "smolvla"
    with pytest.raises(ValueError, match="dtype for smolvla must be one of float32"):
        PolicySpec(random_model="smolvla-tiny", dtype="bfloat16")


def test_smolvla_policy_from_the_registry_runs_lerobots_protocol() -> None:
    policy = build_policy(PolicySpec(random_model="smolvla-tiny", suite="libero_goal", method="team"))
    assert policy.info.model_id == "random:smolvla-tiny:seed=0[smolvla;n_action_steps=50]"
    assert policy.model.compressor.config == policy.model.team_preset("libero_goal")  # merge at 8, M = 20
    q = policy.query(_inputs(), "open the middle drawer of the cabinet")
    assert q.actions.shape == (50, 7) and np.isfinite(q.actions).all()
    assert (q.visual_in, q.kept_stage2) == (128, 20)
    assert len(q.layer_lengths[0]) == 16
    assert get("smolvla").forward_flops(policy.model, tuple(map(tuple, q.layer_lengths)), 2) > 0


def test_smolvla_checkpoint_folder_through_the_registry(tmp_path: Path) -> None:
    """A LeRobot folder with its own n_action_steps: the policy executes that many a query."""
    from team_vla.models.smolvla import SmolVLA, SmolVLAConfig

    from smolvla_helpers import golden_dir

    folder = SmolVLA.random(SmolVLAConfig.tiny(n_action_steps=10), seed=1).save_pretrained(tmp_path / "ckpt")
    with pytest.raises(FileNotFoundError, match="tokenizer"):
        build_policy(PolicySpec(checkpoint=folder, family="smolvla", method="none"))
    tokenizer = golden_dir() / "hf_repo" / "tokenizer.json"  # the golden's small tokenizer: 624 ids = the tiny vocab
    policy = build_policy(PolicySpec(checkpoint=folder, family="smolvla", method="fastv", tokenizer=tokenizer))
    assert policy.info.model_id.endswith("[smolvla;n_action_steps=10]")
    q = policy.query(_inputs(1), "put the bowl on the plate")
    assert q.actions.shape == (10, 7)


@pytest.mark.slow
def test_smolvla_capped_libero_episode_through_the_cli(tmp_path: Path) -> None:
    """``team-vla eval --random-model smolvla-tiny`` on libero_spatial task 0, 8 steps, with TEAM and
    FastV (129 s on the loaded 2-core CPU, 598 s at load 90: slow); each run's rows say what ran."""
    from libero_cli import run_cli_episodes

    folder, codes, log = run_cli_episodes(tmp_path, {"team": [], "fastv": []}, 8, one_thread=True,
                                          random_model="smolvla-tiny")
    assert codes == {"team": 0, "fastv": 0}, log
    for method in ("team", "fastv"):
        with sqlite3.connect(folder / f"{method}.sqlite") as db:
            (model_id, config), = db.execute("SELECT model_id, config_json FROM runs").fetchall()
            (status, steps, queries, kept2), = db.execute(
                "SELECT status, steps, num_queries, kept_stage2_mean FROM episodes").fetchall()
        assert model_id == "random:smolvla-tiny:seed=0[smolvla;n_action_steps=50]"
        assert (status, steps, queries) == ("finished", 8, 1)  # 8 steps: one chunk of 50 queried
        if method == "team":
            assert json.loads(config)["merge_layer"] == 8 and kept2 == 13  # libero_spatial: M = 50 x 128 / 512
