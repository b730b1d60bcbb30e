"""The consecutive-query mode of the methods benchmark end to end on the tiny model, from a
saved episode file (every env step's frames of a still scene: the real run renders them from
LIBERO): the rollout's schedule (SpecPrune's re-plan moves its next query) and every executed
step's frames handed to the method that keeps them."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "methods_speedup.py"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_consecutive_mode_reports_per_query_speedup_flops_and_held_state(tmp_path: Path, capsys) -> None:
    rng = np.random.default_rng(0)
    still = np.kron(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), np.ones((16, 16, 1), np.uint8))
    n = 3
    steps = 8 * n
    frames = tmp_path / "steps.npz"
    np.savez(frames, agent=np.stack([still] * steps), wrist=np.stack([still] * steps),
             proprio=np.zeros((steps, 8)), actions=np.zeros((steps, 7)), instruction=np.array("open the top drawer"))
    spec = importlib.util.spec_from_file_location("methods_speedup", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "t.json"
    module.main(["--config", "tiny", "--layers", "4", "--dtype", "float32", "--consecutive", str(n),
                 "--frames", str(frames), "--json", str(out)])
    saved = json.loads(out.read_text())
    rows = {r["config"]: r for r in saved["rows"]}
    assert list(rows) == ["full", "team_paper_budget_196_M80", "vla_cache_default", "specprune_default",
                          "specprune_dynamic"]
    assert saved["queries"] == n and saved["stride_env_steps"] == 8 and saved["layers"] == 4
    full, cache, spec_ = rows["full"], rows["vla_cache_default"], rows["specprune_default"]
    assert full["speedup_per_query"] == [1.0] * n and full["flops_percent_per_query"] == [100.0] * n
    assert full["state_bytes_max"] == 0
    # VLA-Cache: the first query is full (plus its side softmax), later ones reuse the still scene's cache
    assert [i["fresh"] for i in cache["info_per_query"]] == [True, False, False]
    assert cache["flops_percent_first"] > 100.0 > cache["flops_percent_steady"]
    assert cache["state_bytes_max"] > 0 and len(cache["predict_action_ms"]) == n
    assert full["env_step_per_query"] == [0, 8, 16] and full["executed_per_query"] == [8, 8, 8]
    assert full["step_frames_ms_per_query"] == [0.0] * n  # no method asks for them
    # SpecPrune at its defaults: every query of a still scene prunes (the first against itself);
    # the first zero action enters precise mode with 7 actions queued: the code re-plans after
    # one step, so its second query runs at env step 1; precise mode then stays (no re-plan)
    assert [i["mode"] for i in spec_["info_per_query"]] == ["coarse", "precise", "precise"]
    assert spec_["env_step_per_query"] == [0, 1, 9] and spec_["executed_per_query"] == [1, 8, 8]
    assert spec_["options"]["reference"] == "step" and spec_["options"]["replan"] is True
    # the reference: no step frame before query 2 (the frame 1 step back is query 1's own), then
    # steps 2..8 handed over; after 8 steps of zero motion, the code's prev_T gives 5 steps back
    backs = [i["reference_steps_back"] for i in spec_["info_per_query"]]
    assert backs[0] == 0 and spec_["step_frames_ms_per_query"][0] == 0.0
    assert spec_["step_frames_ms_per_query"][1] > 0.0 and spec_["info_per_query"][2]["steps_since_query"] == 8
    assert backs[2] == spec_["info_per_query"][2]["reference_prev_t"] - 1
    assert all(v[-1] < 512 for v in spec_["visual_tokens_per_layer_per_query"])
    assert spec_["flops_percent_steady"] < 100.0 and spec_["state_bytes_max"] > 2 * 3 * 224 * 224
    dyn = rows["specprune_dynamic"]  # its dynamic stage cuts more, after its (fitted) layers
    assert dyn["options"]["dynamic"] is True and dyn["env_step_per_query"] == [0, 1, 9]
    assert sum(dyn["visual_tokens_per_layer_per_query"][2]) < sum(spec_["visual_tokens_per_layer_per_query"][2])
    for r in rows.values():
        assert r["speedup_first"] > 0 and r["speedup_steady"] > 0 and r["own_percent_steady"] >= 0
    assert "x steady" in capsys.readouterr().out
