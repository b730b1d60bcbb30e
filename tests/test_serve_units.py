"""The server's parts without a server: wire format, per-row compression, batching, CLI checks."""

from __future__ import annotations

import dataclasses
import json
import threading
from typing import Any

import json_numpy
import numpy as np
import pytest
import torch

import team_vla
from team_vla import cli
from team_vla.compress.base import Compressor, SequenceState
from team_vla.compress.layout import Role
from team_vla.eval.policy import fit_to_depth
from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT
from team_vla.serve import wire
from team_vla.serve.engine import Batcher, Engine
from team_vla.serve.prepare import Prepared, Preparer
from team_vla.compress.wrappers.rows import RowwiseCompressor, join_rows, split_rows
from team_vla.serve.wire import RequestError, parse_request

KEY = "libero_spatial_no_noops"
#: served vs in-process float32 actions: another batch or compile reorders sums (tests/bounds.py gives
#: under 1e-5 relative for the tiny model's depth), atol on O(1) actions
TOL = dict(rtol=1e-5, atol=1e-5)


def _obs(seed: int, size: int = 64) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "full_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "state": rng.normal(size=8),
        "instruction": f"pick up the bowl number {seed}",
    }


def _parse(payload: Any) -> wire.ActRequest:
    body = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
    return parse_request(body, num_images=2, proprio_dim=8)


# ---------------------------------------------------------------------- wire format
def test_the_json_numpy_library_and_our_codec_read_each_other() -> None:
    obs = _obs(1)
    official = json_numpy.dumps(obs)  # what an official client sends
    req = _parse(official.encode())
    assert np.array_equal(req.images[0], obs["full_image"]) and np.array_equal(req.images[1], obs["wrist_image"])
    assert req.images[0].dtype == np.uint8 and np.array_equal(req.state, obs["state"])
    assert req.instruction == obs["instruction"] and not req.double_encoded and req.episode is None
    chunk = np.random.default_rng(2).normal(size=(8, 7))
    back = json_numpy.loads(json.dumps(wire.encode_chunk(chunk, double_encoded=False)))
    assert isinstance(back, list) and len(back) == 8  # the official answer: one array per step
    assert np.array_equal(np.asarray(back), chunk)
    # double-encoded both ways: the payload and the answer travel as JSON strings
    req2 = _parse({"encoded": official})
    assert req2.double_encoded and np.array_equal(req2.state, obs["state"])
    text = wire.encode_chunk(chunk, double_encoded=True)
    assert isinstance(text, str) and np.array_equal(np.asarray(json_numpy.loads(text)), chunk)
    assert np.array_equal(wire.decode_chunk(text), chunk)


def test_legacy_key_and_plain_lists_are_accepted() -> None:
    obs = _obs(3, size=8)
    legacy = {k: (wire.encode_array(v, wire.LEGACY_KEY) if isinstance(v, np.ndarray) else v) for k, v in obs.items()}
    req = _parse(legacy)
    assert req.array_key == wire.LEGACY_KEY and np.array_equal(req.images[1], obs["wrist_image"])
    plain = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in obs.items()}
    req = _parse(plain)
    assert req.images[0].dtype == np.uint8 and np.array_equal(req.images[0], obs["full_image"])
    assert np.array_equal(req.state, obs["state"])


def _with(**changes: Any) -> dict[str, Any]:
    payload = json.loads(json_numpy.dumps(_obs(5, size=16)))
    for k, v in changes.items():
        if v is None:
            payload.pop(k)
        else:
            payload[k] = v
    return payload


@pytest.mark.parametrize(
    ("payload", "field", "status"),
    [
        (b"{not json", "body", 400),
        (b"[1, 2]", "body", 400),
        (b"[" * 100_000 + b"]" * 100_000, "body", 400),
        (json.dumps({"encoded": "[" * 100_000 + "]" * 100_000}).encode(), "encoded", 400),
        (_with(instruction=None), "instruction", 422),
        (_with(full_image=None), "full_image", 422),
        (_with(wrist_image=None), "wrist_image", 422),
        (_with(state=None), "state", 422),
        (_with(instruction=""), "instruction", 422),
        (_with(full_image=wire.encode_array(np.zeros((16, 16), np.uint8))), "full_image", 422),
        (_with(full_image=wire.encode_array(np.zeros((16, 16, 3), np.float32))), "full_image", 422),
        (_with(wrist_image=wire.encode_array(np.zeros((16, 16, 4), np.uint8))), "wrist_image", 422),
        (_with(full_image=[[[300, 0, 0]]]), "full_image", 422),
        (_with(state=wire.encode_array(np.array([0.0] * 7 + [np.nan]))), "state", 422),
        (_with(state=[0.0] * 7 + [float("inf")]), "state", 422),
        (_with(state=wire.encode_array(np.zeros(7))), "state", 422),
        (_with(state={"__numpy__": "AAAA", "dtype": "|O", "shape": [1]}), "state", 422),
        (_with(state={"__numpy__": "AAAA", "dtype": "<f8", "shape": [8]}), "state", 422),
        (_with(state={"__numpy__": "!!", "dtype": "<f8", "shape": [0]}), "state", 422),
        (_with(episode=True), "episode", 422),
        (_with(reset="yes"), "reset", 422),
        (_with(unnorm_key=3), "unnorm_key", 422),
        ({"encoded": "{}", "state": 1}, "encoded", 422),
        ({"encoded": 5}, "encoded", 422),
        ({"encoded": "{oops"}, "encoded", 400),
        # a lone surrogate in a nested key would have made the error itself unwritable (a 500)
        (_with(state={"x\ud800": {"__numpy__": "!!", "dtype": "<f8", "shape": [0]}}), "state.x\\ud800", 422),
    ],
)
def test_bad_requests_name_their_field(payload: Any, field: str, status: int) -> None:
    with pytest.raises(RequestError) as info:
        _parse(payload)
    assert info.value.field == field and info.value.status == status
    assert info.value.as_json()["field"] == field and info.value.message
    json.dumps(info.value.as_json(), ensure_ascii=False).encode("utf-8")  # as the app writes it


# ---------------------------------------------------------------------- per-row compression
class FrameCounter(Compressor):
    """A stateful test method: drops as many leading visual tokens as frames seen since reset."""

    name = "frame-counter"

    def __init__(self) -> None:
        super().__init__()
        self.frames = 0

    def reset(self) -> None:
        self.frames = 0

    def before_backbone(self, state: SequenceState) -> SequenceState:
        self.frames += 1
        visual = state.layout.roles == int(Role.VISUAL)
        rank = visual.cumsum(dim=1)
        keep = ~(visual & (rank <= self.frames))
        self.stats.visual_after_stage2 = (visual & keep).sum(dim=1).tolist()
        return state.select(keep)


@pytest.fixture(scope="module")
def tiny() -> OpenVLAOFT:
    return OpenVLAOFT.random(OFTConfig.tiny(), seed=0)


def _batch_call(model: OpenVLAOFT, obs: list[dict[str, Any]]) -> np.ndarray:
    return model.predict_action(
        [[o["full_image"], o["wrist_image"]] for o in obs], [o["instruction"] for o in obs],
        np.stack([o["state"] for o in obs]), unnorm_key=KEY,
    )


def _single(model: OpenVLAOFT, o: dict[str, Any]) -> np.ndarray:
    return model.predict_action([o["full_image"], o["wrist_image"]], o["instruction"], o["state"], unnorm_key=KEY)


def test_split_then_join_restores_the_batch(tiny: OpenVLAOFT) -> None:
    seen: list[SequenceState] = []

    class Spy(Compressor):
        def before_backbone(self, state: SequenceState) -> SequenceState:
            seen.append(state)
            return state

    tiny.compressor = Spy()
    _batch_call(tiny, [_obs(10), _obs(11, size=32), _obs(12)])
    state = seen[0]
    rows = split_rows(state)
    assert [r.hidden.shape[1] for r in rows] == state.layout.lengths().tolist()
    joined = join_rows(rows, state)
    width = joined.hidden.shape[1]
    assert torch.equal(joined.hidden, state.hidden[:, :width]) and torch.equal(joined.layout.roles, state.layout.roles[:, :width])
    assert torch.equal(joined.position_ids, state.position_ids[:, :width])


def test_rowwise_batch_equals_each_episode_alone(tiny: OpenVLAOFT) -> None:
    """Three episodes of three frames, batched frame by frame with one compressor per row,
    give every episode what it gets alone; one shared compressor would not."""
    episodes = [[_obs(100 * e + t) for t in range(3)] for e in range(3)]
    alone = []
    for frames in episodes:
        team_vla.compress(tiny, FrameCounter())
        alone.append([_single(tiny, o) for o in frames])
    per_episode = [FrameCounter() for _ in episodes]
    for t in range(3):
        tiny.compressor = RowwiseCompressor(per_episode)
        got = _batch_call(tiny, [frames[t] for frames in episodes])
        for e in range(3):
            np.testing.assert_allclose(got[e], alone[e][t], **TOL)
        assert tiny.last_stats.visual_after_stage2 == [512 - (t + 1)] * 3  # merged per-row stats
    tiny.compressor = FrameCounter()  # one state for everybody: episode 1 would see episode 0's frame
    _single(tiny, episodes[0][0])
    assert not np.allclose(_single(tiny, episodes[1][0]), alone[1][0], **TOL)  # the test can tell


def test_rowwise_team_with_random_expansion_equals_single_calls(tiny: OpenVLAOFT) -> None:
    config = fit_to_depth(team_vla.TeamConfig.preset("libero_spatial"), tiny.num_backbone_layers)
    config = dataclasses.replace(config, tau=2.5)  # the sparse expansion draws from the generator
    frames = [_obs(40 + i) for i in range(3)]
    alone = []
    for o in frames:
        team_vla.compress(tiny, config)
        alone.append((_single(tiny, o), tiny.last_stats.visual_after_stage1[0]))
    comps = [team_vla.TeamCompressor(config) for _ in frames]
    tiny.compressor = RowwiseCompressor(comps)
    got = _batch_call(tiny, frames)
    for i, (actions, kept) in enumerate(alone):
        np.testing.assert_allclose(got[i], actions, **TOL)
        assert comps[i].stats.resolve().visual_after_stage1[0] == kept


def test_rowwise_refuses_a_shared_instance() -> None:
    c = FrameCounter()
    with pytest.raises(ValueError, match="own compressor"):
        RowwiseCompressor([c, c])


# ---------------------------------------------------------------------- batcher
def _request(model: OpenVLAOFT, o: dict[str, Any], **kw: Any) -> Prepared:
    """A raw-frame request, prepared as the server's workers prepare it."""
    return Preparer(model, image_mode="raw")(json.dumps({**json.loads(json_numpy.dumps(o)), **kw}).encode())


def test_batcher_gathers_concurrent_requests_and_keeps_episodes_apart(tiny: OpenVLAOFT) -> None:
    team_vla.compress(tiny, FrameCounter())
    engine = Engine(tiny, KEY)
    batcher = Batcher(engine, max_batch=4, max_wait_s=0.5)
    obs = [_obs(70 + i) for i in range(5)]
    # episodes a, b, c, a, d: the second 'a' must wait for the next forward
    eps = ["a", "b", "c", "a", "d"]
    futures = [batcher.submit(_request(tiny, o, episode=e, reset=i != 3)) for i, (o, e) in enumerate(zip(obs, eps))]
    batcher.start()
    answers = [f.result(timeout=60) for f in futures]
    batcher.stop()
    assert [a.batch_size for a in answers] == [4, 4, 4, 1, 4]
    for i, (o, e) in enumerate(zip(obs, eps)):  # every answer is its own episode's frame
        team_vla.compress(tiny, FrameCounter())
        if e == "a" and i == 3:
            _single(tiny, obs[0])  # the episode's first frame came before
        np.testing.assert_allclose(answers[i].actions, _single(tiny, o), **TOL)
    assert answers[3].kept_stage2 == 512 - 2 and answers[0].kept_stage2 == 512 - 1


def test_reset_restarts_one_episode_only(tiny: OpenVLAOFT) -> None:
    team_vla.compress(tiny, FrameCounter())
    batcher = Batcher(Engine(tiny, KEY), max_batch=1, max_wait_s=0.0)
    batcher.start()
    o = _obs(80)

    def kept(**kw: Any) -> float:
        return batcher.submit(_request(tiny, o, **kw)).result(timeout=60).kept_stage2

    assert [kept(episode="x", reset=True), kept(episode="x"), kept(episode="y", reset=True),
            kept(episode="x", reset=True)] == [511, 510, 511, 511]
    assert [kept(episode="y"), kept(), kept()] == [510, 511, 511]  # no id: a fresh episode each time
    with pytest.raises(RequestError) as expired:  # an id the server holds no state for must say reset
        batcher.submit(_request(tiny, o, episode="z")).result(timeout=60)
    assert expired.value.status == 409 and expired.value.field == "episode" and "reset" in expired.value.message
    with pytest.raises(RequestError) as info:
        batcher.submit(_request(tiny, o, unnorm_key="nope"))
    assert info.value.field == "unnorm_key" and "libero_goal_no_noops" in info.value.message
    batcher.stop()


def test_a_model_error_fails_only_its_own_request(tiny: OpenVLAOFT, caplog: pytest.LogCaptureFixture) -> None:
    team_vla.compress(tiny, None)
    batcher = Batcher(Engine(tiny, KEY), max_batch=4, max_wait_s=0.5)
    bad = _request(tiny, _obs(90))
    object.__setattr__(bad, "pixel_values", torch.zeros(12, 5, 5))  # slips past validation
    futures = [batcher.submit(r) for r in (_request(tiny, _obs(91)), bad, _request(tiny, _obs(92)))]
    batcher.start()
    ok1 = futures[0].result(timeout=60)
    with pytest.raises(Exception) as info:
        futures[1].result(timeout=60)
    ok2 = futures[2].result(timeout=60)
    batcher.stop()
    assert type(info.value).__name__ == "ModelError" and info.value.error_id in caplog.text
    np.testing.assert_allclose(ok1.actions, _single(tiny, _obs(91)), **TOL)
    np.testing.assert_allclose(ok2.actions, _single(tiny, _obs(92)), **TOL)


def test_stop_answers_what_is_queued(tiny: OpenVLAOFT) -> None:
    team_vla.compress(tiny, None)
    batcher = Batcher(Engine(tiny, KEY), max_batch=8, max_wait_s=30.0)
    batcher.start()
    futures = [batcher.submit(_request(tiny, _obs(95 + i))) for i in range(2)]
    stopper = threading.Thread(target=batcher.stop)
    stopper.start()  # long before the 30 s wait would have ended
    stopper.join(timeout=60)
    assert all(f.result(timeout=0).batch_size == 2 for f in futures)
    with pytest.raises(RuntimeError, match="shutting down"):
        batcher.submit(_request(tiny, _obs(99)))


# ---------------------------------------------------------------------- CLI checks
@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["serve", "--random-model", "tiny", "--max-batch", "0"], "--max-batch 0"),
        (["serve", "--random-model", "tiny", "--max-wait-ms", "-1"], "--max-wait-ms"),
        (["serve", "--random-model", "tiny", "--port", "70000"], "--port 70000"),
        (["serve", "--random-model", "huge"], "--random-model 'huge'"),
        (["serve", "--random-model", "tiny", "--method", "none", "--preset", "libero_goal"], "--preset"),
        (["serve", "--random-model", "tiny", "--token-file", "/nonexistent/token"], "--token-file"),
        (["eval", "--suite", "libero_spatial", "--server", "http://127.0.0.1:9", "--preset", "libero_goal"], "--preset"),
        (["eval", "--suite", "libero_spatial", "--server", "http://127.0.0.1:9", "--dtype", "float16"], "--dtype"),
        (["eval", "--suite", "libero_spatial", "--random-model", "tiny", "--token-file", "t"], "--token-file"),
    ],
)
def test_cli_refuses_bad_serve_options(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str],
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("TEAM_VLA_DEBUG", raising=False)
    code = cli.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("team-vla: error: ") and needle in err[0], err


def test_short_token_file_is_refused(tmp_path: Any, capsys: pytest.CaptureFixture[str]) -> None:
    token = tmp_path / "token"
    token.write_text("short\n")
    assert cli.main(["serve", "--random-model", "tiny", "--token-file", str(token)]) == 2
    assert "at least 16" in capsys.readouterr().err


def test_eval_server_picks_the_suite_statistics_key_as_the_official_eval() -> None:
    from team_vla.serve.client import suite_key

    assert suite_key(["libero_goal_no_noops", "libero_spatial_no_noops"], "libero_spatial") == "libero_spatial_no_noops"
    assert suite_key(["libero_spatial", "libero_spatial_no_noops"], "libero_spatial") == "libero_spatial"
    with pytest.raises(ValueError, match="--unnorm-key"):
        suite_key(["bridge_orig"], "libero_spatial")


def test_served_method_comes_from_the_registry_with_its_options() -> None:
    """``team-vla serve --method fastv --option keep=196``: the registry's method, options
    stored in /info's config, and one deep-copied compressor per episode."""
    import copy

    from team_vla.serve.engine import Sessions
    from team_vla.families import PolicySpec, build_policy

    policy = build_policy(PolicySpec(random_model="tiny", method="fastv", options={"keep": 196}))
    assert policy.model.compressor.name == "fastv" and policy.info.config["keep"] == 196
    sessions = Sessions(policy.model.compressor)
    assert not sessions.stateless
    assert type(copy.deepcopy(policy.model.compressor)) is type(policy.model.compressor)


# ---------------------------------------------------------------------- image modes
def test_the_official_clients_frame_gets_the_official_servers_model_input(tiny: OpenVLAOFT, tf_frames: dict) -> None:
    """The official client's frame (TensorFlow's own rotate + JPEG + resize, from the golden
    data) is only cropped and normalised in prepared mode: what the official server feeds its
    model. Treated as a raw frame (the old behaviour) it would be rotated a second time."""
    from team_vla.models.prismatic.image import normalize_for_towers, official_client_frame

    for view in ("agentview", "wrist"):
        sent = tf_frames[f"libero_spatial_{view}_resized"]  # what prepare_observation sends
        body = {"full_image": sent, "wrist_image": sent, "state": np.zeros(8), "instruction": "pick"}
        prepared = Preparer(tiny)(json_numpy.dumps(body).encode())
        assert prepared.image_mode == "prepared"
        official_input = normalize_for_towers(tf_frames[f"libero_spatial_{view}_cropped"])  # TF's crop of it
        pixels = prepared.pixel_values[:6]
        # our crop reproduces TF's to within one grey level (tests/test_image_pipeline.py)
        assert (pixels[3:] - official_input[3:]).abs().max().item() * 0.5 * 255 <= 1.0 + 1e-3
        twice = tiny.processor.encode_images([[sent, sent]])[0, :6]  # the raw pipeline on an already prepared frame
        assert (twice[3:] - pixels[3:]).abs().mean().item() * 0.5 * 255 > 30  # upside down: far off
    raw = _obs(5, size=256)
    client = {**raw, "full_image": official_client_frame(raw["full_image"]),
              "wrist_image": official_client_frame(raw["wrist_image"])}
    prepared = Preparer(tiny)(json_numpy.dumps(client).encode())
    assert torch.equal(prepared.pixel_values, tiny.processor.encode_images([[raw["full_image"], raw["wrist_image"]]])[0])


def test_prepare_refuses_sizes_that_contradict_the_mode_and_long_prompts(tiny: OpenVLAOFT) -> None:
    raw = _obs(6, size=256)
    with pytest.raises(RequestError, match="image_mode 'prepared'") as info:
        Preparer(tiny)(json_numpy.dumps(raw).encode())
    assert info.value.field == "full_image"
    square = {**raw, "wrist_image": np.zeros((224, 224, 3), np.uint8)}
    with pytest.raises(RequestError, match="rotate") as info:
        Preparer(tiny, image_mode="raw")(json_numpy.dumps(square).encode())
    assert info.value.field == "wrist_image"
    with pytest.raises(RequestError, match="at most 8") as info:
        Preparer(tiny, image_mode="raw", max_prompt_tokens=8)(json_numpy.dumps(raw).encode())
    assert info.value.field == "instruction"
    with pytest.raises(ValueError, match="max_prompt_tokens"):
        Preparer(tiny, max_prompt_tokens=5000)  # past the model's positions


# ---------------------------------------------------------------------- episode state bounds
class Holder(Compressor):
    """A stateful test method holding ``size`` bytes after each frame."""

    name = "holder"

    def __init__(self, size: int = 1000) -> None:
        super().__init__()
        self.size, self.buffer = size, None

    def reset(self) -> None:
        self.buffer = None

    def end(self, state: SequenceState) -> None:
        self.buffer = torch.zeros(self.size, dtype=torch.uint8)


def test_sessions_are_bounded_by_bytes_and_idle_time_and_say_why_state_is_gone() -> None:
    from team_vla.serve.engine import EpisodeExpired, Sessions, held_bytes

    now = [0.0]
    sessions = Sessions(Holder(), max_sessions=10, max_bytes=2500, ttl_s=5.0, clock=lambda: now[0])
    with pytest.raises(EpisodeExpired, match="reset") as info:
        sessions.get("a", reset=False)  # never started here (or before a restart)
    assert info.value.status == 409 and info.value.field == "episode"
    for ep in "abc":
        sessions.get(ep, reset=True).end(None)  # type: ignore[arg-type]
        sessions.account([ep])
    assert held_bytes(sessions.get("c", reset=False)) == 1000
    assert len(sessions) == 2 and sessions.nbytes == 2000 and sessions.evicted == 1  # 3000 > 2500: "a" went
    with pytest.raises(EpisodeExpired, match="evicted"):
        sessions.get("a", reset=False)
    now[0] = 4.0
    sessions.get("c", reset=False)
    now[0] = 8.0  # "b" idle for 8 s, "c" for 4 s
    with pytest.raises(EpisodeExpired, match="idle"):
        sessions.get("b", reset=False)
    assert sessions.get("c", reset=False) is not None and sessions.expired == 1
    assert sessions.get("b", reset=True).buffer is None  # reset starts it over
    assert sessions.summary() == {"episodes": 2, "state_bytes": 1000, "episodes_evicted": 1, "episodes_expired": 1}


def test_queue_bound_and_deadline(tiny: OpenVLAOFT) -> None:
    from team_vla.serve.engine import DeadlineExceeded, QueueFull

    team_vla.compress(tiny, None)
    batcher = Batcher(Engine(tiny, KEY), max_batch=4, max_wait_s=0.0, max_queue=2, timeout_s=0.05)
    futures = [batcher.submit(_request(tiny, _obs(60 + i))) for i in range(2)]
    with pytest.raises(QueueFull) as info:
        batcher.submit(_request(tiny, _obs(62)))
    assert info.value.retry_after_s >= 1 and batcher.refused == 1
    futures[1].cancel()  # its client hung up: dropped, never computed
    threading.Event().wait(0.1)  # past the 50 ms deadline before the batcher starts
    batcher.start()
    with pytest.raises(DeadlineExceeded, match="deadline"):
        futures[0].result(timeout=60)
    batcher.stop()
    assert batcher.dropped == 2 and batcher.answered == 0


# ---------------------------------------------------------------------- token file
def test_token_file_must_be_ascii_and_private(tmp_path: Any, capsys: pytest.CaptureFixture[str]) -> None:
    from team_vla.serve.server import read_token

    token = tmp_path / "token"
    token.write_text("s3cret-tökén-0123456789\n", encoding="utf-8")
    assert cli.main(["serve", "--random-model", "tiny", "--token-file", str(token)]) == 2
    assert "ASCII" in capsys.readouterr().err
    token.write_text("s3cret-token-0123456789\n")
    token.chmod(0o644)
    heard: list[str] = []
    assert read_token(token, warn=heard.append) == "s3cret-token-0123456789"
    assert len(heard) == 1 and "readable by others" in heard[0] and "chmod 600" in heard[0]
    token.chmod(0o600)
    heard.clear()
    read_token(token, warn=heard.append)
    assert heard == []


@pytest.mark.parametrize(
    ("flag", "value"),
    [("--max-queue", "0"), ("--workers", "0"), ("--state-ttl-s", "0"), ("--state-mb", "-1"),
     ("--request-timeout-s", "nan"), ("--drain-s", "-1"), ("--header-timeout-s", "0"), ("--max-prompt-tokens", "0")],
)
def test_cli_refuses_bad_serving_bounds(flag: str, value: str, capsys: pytest.CaptureFixture[str],
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("TEAM_VLA_DEBUG", raising=False)
    assert cli.main(["serve", "--random-model", "tiny", flag, value]) == 2
    err = capsys.readouterr().err
    assert flag in err and "expected" in err, err
