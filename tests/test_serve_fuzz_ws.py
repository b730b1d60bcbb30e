"""The openpi websocket protocol under malformed frames (issue 31, item 4) and its socket
limits: the pi0.5 tiny model behind the openpi app, on uvicorn in this process.

Every generated frame (msgpack of the wrong types, nesting, dtypes, shapes, sizes, keys,
other robots' layouts, bytes that are no msgpack, text frames) gets one text frame naming
the field, or an answer; never a traceback, a closed connection or an error in the server
log; and a good observation after each is answered. 40 frames in the default run, 2,000 in
CI's ``--hypothesis-profile=deep`` pass (as ``test_serve_fuzz_act.py``).
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Any, Iterator

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from openpi_client import msgpack_numpy  # the [openpi] test extra: openpi's own codec builds the good frames
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from team_vla.families import PolicySpec, build_policy
from team_vla.serve.engine import Batcher, Sessions
from team_vla.serve.openpi_server import Pi0Preparer, openpi_metadata
from team_vla.serve.pi0_engine import Pi0Engine
from team_vla.serve.server import ServeOptions
from team_vla.serve.websocket import create_openpi_app

from serve_helpers import serving

MAX_FRAME = 4 * 2**20  # above every generated frame (the largest: a 256 x 256 x 3 float32 image, 0.8 MB, beside two others)
_DEEP = settings.default.max_examples >= 1000
FUZZ = settings(parent=settings.default, max_examples=2 * settings.default.max_examples if _DEEP
                else settings.default.max_examples, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large])

_rng = np.random.default_rng(0)
GOOD = {"observation/image": _rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": _rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": _rng.normal(size=8), "prompt": "put the bowl on the plate"}
GOOD_FRAME = msgpack_numpy.packb(GOOD)
KEYS = (*GOOD, "reset", "image_mode", "observation/joint_position", "images", "state", "observation/exterior_image_1_left")


@pytest.fixture(scope="module")
def policy() -> Any:
    return build_policy(PolicySpec(suite="libero_spatial", random_model="pi05-tiny", method="team"))


@contextmanager
def _serve(policy: Any, idle_timeout_s: float, header_timeout_s: float) -> Iterator[tuple[str, Any]]:
    engine = Pi0Engine(policy.model, Sessions(policy.model.compressor))
    batcher = Batcher(engine, max_batch=4, max_wait_s=0.0)  # type: ignore[arg-type]
    opts = ServeOptions(protocol="openpi", max_body=MAX_FRAME)
    app = create_openpi_app(batcher, openpi_metadata(policy, opts), Pi0Preparer(224, MAX_FRAME),
                            idle_timeout_s=idle_timeout_s)
    # no keepalive pings either way: on a loaded 2-core machine hypothesis and the forward can
    # hold this process's GIL past a 20 s ping timeout (seen at load average 25)
    ws = {"ws": "websockets-sansio", "ws_max_size": MAX_FRAME, "ws_per_message_deflate": False,
          "ws_ping_interval": None}
    with serving(app, ws, header_timeout_s=header_timeout_s) as running:
        yield running
    assert not running[1].records, [r.getMessage() for r in running[1].records]


@pytest.fixture(scope="module")
def ws_server(policy: Any) -> Iterator[tuple[str, Any]]:
    """For the fuzz: the default idle bound (hypothesis may take seconds between frames)."""
    with _serve(policy, idle_timeout_s=600.0, header_timeout_s=5.0) as running:
        yield running


@pytest.fixture(scope="module")
def limits_server(policy: Any) -> Iterator[tuple[str, Any]]:
    """Short bounds: a 0.3 s HTTP head deadline and a 1.5 s websocket idle bound."""
    with _serve(policy, idle_timeout_s=1.5, header_timeout_s=0.3) as running:
        yield running


def _connect(hostport: str) -> ClientConnection:
    conn = connect(f"ws://{hostport}", compression=None, max_size=None, open_timeout=30,
                   ping_interval=None).__enter__()
    assert msgpack_numpy.unpackb(conn.recv(timeout=30))["protocol"] == "openpi"
    return conn


@pytest.fixture(scope="module")
def conn(ws_server: tuple[str, Any]) -> Iterator[ClientConnection]:
    c = _connect(ws_server[0])
    yield c
    c.close()


def _good(c: ClientConnection) -> None:
    c.send(GOOD_FRAME)
    answer = c.recv(timeout=60)
    assert isinstance(answer, bytes), answer
    assert msgpack_numpy.unpackb(answer)["actions"].shape == (10, 7)


# ---------------------------------------------------------------------- strategies
scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1), st.floats(), st.text(max_size=10),
                    st.binary(max_size=10))
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.one_of(st.text(max_size=5), st.binary(max_size=5)), inner,
                                                 max_size=4)), max_leaves=12)
dtype_texts = st.one_of(st.sampled_from(["|u1", "<f8", "<f4", "|b1", "<i8", ">f8", "(1000000000000,)u1", "(-1,)u1",
                                         "u1,,", "\ud800", "O", "|O", "<U4", "V8", "<M8", "<c16", "f8,f8"]),
                        st.text(max_size=20), values)


@st.composite
def arrays(draw: st.DrawFn) -> dict:
    """openpi's array map with any dtype text, shape and data, and sometimes a missing or extra key."""
    obj: dict = {b"__ndarray__": draw(st.one_of(st.just(True), values)),
                 b"data": draw(st.one_of(st.binary(max_size=200), values)),
                 b"dtype": draw(dtype_texts),
                 b"shape": draw(st.one_of(st.lists(st.integers(-2, 300), max_size=4),
                                          st.lists(st.integers(0, 2**63), max_size=3), values))}
    if draw(st.booleans()):
        obj.pop(draw(st.sampled_from(list(obj))))
    if draw(st.integers(0, 5)) == 0:
        obj[draw(st.sampled_from([b"extra", "extra", b"__npgeneric__"]))] = draw(values)
    return obj


generics = st.fixed_dictionaries({b"__npgeneric__": st.one_of(st.just(True), values),
                                  b"data": values, b"dtype": dtype_texts})
shaped_images = st.builds(lambda shape, dtype: np.zeros(shape, dtype=dtype),
                          st.sampled_from([(224, 224), (224, 224, 4), (224, 224, 3, 1), (0, 224, 3), (256, 256, 3),
                                           (1, 1, 3), (224, 224, 3)]),
                          st.sampled_from([np.uint8, np.float32, np.int64, np.bool_, np.float16]))
field_values = st.one_of(values, arrays(), generics, shaped_images)


@st.composite
def frames(draw: st.DrawFn) -> bytes | str:
    """A good observation with fields replaced, removed or added, packed; or bytes and text
    that are not one."""
    kind = draw(st.sampled_from(["observation"] * 6 + ["top", "bytes", "truncated", "trailing", "nested", "text"]))
    if kind == "text":
        return draw(st.text(max_size=50))
    if kind == "bytes":
        return draw(st.binary(max_size=300))
    if kind == "truncated":
        return GOOD_FRAME[: draw(st.integers(0, len(GOOD_FRAME) - 1))]
    if kind == "trailing":
        return GOOD_FRAME + draw(st.binary(min_size=1, max_size=8))
    if kind == "nested":
        return b"\x91" * draw(st.integers(1, 5000)) + b"\xc0"
    if kind == "top":
        return msgpack.packb(draw(values), use_bin_type=True)
    obs: dict = dict(GOOD)
    for _ in range(draw(st.integers(1, 3))):
        action = draw(st.sampled_from(["replace", "remove", "add"]))
        if action == "replace":
            obs[draw(st.sampled_from(KEYS))] = draw(field_values)
        elif action == "remove" and obs:
            obs.pop(draw(st.sampled_from(sorted(obs, key=repr))))
        else:
            obs[draw(st.one_of(st.text(max_size=8), st.binary(max_size=4), st.integers(-5, 5)))] = draw(values)
    try:
        return msgpack_numpy.packb(obs)
    except (TypeError, ValueError, OverflowError):  # not packable: send the bytes of a value that is
        return msgpack.packb([repr(obs)[:100]], use_bin_type=True)


@FUZZ
@given(frame=frames())
def test_malformed_frames_get_one_text_frame_and_the_connection_stays_usable(
        ws_server: tuple[str, Any], conn: ClientConnection, frame: bytes | str) -> None:
    conn.send(frame)
    reply = conn.recv(timeout=60)
    if isinstance(reply, str):
        field, sep, message = reply.partition(": ")
        assert sep and field and message and "Traceback" not in reply, reply
    else:
        assert msgpack_numpy.unpackb(reply)["actions"].shape == (10, 7)
    assert not ws_server[1].records, [r.getMessage() for r in ws_server[1].records]
    _good(conn)


# ---------------------------------------------------------------------- socket limits
def test_a_frame_over_the_size_limit_closes_only_its_connection(ws_server: tuple[str, Any]) -> None:
    """uvicorn closes the connection with 1009 (message too big) once the frame passes
    ``ws_max_size``; the client may instead see the reset of a socket closed while it was
    still sending (unread data). Either way only that connection goes: another is answered."""
    c = _connect(ws_server[0])
    try:
        c.send(b"\x00" * (MAX_FRAME + 1))
        c.recv(timeout=30)
        pytest.fail("a frame over the limit was read")
    except ConnectionClosed as e:
        assert e.rcvd is None or e.rcvd.code == 1009, e
    except OSError:  # reset while sending
        pass
    other = _connect(ws_server[0])
    try:
        _good(other)
    finally:
        other.close()


def test_an_idle_connection_is_closed_and_the_head_deadline_spares_websockets(
        limits_server: tuple[str, Any]) -> None:
    """The HTTP head deadline (0.3 s here) does not close an upgraded connection; the
    websocket's idle bound (1.5 s) does."""
    c = _connect(limits_server[0])
    time.sleep(0.6)
    _good(c)  # past the head deadline: still open
    t0 = time.monotonic()
    with pytest.raises(ConnectionClosed) as info:
        c.recv(timeout=10)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1000 and info.value.rcvd.reason == "idle"
    assert 1.0 < time.monotonic() - t0 < 5.0


class BlockingEngine:
    """An engine whose forward waits for ``release``: the queue and deadline bounds are hit
    on purpose (the batcher and its limits are the JSON server's)."""

    def __init__(self) -> None:
        import threading

        from team_vla.compress.base import Compressor

        self.release = threading.Event()
        self.sessions = Sessions(Compressor())
        self.started = threading.Event()

    def resolve_key(self, key: Any) -> str:
        return "k"

    def run(self, items: Any, compressors: Any) -> list:
        from team_vla.serve.engine import Answer

        self.started.set()
        self.release.wait(30)
        return [Answer(np.zeros((10, 7)), len(items), 1.0) for _ in items]


def test_a_full_queue_and_a_passed_deadline_are_text_frames_and_the_connections_go_on() -> None:
    engine = BlockingEngine()
    batcher = Batcher(engine, max_batch=1, max_wait_s=0.0, max_queue=1, timeout_s=0.3)  # type: ignore[arg-type]
    app = create_openpi_app(batcher, {"protocol": "openpi"}, Pi0Preparer(224, MAX_FRAME), idle_timeout_s=60)
    with serving(app, {"ws": "websockets-sansio", "ws_ping_interval": None}) as (hostport, errors):
        first, second, third = (_connect(hostport) for _ in range(3))
        first.send(GOOD_FRAME)  # in the forward, which waits
        assert engine.started.wait(30)
        second.send(GOOD_FRAME)  # queued: the queue is full
        time.sleep(0.5)  # past its 0.3 s deadline while it waits
        third.send(GOOD_FRAME)
        reply = third.recv(timeout=30)
        assert isinstance(reply, str) and reply.startswith("queue: ") and "--max-queue" in reply, reply
        engine.release.set()
        assert isinstance(first.recv(timeout=30), bytes)
        reply = second.recv(timeout=30)
        assert isinstance(reply, str) and reply.startswith("deadline: "), reply
        for conn in (first, second, third):  # each connection goes on
            _good(conn)
            conn.close()
        assert not errors.records, [r.getMessage() for r in errors.records]
    assert batcher.refused == 1 and batcher.dropped == 1


def test_a_client_that_hangs_up_before_its_answer_is_no_server_error() -> None:
    engine = BlockingEngine()
    batcher = Batcher(engine, max_batch=1, max_wait_s=0.0)  # type: ignore[arg-type]
    app = create_openpi_app(batcher, {"protocol": "openpi"}, Pi0Preparer(224, MAX_FRAME), idle_timeout_s=60)
    with serving(app, {"ws": "websockets-sansio", "ws_ping_interval": None}) as (hostport, errors):
        gone = _connect(hostport)
        gone.send(GOOD_FRAME)
        assert engine.started.wait(30)
        gone.close()  # while its observation is in the forward
        engine.release.set()
        time.sleep(0.5)  # the server tries to answer a closed connection
        other = _connect(hostport)
        _good(other)
        other.close()
        assert not errors.records, [r.getMessage() for r in errors.records]
