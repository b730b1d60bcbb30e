"""`team-vla bench`, its model choice (native bf16 or the labelled fallback), CUDA-event
timing, the 7B FLOPs projection, and the report's FLOPs column. Speed is never asserted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from team_vla.bench import harness
from team_vla.flops.oft import oft_analytic_flops, team_method_flops, token_counts
from team_vla.bench.hardware import has_native_bf16, plan_model
from team_vla.flops.projection import (
    flops_percent_7b, prompt_tokens, run_depth_of, seven_b_model, visual_schedule,
)

REPO = Path(__file__).resolve().parents[1]
X86_AMX = "processor\t: 0\nflags\t\t: fpu sse avx2 avx512f amx_bf16 amx_tile avx512_bf16\n"
X86_OLD = "processor\t: 0\nflags\t\t: fpu sse avx2 avx512f\n"
ARM_BF16 = "processor\t: 0\nFeatures\t: fp asimd sve bf16 i8mm\n"


def test_bench_configs_are_the_full_model_the_team_presets_and_each_method() -> None:
    from team_vla.bench.harness import select_specs
    from team_vla.config import TeamConfig

    every = select_specs(None)
    assert list(every) == ["full", "paper_budget_196_M80", "preset_libero_spatial", "preset_libero_object",
                           "preset_libero_goal", "preset_libero_10", "random_default", "uniform_default",
                           "fastv_default", "sparsevlm_default", "efficientvla_default", "tome_default"]
    assert every["preset_libero_goal"] == TeamConfig.preset("libero_goal") and every["full"] is None
    assert list(select_specs(["tome"])) == ["full", "tome_default"]
    with pytest.raises(ValueError, match="unknown method 'vla-cache'"):
        select_specs(["vla-cache"])


def test_native_bf16_detection_reads_the_cpu_flags() -> None:
    assert has_native_bf16(X86_AMX) and has_native_bf16(ARM_BF16)
    assert not has_native_bf16(X86_OLD) and not has_native_bf16("")


def test_model_plan_runs_the_7b_natively_or_the_labelled_fallback() -> None:
    native = plan_model("full", "cpu", native_bf16=True, memory_bytes=24 * 2**30)
    assert (native.dtype, native.layers, native.fallback) == ("bfloat16", None, False)
    slow = plan_model("full", "cpu", native_bf16=False, memory_bytes=24 * 2**30)
    assert (slow.dtype, slow.layers, slow.fallback) == ("float32", 4, True)
    assert "no native bfloat16" in slow.reason and "[FALLBACK]" in slow.label and "4 layers, truncated" in slow.label
    small = plan_model("full", "cpu", "float32", native_bf16=True, memory_bytes=24 * 2**30)
    assert small.fallback and "float32 7B needs" in small.reason
    big = plan_model("full", "cpu", "float32", native_bf16=False, memory_bytes=64 * 2**30)
    assert (big.dtype, big.layers, big.fallback) == ("float32", None, False)
    gpu = plan_model("full", "cuda", native_bf16=False)
    assert (gpu.dtype, gpu.layers, gpu.fallback) == ("bfloat16", None, False)
    assert plan_model("tiny", "cpu", native_bf16=False).dtype == "float32"
    cut = plan_model("full", "cpu", native_bf16=True, memory_bytes=24 * 2**30, truncate_layers=4)
    assert (cut.dtype, cut.layers, cut.fallback) == ("bfloat16", 4, True) and "truncated on request" in cut.reason
    assert plan_model("full", "cpu", native_bf16=False, memory_bytes=24 * 2**30, truncate_layers=8).layers == 4
    with pytest.raises(ValueError, match="config must be 'full' or 'tiny'"):
        plan_model("huge", "cpu")


class FakeEvent:
    """A stand-in for torch.cuda.Event: records the call order, 'elapses' 7.5 ms."""

    log: list[str] = []

    def __init__(self, enable_timing: bool = False) -> None:
        assert enable_timing
        self.id = len([e for e in self.log if e == "new"])
        self.log.append("new")

    def record(self) -> None:
        self.log.append(f"record{self.id}")

    def synchronize(self) -> None:
        self.log.append(f"sync{self.id}")

    def elapsed_time(self, end: "FakeEvent") -> float:
        self.log.append(f"elapsed{self.id}->{end.id}")
        return 7.5


def test_cuda_event_timer_records_around_the_call_and_reads_after_sync() -> None:
    import torch

    FakeEvent.log = []
    timer = harness.CudaEventTimer(torch.device("cuda"), event_factory=FakeEvent)
    ms = timer.time_ms(lambda: FakeEvent.log.append("call"))
    assert ms == 7.5
    assert FakeEvent.log == ["new", "new", "record0", "call", "record1", "sync1", "elapsed0->1"]
    assert isinstance(harness.make_timer(torch.device("cpu")), harness.WallTimer)
    assert isinstance(harness.make_timer(torch.device("cuda")), harness.CudaEventTimer)


def test_interleaved_rounds_time_every_config_with_the_given_timer() -> None:
    """The bench's loop with the CUDA-event timer (stand-in events) on a tiny model."""
    import torch

    FakeEvent.log = []
    model = harness.build_model(plan_model("tiny", "cpu"))
    specs = harness.fit_specs({"full": None, "paper": harness.team_configs()["paper_budget_196_M80"]}, 2)
    timer = harness.CudaEventTimer(torch.device("cuda"), event_factory=FakeEvent)
    out = harness.interleaved(model, specs, repeats=2, warmup=1, frames=harness.make_inputs(0)[0],
                              proprio=harness.make_inputs(0)[1], timer=timer)
    assert out["full"].total == out["paper"].total == [7.5, 7.5]  # warm-up discarded
    assert len(FakeEvent.log) == 2 * 3 * 6 and harness.paired_ratio(out["full"].total, out["paper"].total) == 1.0
    assert out["paper"].stats.resolve().visual_after_stage2 == [80] and model.compressor.name == "none"
    with pytest.raises(ValueError, match="needs the full model"):
        harness.interleaved(model, {"paper": specs["paper"]}, 1, 0, None, None)


@pytest.mark.slow  # the whole GPU script on the CPU; CI's slow pass runs it
def test_gpu_bench_script_runs_its_code_path_on_cpu(tmp_path: Path) -> None:
    out = tmp_path / "gpu"
    env = {**os.environ, "DEVICE": "cpu", "CONFIG": "tiny", "REPEATS": "1", "WARMUP": "0", "METHODS": "fastv",
           "FLOPS_REPORT": "0", "PYTHON": sys.executable, "COMPILE_MODES": "default", "COMPILE_BACKEND": "eager",
           "COMPILE_REPEATS": "1"}
    proc = subprocess.run(["bash", str(REPO / "benchmarks" / "gpu_bench.sh"), str(out)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert {"bench.md", "bench.json", "figure5_final_tokens.png", "speedup_vs_flops.png", "gpu.txt",
            "compiled.json"} <= {p.name for p in out.iterdir()}
    compiled = json.loads((out / "compiled.json").read_text())["modes"]["default"]
    check = compiled["sync_check_team"]  # the CPU stand-in of set_sync_debug_mode("error")
    assert check["graph_calls"] >= 4 and check["reads_inside_graphs"] == 0 and check["reads_outside_graphs"] <= 2
    assert compiled["team"]["steady_recompiles"] == 0 and compiled["full"]["compiled_ms"] > 0
    result = json.loads((out / "bench.json").read_text())
    rows = result["rows"]
    assert [r["config"] for r in rows] == ["full", "fastv_default"]
    assert result["command"].startswith("team-vla bench --config tiny --device cpu --methods fastv")
    assert rows[0]["flops_percent_7b"] == 100.0 and rows[0]["final_visual_tokens"] == 512
    assert rows[1]["flops_percent_7b"] == pytest.approx(65.5, abs=0.1)  # docs/history.md, FastV default, same trace
    assert rows[0]["speedup_predict_action"] == 1.0 and len(rows[1]["predict_action_ms"]["samples"]) == 1
    env = result["env"]
    assert env["timer"] == "wall clock (perf_counter)" and env["threads"] >= 1 and "torch" in env and "team_vla" in env
    text = (out / "bench.md").read_text()
    assert "| fastv_default | 512x4 256x28 | 256 | 65.5 |" in text and "32-layer tiny-width probe" in text
    assert rows[1]["final_visual_tokens"] == 256 and rows[1]["visual_tokens_per_layer"] == [512] * 4 + [256] * 28
    assert rows[1]["timed_model_visual_tokens_per_layer"] == [512, 256]  # the 2-layer tiny model that was timed
    _check_png(out / "figure5_final_tokens.png")
    _check_png(out / "speedup_vs_flops.png")


def test_the_speedup_figure_draws_a_stored_run_beside_the_flops_ideal_curve(tmp_path: Path) -> None:
    """docs/bench-7b/bench.json (the full-depth bf16 run): one point per row at (its FLOPs %,
    its measured speed-up), and the ideal curve is 100 / FLOPs % (42.6 % -> 2.35x)."""
    from team_vla.bench.command import draw_speedup, speedup_points
    from team_vla.bench.output import ideal_speedup

    result = json.loads((REPO / "docs" / "bench-7b" / "bench.json").read_text())
    points = speedup_points(result)
    assert [p["label"] for p in points] == [r["config"] for r in result["rows"]]
    paper = next(p for p in points if p["label"].startswith("paper_budget"))
    assert (paper["method"], paper["flops_percent"]) == ("team", pytest.approx(42.6, abs=0.05))
    assert paper["speedup"] == next(r["speedup_predict_action"] for r in result["rows"] if r["config"] == paper["label"])
    assert ideal_speedup(100.0) == 1.0 and ideal_speedup(42.6) == pytest.approx(100 / 42.6)
    with pytest.raises(ValueError, match="flops_percent must be > 0"):
        ideal_speedup(0.0)
    draw_speedup(result, tmp_path / "s.png")
    _check_png(tmp_path / "s.png")


def test_schedule_moves_the_cut_layer_to_the_7b_depth() -> None:
    team = visual_schedule("team", {"merge_layer": 1, "merge_budget": 80}, 196, 80, run_depth=2)
    assert team == [196] * 16 + [80] * 16
    assert visual_schedule("team", {"merge_layer": 16, "merge_budget": None}, 300, 300, 32) == [300] * 32
    fastv = visual_schedule("fastv", {"score_layer": 3}, 512, 256, 32)
    assert fastv == [512] * 4 + [256] * 28
    eff = visual_schedule("efficientvla", {"score_layer": 2, "skip_layers": [30, 31]}, 512, 112, 32)
    assert eff[:3] == [512] * 3 and eff[3:30] == [112] * 27 and eff[30:] == [-1, -1]
    assert visual_schedule("uniform", {"keep": 196}, 196, 196, 2) == [196] * 32
    assert visual_schedule("tome", {"r": 13}, 512, 100, 32) is None  # progressive: no number
    assert visual_schedule("sparsevlm", {}, 512, 100, 32) is None
    assert visual_schedule("team", {"merge_budget": 80}, 196, 80, 32) is None  # no layer stored: no number


def test_projection_equals_the_closed_form_schedule() -> None:
    instruction = "put both the alphabet soup and the tomato sauce in the basket"
    prompt, instr = prompt_tokens(instruction)
    model = seven_b_model()
    full_len = 1 + 512 + 1 + prompt + 56 + 1
    full = oft_analytic_flops(model, [full_len] * 32).total
    team = oft_analytic_flops(model, token_counts(full_len, 512, 196, 80, 16, 32))
    team.method = team_method_flops(instr, 512, 196, 80, instr + 56, 4096)
    got = flops_percent_7b("team", {"merge_layer": 1, "merge_budget": 80}, 196.0, 80.0, 2, [instruction])
    assert got == pytest.approx(100 * team.total / full, rel=1e-12)
    assert flops_percent_7b("none", {}, 512.0, 512.0, 2, [instruction]) == pytest.approx(100.0)
    assert flops_percent_7b("team", {}, None, None, 2, [instruction]) is None
    assert run_depth_of("random:tiny:seed=0") == 2 and run_depth_of("random:tiny:seed=0:layers=32") == 32
    assert run_depth_of("ckpt@0123456789ab") == 32 and run_depth_of("random:pi0-tiny:seed=0[openpi-libero]") is None


def test_report_shows_what_the_kept_tokens_cost_at_7b(tmp_path: Path) -> None:
    from team_vla.eval.report import format_report, summarize
    from team_vla.eval.store import ResultStore, RunSpec

    db = tmp_path / "r.sqlite"
    with ResultStore(db) as store:
        for method, config, kept in (("team", {"merge_layer": 1, "merge_budget": 80}, (196.0, 80.0)),
                                     ("none", {}, (512.0, 512.0)), ("tome", {"r": 13}, (512.0, 499.0))):
            run = RunSpec("libero_10", method, config, "random:tiny:seed=0", 8, 7)
            store.ensure_run(run, "test")
            store.mark_started(run, task_id=0, task_name="t", instruction="put the bowl on the plate", trial=0,
                               seed=1, version="test")
            store.mark_finished(run.key, task_id=0, trial=0, success=False, steps=8, latencies_ms=[5.0],
                                kept_stage1=[kept[0]], kept_stage2=[kept[1]])
    with ResultStore(db, readonly=True) as store:
        summary = summarize(store)
    by_method = {r["method"]: r for r in summary["runs"]}
    expected = flops_percent_7b("team", {"merge_layer": 1, "merge_budget": 80}, 196, 80, 2, ["put the bowl on the plate"])
    assert by_method["team"]["flops_percent_7b"] == pytest.approx(expected) and 35 < expected < 50
    assert by_method["none"]["flops_percent_7b"] == pytest.approx(100.0)
    assert by_method["tome"]["flops_percent_7b"] is None
    text = format_report(summary)
    assert f"FLOPs at the real 7B shape for these kept tokens: {expected:.1f} % of the full model" in text
    assert "FLOPs %" in text and "100.0" in text


def _check_png(path: Path) -> None:
    from PIL import Image

    with Image.open(path) as im:
        assert im.size == (800, 450)
        pixels = np.asarray(im.convert("L"), dtype=np.float64)
    assert pixels.std() > 5 and (pixels < 128).mean() > 0.005  # not blank: bars, axes, text
