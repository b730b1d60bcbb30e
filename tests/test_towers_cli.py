"""The tower stage on the surfaces: ``--towers`` on eval / serve (the spec, the run key),
viz's merged groups, and - slow - a real capped LIBERO episode through the CLI with TEAM +
ToMe in the towers, and ``viz --towers`` of a LIBERO scene."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from team_vla import cli
from team_vla.families import PolicySpec
from team_vla.compress.towers import towers_of, towers_tag
from team_vla.viz.figures import group_labels

sys.path.insert(0, str(Path(__file__).parent))
from store_rows import episode_rows  # noqa: E402


def test_policy_spec_checks_and_tags_the_towers() -> None:
    spec = PolicySpec(random_model="tiny", towers=("tome", {"r": (10, -1)}))
    assert spec.towers == ("tome", {"r": (10, -1)})
    assert towers_tag(spec.towers) == '[towers=tome:{"r": [10, -1]}]'  # another tower method, another run key
    assert towers_tag(None) == ""
    assert towers_of("random:tiny:seed=0" + towers_tag(spec.towers) + "[x]") == ("tome", {"r": (10, -1)})
    assert towers_of("random:tiny:seed=0") is None
    with pytest.raises(ValueError, match="unknown tower method 'tme'"):
        PolicySpec(random_model="tiny", towers=("tme", {}))
    with pytest.raises(ValueError, match="r must be an integer >= 0"):
        PolicySpec(random_model="tiny", towers=("tome", {"r": -1}))


@pytest.mark.parametrize(
    "argv, match",
    [(["eval", "--suite", "libero_spatial", "--random-model", "tiny", "--towers", "tome:q=1", "--db", "x.sqlite"], r"--towers: .*unknown option"),
     (["eval", "--suite", "libero_spatial", "--server", "http://127.0.0.1:1", "--towers", "tome", "--db", "x.sqlite"], "--towers does not apply with --server"),
     (["viz", "--frame", "f.png", "--instruction", "x", "--random-model", "tiny", "--towers", "tomesd", "--out", "o"],
      "viz draws ToMe's groups")],
)
def test_bad_towers_flags_fail_before_a_model_loads(argv, match, capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "f.png").write_bytes(b"")
    assert cli.main(argv) == 2
    assert __import__("re").search(match, capsys.readouterr().err)


def test_group_labels_number_the_merged_groups_and_leave_singletons_out() -> None:
    # 1 prefix token, a 2 x 2 grid: patches 0 and 3 share slot 2, patches 1 and 2 are alone
    labels = group_labels(np.array([0, 2, 1, 3, 2]), prefix=1, grid=2)
    assert labels.tolist() == [[0, -1], [-1, 0]]


@pytest.mark.slow
def test_a_real_libero_episode_through_the_cli_with_team_and_towers(tmp_path) -> None:
    """One capped libero_spatial episode (8 steps) of the tiny random model with TEAM and ToMe
    in both towers; the stored run says which towers ran."""
    from libero_cli import run_cli_episodes

    folder, codes, log = run_cli_episodes(tmp_path, {"team": ["--towers", "tome:r=10,-1"]}, max_steps=8)
    assert codes.get("team") == 0, log
    assert "libero_spatial: 0/1 successful" in log
    (row,) = episode_rows(folder / "team.sqlite")
    assert row["status"] == "finished" and row["steps"] == 8 and row["num_queries"] == 1
    assert '[towers=tome:{"r": [10, -1]}]' in row["model_id"]
    assert 0 < row["kept_stage2_mean"] < 512


@pytest.mark.slow
def test_viz_draws_the_merged_groups_of_a_libero_scene(tmp_path) -> None:
    out = tmp_path / "viz"
    code = cli.main(["viz", "--suite", "libero_spatial", "--task", "0", "--random-model", "tiny",
                     "--towers", "tome:r=16", "--out", str(out)])
    assert code == 0
    summary = json.loads((out / "viz.json").read_text())
    towers = summary["towers"]
    assert towers["spec"] == ["tome", {"r": 16}]
    for name in ("featurizer", "fused_featurizer"):
        for view in towers["groups"][name]:
            assert len(view) == 256 and len(set(view)) == 256 - 2 * 16  # two blocks of r = 16 run in the tiny towers
    assert summary["files"]["towers"]["size"][0] > 0 and (out / "towers.png").stat().st_size > 10_000


@pytest.mark.slow  # builds the 7B on the meta device (seconds; 20 s on the loaded machine)
def test_report_prices_a_runs_towers_at_the_real_shape() -> None:
    """``team-vla report``'s towers line: the lengths and FLOPs of the model id's tower method at
    the 7B shape (DINOv2-L: 23 blocks run, 5 prefix tokens; SigLIP-So400m: 26, none)."""
    from team_vla.eval.report import _towers_text
    from team_vla.flops.projection import tower_summary

    model_id = 'random:tiny:seed=0[towers=tome:{"r": 16}]'
    summary = tower_summary(model_id)
    dino, siglip = summary["lengths"]["featurizer"], summary["lengths"]["fused_featurizer"]
    assert len(dino["attn"]) == 23 and len(siglip["attn"]) == 26
    assert dino["attn"][:2] == [261, 245] and siglip["attn"][:2] == [256, 240]  # 16 merged per block
    assert summary["vision_flops_merged"] < summary["vision_flops_stock"]
    assert "towers: tome" in _towers_text(model_id) and _towers_text("random:tiny:seed=0") is None
