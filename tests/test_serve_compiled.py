"""``team-vla serve --compile``: the server warms its graphs up before it listens, names the
mode in ``/info``, and answers what an eager server answers (float32 tolerance).

In the default run: the serving path in this process (``build_policy`` with ``compile``, the
Engine and Batcher the app runs on, the same prepared requests to both). Slow: two real
server processes, one compiled and one eager, asked the same requests over HTTP.
"""

from __future__ import annotations

import json
from typing import Any

import json_numpy
import numpy as np
import pytest

from team_vla.serve.engine import Batcher, Engine, Sessions
from team_vla.serve.prepare import Preparer
from team_vla.families import PolicySpec, build_policy
from team_vla.serve.server import ServeOptions, server_info

KEY = "libero_spatial_no_noops"
#: served vs in-process float32 actions: another batch or compile reorders sums (tests/bounds.py gives
#: under 1e-5 relative for the tiny model's depth), atol on O(1) actions
TOL = dict(rtol=1e-5, atol=1e-5)
#: a short ladder (two widths: each cold inductor compile of a layer run takes seconds here);
#: the tiny model's TEAM sequences fit the first, its full prompt the second
LADDER = (256, 768)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _raw(seed: int) -> dict[str, Any]:
    """A raw LIBERO-like observation; instructions of different lengths (other prompt buckets)."""
    rng = np.random.default_rng(seed)
    words = " and then".join([" put the bowl on the plate"] * (1 + seed % 3))
    return {"full_image": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
            "wrist_image": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
            "state": rng.normal(size=8), "instruction": words.strip()}


def _answers(policy: Any, opts: ServeOptions, observations: list[dict[str, Any]], episodes: list[str]) -> list[Any]:
    """The answers the server's batcher gives these requests (submitted together: batched)."""
    sessions = Sessions(policy.model.compressor, opts.max_episodes, opts.state_bytes, opts.state_ttl_s)
    engine = Engine(policy.model, policy.unnorm_key, sessions)
    prepare = Preparer(policy.model, "raw", opts.max_prompt_tokens)
    batcher = Batcher(engine, max_batch=opts.max_batch, max_wait_s=0.2)
    bodies = [json.dumps({**json.loads(json_numpy.dumps(o)), "episode": e, "reset": True}).encode()
              for o, e in zip(observations, episodes)]
    futures = [batcher.submit(prepare(b)) for b in bodies]
    batcher.start()
    try:
        return [f.result(timeout=300) for f in futures]
    finally:
        batcher.stop()


def check_compiled_server_answers_as_eager() -> None:
    """Start-up as ``team-vla serve --compile default --buckets 256,768`` does it (build_policy:
    build, compile, warm up, logging each graph and the time), then the same requests through
    the server's batcher to it and to an eager server's."""
    said: list[str] = []
    compiled_opts = eager_opts = ServeOptions(max_batch=1)
    compiled = build_policy(PolicySpec(random_model="tiny", method="team", compile="default", buckets=LADDER),
                            said.append)
    eager = build_policy(PolicySpec(random_model="tiny", method="team"))
    assert compiled.model.compile_mode == "default" and eager.model.compile_mode is None
    assert compiled.model.buckets == LADDER and eager.model.buckets is None
    warm = compiled.warmup
    assert warm is not None and warm["graphs"] >= 1 and warm["seconds"] > 0 and warm["widths"] == list(LADDER)
    assert any("warmed up" in s and f"{warm['seconds']:.1f} s" in s for s in said), said  # progress and time logged
    assert sum(s.startswith("compile default: layers") for s in said) == 2 * len(LADDER), said  # 2 runs x 2 widths
    info = server_info(compiled, Engine(compiled.model, compiled.unnorm_key), compiled_opts)
    assert info["compile"] == "default" and info["compile_warmup"]["graphs"] == warm["graphs"]
    assert info["model_id"] == eager.info.model_id + "[compile=default]"

    from team_vla.graphs import compile_counters

    observations = [_raw(i) for i in range(3)]
    before = compile_counters()
    got = _answers(compiled, compiled_opts, observations, ["a", "b", "c"])
    after = compile_counters()
    assert after["recompiles"] == before["recompiles"] and after["frames"] == before["frames"]  # warmed up
    assert {m[2] for m in compiled.model._graphs.met} <= set(LADDER)
    want = _answers(eager, eager_opts, observations, ["a", "b", "c"])
    for g, w in zip(got, want):
        np.testing.assert_allclose(g.actions, w.actions, **TOL)
        assert g.kept_stage1 == w.kept_stage1 and g.kept_stage2 == w.kept_stage2


def test_a_compiled_server_warms_up_then_answers_as_the_eager_one_traced(monkeypatch: pytest.MonkeyPatch) -> None:
    """The serving path with the graphs traced by dynamo and AOTAutograd but not code-generated
    (``backend="aot_eager"``: the inductor run below costs ~100 s on a cold cache here)."""
    import functools

    import team_vla
    from team_vla.graphs import compile as compile_model

    monkeypatch.setattr(team_vla, "compile", functools.partial(compile_model, backend="aot_eager"))
    check_compiled_server_answers_as_eager()


@pytest.mark.slow
def test_a_compiled_server_warms_up_then_answers_as_the_eager_one_inductor() -> None:
    check_compiled_server_answers_as_eager()


@pytest.mark.slow
def test_compiled_and_eager_server_processes_answer_alike() -> None:
    from team_vla.serve import PolicyClient
    from team_vla.serve.process import ServerProcess

    observations = [_raw(10 + i) for i in range(3)]
    answers: dict[str, list[np.ndarray]] = {}
    for name, extra in (("compiled", ["--compile", "default"]), ("eager", [])):
        proc = ServerProcess("--random-model", "tiny", "--image-mode", "raw", "--max-batch", "1", *extra,
                             *(["--buckets", ",".join(map(str, LADDER))] if extra else []))
        try:
            client = PolicyClient(proc.url, timeout=300)
            info = client.info()
            assert info["compile"] == (None if name == "eager" else "default")
            answers[name] = [client.act([o["full_image"], o["wrist_image"]], o["instruction"], o["state"])
                             for o in observations]
        finally:
            assert proc.terminate() == 0
        err = "".join(proc.stderr)
        if name == "compiled":
            # warmed up before it listened (the banner after the warm-up names the mode)
            assert "compile default: warmed up" in err and err.index("warmed up") < err.index("compiled (default)"), err
        assert "Traceback" not in err
    for c, e in zip(answers["compiled"], answers["eager"]):
        np.testing.assert_allclose(c, e, **TOL)


@pytest.mark.slow  # a regression test of dynamo's recompile limit (6-14 s); the warm-up itself is checked above
def test_a_warm_up_over_a_ladder_of_more_than_eight_widths_compiles_every_width() -> None:
    """dynamo keeps at most ``recompile_limit`` (8 by default) entries per code object; the
    ladder's widths are more (~29 by default), and under ``fullgraph=True`` the 9th failed."""
    import team_vla
    from team_vla.families import PolicySpec, build_policy

    model = build_policy(PolicySpec(suite="libero_spatial", random_model="tiny", method="team")).model
    ladder = tuple(range(64, 64 * 11, 64))  # 10 widths
    team_vla.compile(model, "default", buckets=ladder, backend="eager")
    report = model.warmup()
    assert report["widths"] == list(ladder) and report["graphs"] >= 2 * len(ladder)  # both TEAM runs at every width
