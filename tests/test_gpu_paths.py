"""The CUDA-only code paths, checked on the CPU (issue 27): the stage timer's CUDA events
(recorded, never waited for inside the forward), the CUDA-graph step mark for every mode whose
inductor options capture CUDA graphs, and pi0's Euler loop (openpi's float32 times, no device
read)."""

from __future__ import annotations

import types

import pytest
import torch

from team_vla.bench.host_reads import counting_reads
from team_vla.compress.base import CompressionStats, Timer
from team_vla.graphs import graphs
from team_vla.models.pi0.model import euler_sample


class FakeEvent:
    """A CUDA event stand-in: records when recorded, says how far apart two are."""

    clock = 0.0
    synced: list["FakeEvent"] = []

    def __init__(self, enable_timing: bool = False) -> None:
        assert enable_timing
        self.at: float | None = None

    def record(self) -> None:
        FakeEvent.clock += 1.5
        self.at = FakeEvent.clock

    def synchronize(self) -> None:
        FakeEvent.synced.append(self)

    def elapsed_time(self, end: "FakeEvent") -> float:
        assert self.at is not None and end.at is not None and FakeEvent.synced, "read before a wait"
        return end.at - self.at


def test_cuda_stage_timer_records_events_and_waits_once_after_the_forward(monkeypatch) -> None:
    def no_sync(*_: object) -> None:
        raise AssertionError("the timer synchronised the device")

    monkeypatch.setattr(torch.cuda, "Event", FakeEvent)
    monkeypatch.setattr(torch.cuda, "synchronize", no_sync)
    FakeEvent.synced = []
    cuda = torch.device("cuda")
    timing, method = CompressionStats(), CompressionStats()
    for key, stats in (("vision", timing), ("method.select", method), ("backbone", timing), ("method.select", method)):
        with Timer(stats, key, cuda):
            pass
    assert FakeEvent.synced == []  # nothing waited for during the "forward"
    method.take_timings(timing)  # the model's merge keeps them pending
    assert FakeEvent.synced == []
    assert method.timings_ms == {}  # a plain field: the events wait for resolve()
    got = method.resolve().timings_ms  # after the forward: one wait, for the last event
    assert len(FakeEvent.synced) == 1
    assert got == {"method.select": 3.0, "vision": 1.5, "backbone": 1.5}  # each pair 1.5 apart, repeats summed
    assert method.as_dict()["timings_ms"] == got and len(FakeEvent.synced) == 1


def test_cpu_stage_timer_is_wall_clock() -> None:
    stats = CompressionStats()
    with Timer(stats, "head", torch.device("cpu")):
        sum(range(10000))
    assert stats.timings_ms["head"] > 0


@pytest.mark.parametrize("mode,cudagraphs", [("default", False), ("reduce-overhead", True), ("max-autotune", True)])
def test_every_cuda_graph_mode_marks_a_new_step(monkeypatch, mode: str, cudagraphs: bool) -> None:
    """max-autotune captures CUDA graphs too (torch._inductor.list_mode_options): each
    forward must tell cudagraph trees a new step starts, or the last outputs are overwritten."""
    import torch._inductor

    assert graphs.mode_uses_cudagraphs(mode) is cudagraphs
    assert cudagraphs == bool(torch._inductor.list_mode_options(mode).get("triton.cudagraphs"))
    marks: list[int] = []
    monkeypatch.setattr(torch.compiler, "cudagraph_mark_step_begin", lambda: marks.append(1))
    g = graphs.ModelGraphs.__new__(graphs.ModelGraphs)
    g.mode, g.backend = mode, "inductor"
    g.begin_forward()
    assert marks == ([1] if cudagraphs else [])
    g.backend = "eager"  # dynamo's test backends capture nothing
    g.begin_forward()
    assert len(marks) == (1 if cudagraphs else 0)


def _openpi_loop(velocity, noise: torch.Tensor, num_steps: int) -> tuple[torch.Tensor, list[float]]:
    """The loop as openpi writes it (and as euler_sample did): device scalars, a device read per step."""
    dt = torch.tensor(-1.0 / num_steps, dtype=torch.float32)
    t = torch.tensor(1.0, dtype=torch.float32)
    x, seen = noise, []
    while t >= -dt / 2:
        seen.append(float(t))
        x = x + dt * velocity(x, t.expand(noise.shape[0]))
        t = t + dt
    return x, seen


@pytest.mark.parametrize("steps", [1, 3, 10, 7, 50])
def test_euler_loop_takes_openpis_float32_times_without_reading_the_device(steps: int) -> None:
    noise = torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(steps))
    seen: list[list[float]] = []

    def velocity(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        seen.append(t.tolist())
        return torch.sin(x * 3) * t[:, None, None] + 0.1

    want, want_times = _openpi_loop(velocity, noise, steps)
    seen.clear()
    with counting_reads() as reads:
        got = euler_sample(lambda x, t: velocity(x, t), noise, steps)
    assert reads["__bool__"] == reads["item"] == 0  # the loop condition reads nothing
    assert [s[0] for s in seen] == want_times and len(want_times) == steps
    assert torch.equal(got, want)  # bit for bit


@pytest.mark.parametrize("device,layers,dtype", [("cuda", None, torch.bfloat16), ("cpu", 4, torch.float32)])
def test_openvla_bench_runs_the_whole_7b_on_a_gpu(monkeypatch, tmp_path, device: str, layers, dtype) -> None:
    """``team-vla bench --model openvla``: every layer in bfloat16 on a GPU (None = the config's
    32), the labelled 4-layer float32 width on a CPU."""
    from team_vla.bench import openvla_bench
    from team_vla.cli import bench_command

    seen: dict = {}

    def fake(**kwargs):
        seen.update(kwargs)
        return {"rows": {}}

    monkeypatch.setattr(openvla_bench, "run_openvla_bench", fake)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    args = types.SimpleNamespace(config="full", dtype=None, repeats=1, warmup=0, fallback_layers=None,
                                 truncate_layers=None, device=device, methods=None, model="openvla", compile=None,
                                 queries=None, frames=None, no_ladder_warmup=False, buckets=None, out=str(tmp_path))
    assert bench_command.cmd_bench(args) == 0
    assert seen["layers"] == layers and seen["dtype"] == dtype and seen["device"] == device


def test_without_simplejpeg_the_model_runs_and_the_jpeg_round_trip_says_what_is_missing(monkeypatch) -> None:
    """The GPU image has no simplejpeg: importing and running the model must not need it;
    only the LIBERO JPEG round trip does (no exact decoder replaces it), and says so."""
    import sys

    import numpy as np

    from team_vla.models.prismatic import image

    from methods_helpers import batch_inputs, small_model

    model = small_model(1)
    inputs = batch_inputs(model, 1)  # the processor's LIBERO frames (their JPEG step) made here
    monkeypatch.setitem(sys.modules, "simplejpeg", None)  # `import simplejpeg` raises ImportError
    with pytest.raises(ImportError, match=r"simplejpeg.*team-vla\[jpeg\]"):
        image.jpeg_roundtrip(np.zeros((8, 8, 3), np.uint8))
    out = model.forward_tokens(**inputs)
    assert out.normalized_actions.shape == (1, 8, 7)


def test_team_vla_bench_reports_every_round_as_it_goes() -> None:
    """``team-vla bench`` hands each timed round's samples to ``progress`` (the command writes
    them to bench.json at once), so a run cut short leaves the rounds it finished."""
    from team_vla.bench.command import run_bench

    partials: list[dict] = []
    result = run_bench(config="tiny", methods=["uniform"], repeats=2, warmup=0, progress=partials.append)
    assert [p["rounds_done"] for p in partials] == [1, 2] and all(p["partial"] for p in partials)
    assert [[len(r["predict_action_ms"]["samples"]) for r in p["rows"]] for p in partials] == [[1, 1], [2, 2]]
    assert [r["config"] for r in partials[-1]["rows"]] == [r["config"] for r in result["rows"]]
