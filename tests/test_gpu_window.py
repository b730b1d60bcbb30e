"""The GPU window command (benchmarks/gpu_window.sh, issue 27) run here on the CPU with the
tiny config: every step's JSON and the summary; killed half-way (SIGTERM) or given a short
budget, the finished steps' files stay and say how each step ended. The runs take minutes
(six processes, the compiled steps traced by dynamo): marked slow, except the summary's own
check, which reads made-up step files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu_window.sh"
STEPS = ("env", "oft_eager", "oft_graphs", "oft_compile", "pi0", "openvla")


def _env() -> dict[str, str]:
    env = dict(os.environ, PYTHON=sys.executable, REPEATS="2", WARMUP="0", COMPILE_REPEATS="1", OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = str(ROOT / "src")
    return env


def _status(out: Path, step: str) -> str:
    return json.loads((out / f"{step}.json").read_text())["status"]


@pytest.mark.slow
def test_gpu_window_on_the_cpu_writes_every_step_and_the_summary(tmp_path: Path) -> None:
    out = tmp_path / "w"
    run = subprocess.run(["bash", str(SCRIPT), "--device", "cpu", "--config", "tiny", "--out", str(out)],
                         env=_env(), capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    for step in STEPS:
        assert _status(out, step) == "ok", (step, (out / "window.log").read_text()[-3000:])
    eager = json.loads((out / "oft_eager.json").read_text())
    names = [r["config"] for r in eager["rows"]]
    assert names[0] == "full" and "paper_budget_196_M80" in names and sum(n.startswith("preset_") for n in names) == 4
    assert {"random_default", "uniform_default", "fastv_default", "sparsevlm_default", "efficientvla_default",
            "tome_default"} <= set(names)
    for r in eager["rows"]:
        assert r["predict_action_ms"]["n"] == 2 and r["predict_action_ms"]["median"] > 0
        assert r["sdpa_kernels"]  # the kernel each row ran is named
    graphs = json.loads((out / "oft_graphs.json").read_text())["result"]["modes"]["reduce-overhead"]
    assert {"full", "team"} <= set(graphs) and graphs["team"]["compiled_ms"] > 0
    assert json.loads((out / "pi0.json").read_text())["rows"][0]["config"] == "openpi_layout"
    assert "team_libero_goal" in json.loads((out / "openvla.json").read_text())["result"]["rows"]
    summary = (out / "summary.md").read_text()
    for step in STEPS:
        assert f"| {step} | ok" in summary
    assert summary in run.stdout  # the table is printed at the end


@pytest.mark.slow
def test_gpu_window_killed_half_way_keeps_the_finished_steps(tmp_path: Path) -> None:
    out = tmp_path / "w"
    proc = subprocess.Popen(["bash", str(SCRIPT), "--device", "cpu", "--config", "tiny", "--out", str(out)],
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        t0 = time.monotonic()
        while not ((out / "oft_eager.json").is_file() and _status(out, "oft_eager") == "ok"
                   and (out / "oft_graphs.json").is_file()):
            assert proc.poll() is None and time.monotonic() - t0 < 600, "the window ended before it was killed"
            time.sleep(0.2)
        proc.send_signal(signal.SIGTERM)  # half-way: the third step is running
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143
    assert _status(out, "env") == "ok" and _status(out, "oft_eager") == "ok"
    assert len(json.loads((out / "oft_eager.json").read_text())["rows"]) == 12
    assert _status(out, "oft_graphs") in ("terminated", "timeout after 170 s") or _status(out, "oft_graphs").startswith("failed")
    assert not (out / "pi0.json").exists()  # nothing ran after the signal
    summary = (out / "summary.md").read_text()
    assert "| oft_eager | ok" in summary and "| pi0 | missing" in summary


@pytest.mark.slow
def test_gpu_window_with_a_short_budget_skips_what_does_not_fit(tmp_path: Path) -> None:
    """Budgets come from the time left: with 60 s the first steps run and a later one is
    skipped or stopped, each step's file saying which; the window ends inside its budget."""
    out = tmp_path / "w"
    t0 = time.monotonic()
    run = subprocess.run(["bash", str(SCRIPT), "--device", "cpu", "--config", "tiny", "--out", str(out), "--budget", "60"],
                         env=_env(), capture_output=True, text=True, timeout=300)
    wall = time.monotonic() - t0
    assert run.returncode == 0, run.stdout[-2000:]
    assert _status(out, "env") == "ok"
    statuses = {s: _status(out, s) for s in STEPS}
    assert any(v.startswith(("skipped", "timeout", "terminated")) for v in statuses.values()), statuses
    assert wall < 60 + 10 + 15, wall  # the budget, one step's kill grace, the python start of the summary
    assert (out / "summary.md").is_file()


def test_gpu_window_summary_reads_what_the_steps_left(tmp_path: Path) -> None:
    """The summary and the shell's end-of-step marks on made-up step files (no model runs)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import gpu_window

    ms = {"median": 10.0, "min": 9.0, "max": 12.0, "p10": 9.0, "p90": 12.0, "n": 2, "samples": [9.0, 12.0]}
    (tmp_path / "env.json").write_text(json.dumps({"status": "ok", "elapsed_s": 1.0, "versions": {"torch": "2.11.0"}}))
    (tmp_path / "oft_eager.json").write_text(json.dumps({"status": "running", "elapsed_s": 5.0, "rows": [
        {"config": "full", "predict_action_ms": ms, "speedup_vs_full": {"median": 1.0}, "sdpa_kernels": ["flash"]}]}))
    assert gpu_window.main(["mark", "--out", str(tmp_path), "--mark-step", "oft_eager", "--status", "timeout after 9 s"]) == 0
    assert gpu_window.main(["mark", "--out", str(tmp_path), "--mark-step", "env", "--status", "failed (exit 1)"]) == 0
    assert gpu_window.main(["summary", "--out", str(tmp_path)]) == 0
    summary = (tmp_path / "summary.md").read_text()
    assert "| env | ok (1 s)" in summary  # a step's own end is kept
    assert "| oft_eager | timeout after 9 s (5 s) | full | 10.0 [9.0-12.0] | 1.00x | flash |" in summary
    assert "| pi0 | missing" in summary
