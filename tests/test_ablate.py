"""`team-vla ablate`: the paper's rows, one run key each in one store, filled and resumed.

The runs use eval's own policy, runner and store with a fake simulator (no LIBERO physics:
an episode ends after one query), on the tiny random model at the 7B's 32 layers.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from team_vla.families import PolicySpec
from team_vla.bench.ablate import STUDIES, run_ablation, study_rows, write_outputs
from team_vla.config import TeamConfig
from team_vla.eval.libero_env import TaskInfo
from team_vla.eval.protocol import AGENT_VIEW_KEY, EEF_POS_KEY, EEF_QUAT_KEY, GRIPPER_QPOS_KEY, WRIST_VIEW_KEY
from team_vla.eval.runner import EvalPlan
from team_vla.eval.store import ResultStore
from team_vla.ops import context_indices

SIM = {"robosuite": "1.4.1", "mujoco": "3.3.2"}


class OneQueryEnv:
    """Ends every episode (as a success for even trials) right after the first action chunk."""

    def __init__(self) -> None:
        self.steps, self.trial = 0, 0
        rng = np.random.default_rng(0)
        self.frame = np.kron(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), np.ones((16, 16, 1), dtype=np.uint8))

    def _obs(self) -> dict[str, Any]:
        return {AGENT_VIEW_KEY: self.frame, WRIST_VIEW_KEY: self.frame[::-1], EEF_POS_KEY: np.zeros(3),
                EEF_QUAT_KEY: np.array([0.0, 0.0, 0.0, 1.0]), GRIPPER_QPOS_KEY: np.zeros(2)}

    def seed(self, seed: int) -> None:
        pass

    def reset(self) -> dict[str, Any]:
        return self._obs()

    def set_init_state(self, state: np.ndarray) -> dict[str, Any]:
        self.steps, self.trial = 0, int(state[0])
        return self._obs()

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, dict]:
        self.steps += 1
        done = self.steps >= 10 + 8 and self.trial % 2 == 0  # 10 no-ops, then one chunk of 8
        return self._obs(), 0.0, done, {}

    def close(self) -> None:
        pass


@pytest.fixture()
def task(tmp_path: Path) -> TaskInfo:
    init = tmp_path / "task.pruned_init"
    np.savez(init.with_name(init.name + ".npz"), states=np.arange(50, dtype=np.float64)[:, None].repeat(3, axis=1))
    return TaskInfo("libero_10", 0, "fake_task", "put both the alphabet soup and the tomato sauce in the basket",
                    tmp_path / "task.bddl", init)


def _ablate(study: str, db: Path, task: TaskInfo, created: list[Any], layers: int = 4) -> Any:
    def factory(_: TaskInfo) -> OneQueryEnv:
        created.append(OneQueryEnv())
        return created[-1]

    plan = EvalPlan(suite="libero_10", tasks=(0,), trials=1, max_steps=8)
    with ResultStore(db) as store:
        return run_ablation(study, plan, store, PolicySpec(random_model="tiny", layers=layers), version="test", env_factory=factory,
                            tasks=[task], simulator=SIM)


def test_rows_are_the_papers() -> None:
    comps = study_rows("components", "libero_10")
    assert [r.key for r in comps] == ["full", "u=0.1", "u=0.25", "u=0.3", "u=0.4", "most-similar", "K=3", "K=5",
                                      "top-50", "top-80", "top-110", "top-130"]
    # context-only rows keep exactly the paper's counts (512 - "Pruned")
    for row, kept in zip(comps[1:5], (51, 128, 154, 205), strict=True):
        assert not row.config.use_anchors and row.config.merge_budget is None
        assert len(context_indices(512, row.config.context_ratio)) == kept == row.paper.kept
    assert comps[5].config.use_anchors and not comps[5].config.use_expansion
    assert [r.config.kernel_size for r in comps[6:8]] == [3, 5]
    assert [r.config.merge_budget for r in comps[8:]] == [50, 80, 110, 130]
    assert comps[9].config == TeamConfig.preset("libero_10")  # the paper's highlighted row is the preset
    layer = study_rows("layer", "libero_spatial")
    assert {(r.config.merge_layer, r.config.merge_mode) for r in layer[1:]} == {
        (i, m) for i in (1, 4, 8, 16) for m in ("merge", "prune")}
    tau = study_rows("tau", "libero_object")
    assert [r.config for r in tau[1:]] == [TeamConfig.preset("libero_object", tau=t) for t in (0, 1, 2)]
    assert [r.paper.kept for r in tau[1:]] == [375, 245, 202]
    budget = study_rows("budget", "libero_goal")
    assert [r.config.merge_budget for r in budget[1:]] == [None, 50, 80, 110, 130]
    for study in STUDIES:  # every study starts from the full model, and no two rows are one config
        rows = study_rows(study, "libero_10")
        assert rows[0].config is None
        assert len({json.dumps(r.config.to_dict() if r.config else None) for r in rows}) == len(rows)
    with pytest.raises(ValueError, match="suite must be one of libero_spatial"):
        study_rows("tau", "libero_90")
    with pytest.raises(ValueError, match="study must be one of components, layer, tau, budget"):
        study_rows("heads", "libero_10")


def test_ablate_fills_every_row_and_resumes_without_recomputing(tmp_path: Path, task: TaskInfo) -> None:
    db, created = tmp_path / "ablate.sqlite", []
    first = _ablate("components", db, task, created, layers=2)
    rows = first.results
    assert len(rows) == 12 and [r.ran for r in rows] == [1] * 12 and len({r.run_key for r in rows}) == 12
    assert all(r.episodes == 1 and r.kept_stage1 is not None for r in rows)
    by_key = {r.row.key: r for r in rows}
    assert by_key["full"].kept_stage1 == by_key["full"].kept_stage2 == 512
    assert by_key["full"].flops_percent_7b == pytest.approx(100.0)
    assert [by_key[k].kept_stage1 for k in ("u=0.1", "u=0.25", "u=0.3", "u=0.4")] == [51, 128, 154, 205]
    assert [by_key[f"top-{m}"].kept_stage2 for m in (50, 80, 110, 130)] == [50, 80, 110, 130]
    assert by_key["K=3"].kept_stage1 >= by_key["most-similar"].kept_stage1 >= 128  # expansion only adds
    flops = [by_key[f"top-{m}"].flops_percent_7b for m in (50, 80, 110, 130)]
    assert flops == sorted(flops) and 30 < flops[0] < flops[-1] < 100
    assert first.model_id == "random:tiny:seed=0:layers=2" and first.depth == 2
    assert {r.row.config.merge_layer for r in rows if r.row.config} == {16}  # the paper's index, run at 16 * 2 / 32

    again = _ablate("components", db, task, created, layers=2)
    assert [r.ran for r in again.results] == [0] * 12 and [r.skipped for r in again.results] == [1] * 12
    assert [r.run_key for r in again.results] == [r.run_key for r in rows]
    assert [(r.kept_stage1, r.kept_stage2, r.successes) for r in again.results] == [
        (r.kept_stage1, r.kept_stage2, r.successes) for r in rows]
    with ResultStore(db, readonly=True) as store:  # the store shows each row ran exactly once
        episodes = store.episodes()
        assert len(store.runs()) == 12
    assert len(episodes) == 12 and all(e["attempts"] == 1 and e["status"] == "finished" for e in episodes)
    assert len(created) == 12  # no env was built on the rerun

    files = write_outputs(again, tmp_path / "out", "team-vla ablate --study components ...")
    text = Path(files["markdown"]).read_text()
    assert "random-weight model (random:tiny:seed=0:layers=2): its success rate says nothing" in text
    assert "1 episode(s) per row" in text and "80.1 % / 67.4 ms / 51 tok" in text
    with open(files["csv"]) as f:
        table = list(csv.reader(f))
    assert len(table) == 13 and table[0][4] == "FLOPs % @7B" and table[1][5] == "1/1 (100 %)"
    saved = json.loads(Path(files["json"]).read_text())
    assert [r["run_key"] for r in saved["rows"]] == [r.run_key for r in rows]
    _check_png(Path(files["plot"]))


@pytest.mark.slow  # times the ablation rows at a wide shape; CI's slow pass runs it
def test_ablate_command_writes_its_files_with_latency(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """The CLI on LIBERO's real task list and initial states (the physics replaced by OneQueryEnv)."""
    from team_vla import cli
    from team_vla.eval import libero_env

    monkeypatch.setattr(libero_env, "make_env", lambda task: OneQueryEnv())
    out, db = tmp_path / "out", tmp_path / "a.sqlite"
    argv = ["ablate", "--study", "tau", "--suite", "libero_spatial", "--random-model", "tiny", "--layers", "2",
            "--tasks", "0", "--trials", "1", "--max-steps", "8", "--db", str(db), "--latency", "--latency-config",
            "tiny", "--repeats", "1", "--warmup", "0", "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert '{"ran": 4, "skipped": 0}' in printed and "speed-up @7B" in printed
    stem = out / "ablate_tau_libero_spatial"
    saved = json.loads(stem.with_suffix(".json").read_text())
    assert [r["key"] for r in saved["rows"]] == ["full", "tau=0", "tau=1", "tau=2"]
    assert saved["command"].startswith("team-vla ablate --study tau --suite libero_spatial --random-model tiny")
    full = saved["rows"][0]["latency"]
    assert full["speedup_predict_action"] == 1.0 and full["kept_stage1"] == full["kept_stage2"] == 512
    assert all(r["latency"]["kept_stage2"] <= 50 for r in saved["rows"][1:])  # libero_spatial: M = 50
    assert "tiny (all layers), float32, cpu" in saved["latency_note"]
    assert "| tau=1 |" in stem.with_suffix(".md").read_text() and stem.with_suffix(".csv").is_file()
    _check_png(stem.with_suffix(".png"))
    assert cli.main(argv[:-1] + ["--no-progress"]) == 0  # rerun: everything from the store
    assert '{"ran": 0, "skipped": 4}' in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--study", "heads"], "--study 'heads': expected one of components, layer, tau, budget"),
        (["--study", "tau", "--suite", "libero_90"], "--suite 'libero_90': unknown suite; expected one of"),
        (["--study", "tau", "--trials", "51"], "--trials 51: expected 1..50"),
        (["--study", "tau", "--checkpoint", "/nonexistent/ckpt"], "--checkpoint /nonexistent/ckpt: folder not found"),
        (["--study", "tau", "--layers", "0"], "--layers 0: expected 1..64"),
        (["--study", "tau", "--latency-config", "big"], "--latency-config 'big': expected full or tiny"),
    ],
)
def test_ablate_bad_input_is_one_line_naming_the_flag(extra: list[str], message: str, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    from team_vla import cli

    argv = ["ablate", "--suite", "libero_10", "--out", str(tmp_path / "o")]
    if "--checkpoint" not in extra:
        argv += ["--random-model", "tiny"]
    assert cli.main(argv + extra) == 2
    assert message in capsys.readouterr().err


def test_layer_rows_that_collapse_on_a_shallow_model_are_refused(tmp_path: Path, task: TaskInfo) -> None:
    plan = EvalPlan(suite="libero_10", tasks=(0,), trials=1, max_steps=8)
    with ResultStore(tmp_path / "x.sqlite") as store, pytest.raises(ValueError, match="same configuration on a 2-layer"):
        run_ablation("layer", plan, store, PolicySpec(random_model="tiny", layers=2), env_factory=lambda _: OneQueryEnv(),
                     tasks=[task], simulator=SIM)


def _check_png(path: Path) -> None:
    from PIL import Image

    with Image.open(path) as im:
        assert im.size == (800, 450)
        pixels = np.asarray(im.convert("L"), dtype=np.float64)
    assert pixels.std() > 5 and (pixels < 128).mean() > 0.005  # not blank: axes, points, text
