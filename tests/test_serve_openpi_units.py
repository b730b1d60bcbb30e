"""The openpi protocol's pieces without a server: our msgpack codec against openpi's own
(``openpi_client.msgpack_numpy``), the observation's checks, the API key, the pi0 engine's
per-episode noise under batching, and the CLI's protocol choices."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import pytest
import torch
from openpi_client import msgpack_numpy

from team_vla import cli
from team_vla.families import PolicySpec, build_policy
from team_vla.serve.engine import Batcher, Sessions
from team_vla.serve.msgpack_wire import pack, unpack
from team_vla.serve.openpi_server import Pi0Preparer
from team_vla.serve.openpi_wire import parse_observation
from team_vla.serve.pi0_engine import Pi0Engine
from team_vla.serve.websocket import api_key_ok
from team_vla.serve.wire import RequestError


def _obs(seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {"observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
            "observation/state": rng.normal(size=8).astype(np.float32), "prompt": f"put bowl {seed} on the plate"}


def _parse(obs: Any) -> Any:
    frame = obs if isinstance(obs, bytes) else msgpack_numpy.packb(obs)
    return parse_observation(frame, image_size=224, max_bytes=2**20)


def test_our_codec_and_openpis_read_each_other() -> None:
    obs = {**_obs(), "scalar": np.float32(2.5), "flag": np.bool_(True), "n": np.int64(-3)}
    back = unpack(msgpack_numpy.packb(obs), 2**20)
    for key in ("observation/image", "observation/state"):
        assert np.array_equal(back[key], obs[key]) and back[key].dtype == obs[key].dtype
    assert back["scalar"] == np.float32(2.5) and back["scalar"].dtype == np.float32
    assert back["flag"] is np.True_ and back["n"] == -3 and back["n"].dtype == np.int64
    answer = {"actions": np.random.default_rng(1).normal(size=(10, 7)), "server_timing": {"infer_ms": 1.5}}
    read = msgpack_numpy.unpackb(pack(answer))  # openpi's client decodes our answer
    assert np.array_equal(read["actions"], answer["actions"]) and read["server_timing"] == {"infer_ms": 1.5}


@pytest.mark.parametrize(("frame", "field", "needle"), [
    (b"\xc1", "frame", "not a valid msgpack"),
    (msgpack.packb({"a": 1}) + b"\x00", "frame", "more than one"),
    (msgpack.packb({1: 2}), "frame", "not a valid msgpack"),
    (msgpack.packb(msgpack.ExtType(3, b"xy")), "frame", "not a valid msgpack"),
    (b"\x91" * 5000 + b"\xc0", "frame", "not a valid msgpack"),
    (msgpack.packb(list(range(5000))), "frame", "max_array_len"),
    (msgpack.packb({"a": {b"__ndarray__": True, b"data": b"ab", b"dtype": "|O", b"shape": [2]}}), "a", "dtype"),
    (msgpack.packb({"a": {b"__ndarray__": True, b"data": b"ab", b"dtype": "(-1,)u1", b"shape": [2]}}), "a", "dtype"),
    (msgpack.packb({"a": {b"__ndarray__": True, b"data": b"ab", b"dtype": "|u1", b"shape": [3]}}), "a", "needs 3"),
    (msgpack.packb({"a": {b"__ndarray__": True, b"data": b"", b"dtype": "<f8", b"shape": [0, 2**62]}}), "a",
     "not a possible array"),
    (msgpack.packb({"a": {b"__ndarray__": True, b"data": b"", b"dtype": "<f8", b"shape": [0] * 9}}), "a", "at most 8"),
    (msgpack.packb({"a": {b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"}}), "a", "not a uint8"),
    (msgpack.packb({"a": {b"__npgeneric__": True, b"data": "x", b"dtype": "<f4"}}), "a", "needs"),
])
def test_hostile_frames_are_refused_naming_the_field(frame: bytes, field: str, needle: str) -> None:
    with pytest.raises(RequestError) as info:
        unpack(frame, 2**20)
    assert info.value.field == field and needle in info.value.message, info.value
    with pytest.raises(RequestError, match="over the limit"):
        unpack(b"\x00" * 11, 10)


def test_the_observation_is_openpis_libero_layout_checked() -> None:
    obs = _obs()
    req = _parse(obs)
    assert np.array_equal(req.images[0], obs["observation/image"]) and req.images[0].flags.writeable
    assert req.state.dtype == np.float64 and np.array_equal(req.state, obs["observation/state"].astype(np.float64))
    assert req.instruction == obs["prompt"] and req.image_mode == "prepared" and not req.reset
    raw = {**obs, "observation/image": np.zeros((256, 256, 3), np.uint8), "observation/wrist_image":
           np.zeros((128, 256, 3), np.uint8), "image_mode": "raw", "reset": True}
    req = _parse(raw)  # raw env frames: rotated 180 and resize_with_pad here
    assert req.images[1].shape == (224, 224, 3) and req.reset and req.image_mode == "raw"
    for changed, field in [
        ({"observation/joint_position": np.zeros(7)}, "observation/joint_position"),  # DROID
        ({"images": {"cam_high": obs["observation/image"]}}, "images"),  # ALOHA
        ({"observation/state": np.zeros(14)}, "observation/state"),
        ({"observation/state": np.array([np.nan] * 8)}, "observation/state"),
        ({"observation/state": np.zeros(8, bool)}, "observation/state"),
        ({"observation/image": obs["observation/image"].astype(np.float32)}, "observation/image"),
        ({"observation/image": np.zeros((256, 256, 3), np.uint8)}, "observation/image"),  # raw sent as prepared
        ({"observation/wrist_image": None}, "observation/wrist_image"),
        ({"prompt": "\x00"}, "prompt"), ({"prompt": 5}, "prompt"),
        ({"reset": "yes"}, "reset"), ({"image_mode": ["raw"]}, "image_mode"), ({"promt": "x"}, "promt"),
    ]:
        with pytest.raises(RequestError) as info:
            _parse({**obs, **changed})
        assert info.value.field == field, (changed, info.value)
    with pytest.raises(RequestError) as info:
        _parse({**obs, "observation/image": np.zeros((224, 224, 3), np.uint8), "image_mode": "raw"})
    assert "rotate it again" in info.value.message
    with pytest.raises(RequestError) as info:
        _parse(msgpack.packb([1, 2]))
    assert info.value.field == "frame"


def test_the_api_key_is_compared_whole() -> None:
    token = "k" * 20
    assert api_key_ok(f"Api-Key {token}", token) and api_key_ok(f"Bearer {token}", token)
    for header in (None, "", token, f"Api-Key {token}x", f"Api-Key {token[:-1]}", f"Basic {token}", "Api-Key"):
        assert not api_key_ok(header, token), header


def test_a_batch_gives_each_episode_its_own_noise_stream() -> None:
    """Three connections' episodes through one batched forward, twice: each row's noise is its
    episode's generator's next draw (the local seed-0 stream), bit for bit. The actions of a
    batch are not compared with single calls: a random-weight flow amplifies float32
    differences of another batch width (tests/test_pi0_model.py measured up to 0.3)."""
    policy = build_policy(PolicySpec(suite="libero_spatial", random_model="pi0-tiny", method="none"))
    model = policy.model
    engine = Pi0Engine(model, Sessions(model.compressor))
    seen: list[torch.Tensor] = []
    real = model.predict_action

    def spy(*args: Any, **kw: Any) -> np.ndarray:
        seen.append(kw["noise"].clone())
        return real(*args, **kw)

    model.predict_action = spy
    batcher = Batcher(engine, max_batch=3, max_wait_s=0.5)  # type: ignore[arg-type]
    preparer = Pi0Preparer(224, 2**20)
    from dataclasses import replace

    prepared = [preparer(msgpack_numpy.packb(_obs(i))) for i in range(3)]
    shape = (1, model.config.action_horizon, model.config.action_dim)
    streams = [torch.Generator().manual_seed(0) for _ in range(3)]
    batcher.start()
    try:
        for step in range(2):
            futures = [batcher.submit(replace(p, request=replace(p.request, episode=f"e{i}", reset=step == 0)))
                       for i, p in enumerate(prepared)]
            answers = [f.result(120) for f in futures]
            assert {a.batch_size for a in answers} == {3} and len(seen) == step + 1
            for i in range(3):
                assert torch.equal(seen[-1][i: i + 1], torch.randn(shape, generator=streams[i]))
    finally:
        batcher.stop(10)
        del model.predict_action
    # a continued episode whose noise generator is gone is refused, not restarted silently
    with pytest.raises(RequestError, match="expired"):
        engine.run([replace(prepared[0], request=replace(prepared[0].request, episode="gone"))], [model.compressor])


@pytest.mark.parametrize(("argv", "needle"), [
    (["serve", "--random-model", "tiny", "--protocol", "openpi"], "--protocol openpi"),
    (["serve", "--random-model", "smolvla-tiny", "--protocol", "json"], "--protocol json"),  # pi0: served (JSON)
    (["serve", "--model", "pi0", "--random-model", "pi05-tiny"], "expected pi0-tiny"),
    (["serve", "--random-model", "pi0-tiny", "--dtype", "float16"], "dtype"),
    (["serve", "--random-model", "pi0-tiny", "--idle-timeout-s", "0"], "--idle-timeout-s"),
    (["serve", "--model", "pi05", "--random-model", "tiny"], "'tiny'"),
    (["serve", "--random-model", "pi0-tiny", "--seed", "-1"], "--seed -1"),
])
def test_cli_refuses_protocol_mismatches(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str],
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("TEAM_VLA_DEBUG", raising=False)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert needle in err, err
