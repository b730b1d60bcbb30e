"""Property-based fuzzing of ``POST /act`` (issue 31, item 4): malformed bodies (types,
nesting, dtypes, shapes, sizes, encodings, keys) against the running app.

Every body gets a 2xx or a 4xx whose JSON names the field; never a 5xx, a traceback in the
answer or the server's log, or a dead server; and a good request after each succeeds. The
number of bodies is the default profile's 40 in the default run and 2,000 in CI's
``--hypothesis-profile=deep`` pass (twice that profile's 1,000: the issue asks 2,000 per
protocol).
"""

from __future__ import annotations

import base64
import json
from typing import Any, Iterator

import json_numpy
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT
from team_vla.serve import wire
from team_vla.serve.engine import Batcher, Engine
from team_vla.serve.prepare import Preparer

from serve_helpers import post, serving

KEY = "libero_spatial_no_noops"
_DEEP = settings.default.max_examples >= 1000  # CI's deep profile is loaded
FUZZ = settings(parent=settings.default, max_examples=2 * settings.default.max_examples if _DEEP
                else settings.default.max_examples, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large])


def _obs(seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    return {
        "full_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "state": rng.normal(size=8),
        "instruction": "put the bowl on the plate",
    }


GOOD = json.loads(json_numpy.dumps(_obs()))
GOOD_BODY = json.dumps(GOOD).encode()
FIELDS = ("full_image", "wrist_image", "state", "instruction", "episode", "reset", "unnorm_key", "image_mode")

json_scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                         st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=12))
json_values = st.recursive(json_scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)), max_leaves=12)
dtype_texts = st.one_of(
    st.sampled_from(["|u1", "<f8", "<f4", "bool", "?", "<i8", "|b1", "(1000000000000,)u1", "(-1,)u1", "u1,,",
                     "\ud800", "O", "|O", "U8", "V8", "M8", "<c16", "S3", "f8,f8", "(2,)f8", ">f8", "float128"]),
    st.text(max_size=20))
shapes = st.one_of(st.lists(st.integers(-3, 300), max_size=5), st.lists(st.integers(0, 2**63), max_size=3),
                   json_values)


@st.composite
def encoded_arrays(draw: st.DrawFn) -> dict[str, Any]:
    """A json-numpy object with any dtype text, shape and data (valid base64 or not)."""
    key = draw(st.sampled_from([wire.NUMPY_KEY, wire.LEGACY_KEY]))
    data = draw(st.one_of(st.binary(max_size=64).map(lambda b: base64.b64encode(b).decode()),
                          st.text(max_size=16), json_values))
    obj = {key: data, "dtype": draw(st.one_of(dtype_texts, json_values)), "shape": draw(shapes)}
    if draw(st.booleans()):
        obj.pop(draw(st.sampled_from(list(obj))))
    return obj


@st.composite
def list_images(draw: st.DrawFn) -> Any:
    """Nested lists of a random shape whose leaves may be ints, bools, floats, text or lists."""
    leaf = st.one_of(st.integers(-5, 300), st.booleans(), st.floats(allow_nan=False), st.text(max_size=2), st.none())
    dims = draw(st.lists(st.integers(0, 4), min_size=1, max_size=4))

    def build(depth: int) -> Any:
        if depth == len(dims):
            return draw(leaf)
        return [build(depth + 1) for _ in range(dims[depth])]

    return build(0)


field_values = st.one_of(json_values, encoded_arrays(), list_images())


@st.composite
def payloads(draw: st.DrawFn) -> bytes:
    """A good payload with some fields replaced, removed or added, encoded one of several ways."""
    payload: dict[str, Any] = dict(GOOD)
    for _ in range(draw(st.integers(1, 3))):
        action = draw(st.sampled_from(["replace", "remove", "add"]))
        if action == "replace":
            payload[draw(st.sampled_from(FIELDS))] = draw(field_values)
        elif action == "remove" and payload:
            payload.pop(draw(st.sampled_from(sorted(payload))))
        else:
            payload[draw(st.text(max_size=12))] = draw(json_values)
    envelope = draw(st.sampled_from(["plain", "double", "double-extra", "bytes-tail"]))
    text = json.dumps(payload)
    if envelope == "double":
        return json.dumps({"encoded": text}).encode()
    if envelope == "double-extra":
        return json.dumps({"encoded": text, draw(st.text(max_size=5)): 1}).encode()
    if envelope == "bytes-tail":
        cut = draw(st.integers(0, len(text)))
        return text[:cut].encode("utf-8", "surrogatepass") + draw(st.binary(max_size=8))
    return text.encode("utf-8", "surrogatepass")


raw_bodies = st.one_of(
    st.binary(max_size=256),
    st.integers(1, 3000).map(lambda n: b"[" * n + b"]" * n),
    st.integers(1, 3000).map(lambda n: b'{"a":' * n + b"1" + b"}" * n),
    json_values.map(lambda v: json.dumps(v).encode()),
)


@pytest.fixture(scope="module")
def server() -> Iterator[tuple[str, Any]]:
    tiny = OpenVLAOFT.random(OFTConfig.tiny(), seed=0)
    batcher = Batcher(Engine(tiny, KEY), max_batch=4, max_wait_s=0.0)
    app = __import__("team_vla.serve.app", fromlist=["create_app"]).create_app(
        batcher, {"model": "tiny"}, Preparer(tiny), max_body=2**20)
    with serving(app) as running:
        yield running


def _check(hostport: str, errors: Any, body: bytes) -> None:
    status, answer, _ = post(hostport, body)
    assert status < 500, (status, answer, body[:300])
    if status >= 400:
        assert isinstance(answer, dict) and answer.get("error") and "field" in answer, (status, answer)
    assert "Traceback" not in json.dumps(answer)
    assert not errors.records, [r.getMessage() for r in errors.records]
    status, chunk, _ = post(hostport, GOOD_BODY)
    assert status == 200 and np.asarray(json_numpy.loads(json.dumps(chunk))).shape == (8, 7), (status, chunk)


@FUZZ
@given(body=st.one_of(payloads(), raw_bodies))
def test_malformed_act_bodies_get_a_4xx_naming_the_field(server: tuple[str, Any], body: bytes) -> None:
    _check(*server, body)
