"""The policy adapter on the real model: method attached, kept tokens, ids, fail-fast checks."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import team_vla
from team_vla.eval.policy import checkpoint_fingerprint
from team_vla.families import PolicySpec, build_policy
from team_vla.eval.protocol import PolicyInput


def _inputs(seed: int = 0) -> PolicyInput:
    rng = np.random.default_rng(seed)
    frames = [rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(2)]
    proprio = np.array([-0.2, 0.0, 1.1, 3.1, 0.1, -0.05, 0.039, -0.039])
    return PolicyInput(frames[0], frames[1], proprio)


def test_random_tiny_policy_with_team() -> None:
    policy = build_policy(PolicySpec(suite="libero_goal", random_model="tiny", method="team"))
    info = policy.info
    assert info.model_id == "random:tiny:seed=0" and info.method == "team" and info.preset == "libero_goal"
    assert info.dtype == "float32" and info.device == "cpu"
    preset = team_vla.TeamConfig.preset("libero_goal")
    assert info.config == dataclasses.asdict(dataclasses.replace(preset, merge_layer=1))  # 16/32 of 2 layers
    assert policy.unnorm_key == "libero_goal_no_noops"
    assert policy.model.compressor.name == "team"
    q = policy.query(_inputs(), "put the bowl on the plate")
    assert q.actions.shape == (8, 7) and np.all(np.isfinite(q.actions))
    assert q.latency_ms > 0 and {"vision", "backbone"} <= set(q.timings_ms)
    assert q.kept_stage1 is not None and 0 < q.kept_stage1 < 512
    assert q.kept_stage2 == preset.merge_budget
    # an episode start re-seeds TEAM: the same inputs give the same chunk again
    policy.reset()
    again = policy.query(_inputs(), "put the bowl on the plate")
    np.testing.assert_array_equal(again.actions, q.actions)
    assert again.kept_stage1 == q.kept_stage1


def test_random_tiny_policy_without_compression() -> None:
    policy = build_policy(PolicySpec(suite="libero_10", random_model="tiny", method="none", dtype="float32"))
    assert policy.info.config == {} and policy.info.preset is None
    assert policy.model.compressor.name == "none"
    q = policy.query(_inputs(1), "turn on the stove")
    assert (q.kept_stage1, q.kept_stage2) == (512.0, 512.0)


def test_policy_arguments_are_checked() -> None:
    with pytest.raises(ValueError, match="--preset only applies to --method team"):
        build_policy(PolicySpec(suite="libero_10", random_model="tiny", method="none", preset="libero_10"))
    with pytest.raises(ValueError, match="exactly one of checkpoint"):
        build_policy(PolicySpec(suite="libero_10", method="none"))
    with pytest.raises(ValueError, match="unnorm_key 'bridge_orig'.*available keys"):
        build_policy(PolicySpec(suite="libero_10", random_model="tiny", method="none", unnorm_key="bridge_orig"))
    other = build_policy(PolicySpec(suite="libero_10", random_model="tiny", method="none", unnorm_key="libero_goal_no_noops"))
    assert other.unnorm_key == "libero_goal_no_noops"
    assert other.info.model_id == "random:tiny:seed=0[unnorm=libero_goal_no_noops]"  # another run key


def test_a_checkpoint_without_tokenizer_fails_before_any_episode(tiny_checkpoint: Path) -> None:
    with pytest.raises(FileNotFoundError, match="tokenizer"):
        build_policy(PolicySpec(suite="libero_spatial", checkpoint=tiny_checkpoint, method="team"))


def test_checkpoint_fingerprint(tmp_path: Path) -> None:
    folder = tmp_path / "openvla-7b-oft-finetuned-libero-spatial"
    folder.mkdir()
    (folder / "config.json").write_text('{"a": 1}')
    (folder / "model-00001-of-00001.safetensors").write_bytes(b"x" * 100)
    fp = checkpoint_fingerprint(folder)
    assert fp.startswith("openvla-7b-oft-finetuned-libero-spatial@") and len(fp.split("@")[1]) == 12
    moved = tmp_path / "elsewhere" / folder.name
    moved.parent.mkdir()
    folder.rename(moved)
    assert checkpoint_fingerprint(moved) == fp  # moving the folder keeps the id (resume works)
    (moved / "config.json").write_text('{"a": 2}')
    assert checkpoint_fingerprint(moved) != fp


def test_statistics_key_resolves_as_the_official_eval() -> None:
    from team_vla.models.prismatic.stats import suite_unnorm_key, synthetic_libero_stats

    stats = synthetic_libero_stats()
    assert suite_unnorm_key(stats, "libero_goal") == "libero_goal_no_noops"
    stats["libero_goal"] = stats["libero_goal_no_noops"]
    assert suite_unnorm_key(stats, "libero_goal") == "libero_goal"  # the plain name wins
    with pytest.raises(ValueError, match=r"no key for suite 'libero_90'.*available keys"):
        suite_unnorm_key(stats, "libero_90")


def test_checkpoint_with_plain_suite_keys(tmp_path: Path, tiny_checkpoint: Path, llama2_tokenizer_dir: Path) -> None:
    import json
    import shutil

    folder = tmp_path / "plain-keys"
    shutil.copytree(tiny_checkpoint, folder)
    shutil.copy(llama2_tokenizer_dir / "tokenizer.json", folder / "tokenizer.json")
    stats_path = folder / "dataset_statistics.json"
    stats = json.loads(stats_path.read_text())
    stats = {k.removesuffix("_no_noops"): v for k, v in stats.items()}
    stats_path.write_text(json.dumps(stats))
    policy = build_policy(PolicySpec(suite="libero_object", checkpoint=folder, method="none", dtype="float32"))
    assert policy.unnorm_key == "libero_object"
    assert "[unnorm=" not in policy.info.model_id
