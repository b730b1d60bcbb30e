"""The quickstart's last part, TEAM's speed-up at the real width, checked at a tiny width:
the lines are printed and their numbers agree with the measurement (no timing is judged)."""

from __future__ import annotations

import statistics
from pathlib import Path

import pytest

from team_vla import cli
from team_vla.cli import quickstart_command as quickstart
from team_vla.bench import width
from team_vla.eval.store import ResultStore, RunSpec

TINY_WIDTH = (64, 4, 128)  # hidden, heads, MLP: the 7B's shape of layer, far smaller
INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"


@pytest.fixture(scope="module")
def measured() -> width.WidthSpeedup:
    return width.measure(148.4, 49.6, INSTRUCTION, layers=2, rounds=2, warmup=0, width=TINY_WIDTH)


def test_the_measurement_runs_full_and_team_at_the_kept_counts(measured: width.WidthSpeedup) -> None:
    r = measured
    assert (r.hidden, r.heads, r.mlp, r.layers) == (*TINY_WIDTH, 2) and r.dtype in ("float32", "bfloat16")
    assert (r.visual_in, r.kept_stage1, r.kept_stage2, r.merge_layer) == (512, 148, 50, 1)  # rounded, layer 16/32
    non_visual = r.full_lengths[0] - 512
    assert r.full_lengths == [non_visual + 512] * 2
    assert r.team_lengths == [non_visual + 148, non_visual + 50]  # stage 1 into layer 0, merged into layer 1
    assert len(r.full_ms) == len(r.team_ms) == len(r.round_ratios) == 2
    assert r.round_ratios == [f / t for f, t in zip(r.full_ms, r.team_ms)]
    assert r.measured == pytest.approx(statistics.median(r.round_ratios))
    decoder_bound = r.full_lengths[0] / r.team_lengths[1]  # no forward can save more than its longest cut
    assert 1.0 < r.ideal < decoder_bound


def test_the_lines_say_what_was_measured(measured: width.WidthSpeedup) -> None:
    lines = width.report_lines(measured, flops_percent_7b=37.2)
    assert len(lines) == 6
    text = "\n".join(lines)
    assert lines[0].startswith("2 decoder layers at width 64 (hidden 64, 4 heads, MLP 128)")
    assert f"full {measured.full_lengths} (512 visual); TEAM {measured.team_lengths} (148 visual kept, 50 after" in text
    assert f"full {statistics.median(measured.full_ms):.1f}, TEAM {statistics.median(measured.team_ms):.1f}" in text
    assert (f"{measured.measured:.2f}x measured (rounds {min(measured.round_ratios):.2f}-"
            f"{max(measured.round_ratios):.2f}x), {measured.ideal:.2f}x FLOPs-ideal") in lines[3]
    assert lines[4].startswith("What it means: ") and "37.2 %" in lines[4]
    assert f"{100 * measured.measured / measured.ideal:.0f} % of what its FLOPs promise" in lines[4]
    assert lines[5].startswith("Why the latency column above is not the speed-up: ")


def test_bf16_only_where_the_cpu_has_it() -> None:
    assert width.choose_dtype("flags\t: fpu avx2 fma")[0] == "float32"
    dtype, why = width.choose_dtype("flags\t: fpu avx2 avx512f avx512_bf16 amx_bf16")
    assert dtype == "bfloat16" and "amx_bf16, avx512_bf16" in why


def test_kept_counts_are_checked() -> None:
    with pytest.raises(ValueError, match="1 <= stage 2 <= stage 1 <= 512"):
        width.kept_config(40, 60, 512, 2)
    with pytest.raises(ValueError, match="layers must be >= 2"):
        width.measure(148, 50, INSTRUCTION, layers=1, width=TINY_WIDTH)


def _store_team_run(db: Path) -> None:
    run = RunSpec("libero_spatial", "team", {"merge_budget": 50, "merge_layer": 1, "context_ratio": 0.1},
                  "random:tiny:seed=0", 40, 7, preset="libero_spatial")
    with ResultStore(db) as store:
        store.ensure_run(run, "0.1.0")
        store.mark_started(run, task_id=0, task_name="task_0", instruction=INSTRUCTION, trial=0, seed=7,
                           version="0.1.0", device="cpu", dtype="float32")
        store.mark_finished(run.key, task_id=0, trial=0, success=False, steps=40, latencies_ms=[5.0, 6.0],
                            kept_stage1=[150.0, 146.0], kept_stage2=[50.0, 50.0])


def test_the_quickstart_ends_with_the_width_lines_from_its_own_team_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    db = tmp_path / "qs.db"
    _store_team_run(db)  # what the quickstart's `eval --method team` stores
    ran: list[list[str]] = []
    monkeypatch.setattr(quickstart, "run_subcommand", lambda argv: ran.append(argv) or 0)  # no LIBERO here
    real_model = width.wide_model
    monkeypatch.setattr(width, "wide_model", lambda layers, w, dtype, seed: real_model(layers, TINY_WIDTH, dtype, seed))
    assert cli.main(["quickstart", "--db", str(db), "--width-rounds", "1", "--no-progress"]) == 0
    assert [a[:3] for a in ran] == [["eval", "--method", "team"], ["eval", "--method", "none"], ["report", "--db", str(db)]]
    out = capsys.readouterr().out.splitlines()
    start = out.index(next(line for line in out if line.startswith("== what TEAM buys at the real width: 2 decoder")))
    tail = out[start + 1:]
    assert len(tail) == 6 and tail[0].startswith("2 decoder layers at width 64")
    assert "(148 visual kept, 50 after the merge before layer 1: the run's mean counts)" in tail[1]  # (150+146)/2


@pytest.mark.parametrize(("flags", "message"), [(("--width-layers", "1"), "--width-layers 1: expected 0 (skip) or 2..8"),
                                                (("--width-rounds", "0"), "--width-rounds 0: expected 1..50")])
def test_bad_width_options_fail_before_anything_runs(
    flags: tuple[str, ...], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["quickstart", "--db", str(tmp_path / "q.db"), *flags]) == cli.EXIT_USAGE
    assert message in capsys.readouterr().err and not (tmp_path / "q.db").exists()
