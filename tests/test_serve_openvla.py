"""``team-vla serve --model openvla``: the official OpenVLA ``deploy.py`` payload answered as
its server answers it (one json-numpy action, ``POST /act``), the image through the processor
alone, clear 4xx errors for wrong payloads; and ``eval --ray`` building each family's policy."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from typing import Any

import json_numpy
import numpy as np
import pytest
import torch
from PIL import Image

from team_vla import cli
from team_vla.cli.serve_command import validate_serve_args
from team_vla.eval.policy import OpenVLAPolicy
from team_vla.families import PolicySpec, build_policy
from team_vla.models.prismatic.image import normalize_for_towers, processor_frame
from team_vla.serve.engine import Engine, Sessions
from team_vla.serve.openvla_wire import parse_openvla_request
from team_vla.serve.prepare import Preparer
from team_vla.serve.process import ServerProcess
from team_vla.serve.wire import RequestError, decode_chunk

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # and the server's one: 2 threads on a busy 2-core box crawl
KEY = "libero_goal_no_noops"  # not the suite's default key: the request's key must be the one used
INSTRUCTION = "Put the bowl on the plate"


def _frame(seed: int, shape: tuple[int, ...] = (256, 256, 3)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def _post(url: str, body: bytes) -> tuple[int, Any]:
    req = urllib.request.Request(url + "/act", data=body, headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


@pytest.fixture(scope="module")
def policy() -> OpenVLAPolicy:
    p = build_policy(PolicySpec(family="openvla", suite="libero_spatial", random_model="openvla-tiny", method="fastv"))
    assert isinstance(p, OpenVLAPolicy)
    return p


def test_a_served_openvla_answers_the_official_payload_as_a_local_predict_action(
    policy: OpenVLAPolicy, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A real ``team-vla serve --model openvla`` process, posted to as the official client does
    (``json_numpy``), equals the same model's local ``predict_action`` on the same frame."""
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # the server on one torch thread, as this process
    model = policy.model
    frame, gray, rgba, square = _frame(1), _frame(2, (200, 300)), _frame(3, (256, 256, 4)), _frame(4, (224, 224, 3))
    server = ServerProcess("--random-model", "openvla-tiny", "--model", "openvla", "--method", "fastv")
    try:
        info = json.loads(urllib.request.urlopen(server.url + "/info", timeout=30).read())
        assert info["family"] == "openvla" and info["payload"]["keys"] == ["image", "instruction", "unnorm_key"]
        assert info["image_keys"] == ["image"] and info["proprio_dim"] == 0 and info["method"] == "fastv"
        # the official client: json_numpy-encoded, with and without unnorm_key
        status, body = _post(server.url, json_numpy.dumps({"image": frame, "instruction": INSTRUCTION,
                                                           "unnorm_key": KEY}).encode())
        assert status == 200 and set(body) == {"__numpy__", "dtype", "shape"} and body["shape"] == [7]
        served = json_numpy.loads(json.dumps(body))  # what the official client's .json() + json_numpy gives
        local = model.predict_action(frame, INSTRUCTION, unnorm_key=KEY, pipeline="processor")
        assert served.dtype == np.float64 and np.array_equal(served, local)
        other = model.predict_action(frame, INSTRUCTION, unnorm_key=info["default_unnorm_key"], pipeline="processor")
        status, body = _post(server.url, json_numpy.dumps({"image": frame, "instruction": INSTRUCTION}).encode())
        assert status == 200 and np.array_equal(decode_chunk(body), other)  # no key: the server's default
        # double-encoded: the answer is the JSON text of the encoded action, as one JSON string
        inner = json_numpy.dumps({"image": square, "instruction": INSTRUCTION, "unnorm_key": KEY})
        status, body = _post(server.url, json.dumps({"encoded": inner}).encode())
        assert status == 200 and isinstance(body, str)
        assert np.array_equal(json_numpy.loads(body), model.predict_action(square, INSTRUCTION, unnorm_key=KEY,
                                                                           pipeline="processor"))
        # grey and RGBA frames, as Image.fromarray(x).convert("RGB") reads them
        for odd in (gray, rgba):
            status, body = _post(server.url, json_numpy.dumps({"image": odd, "instruction": INSTRUCTION}).encode())
            rgb = np.asarray(Image.fromarray(odd).convert("RGB"))
            assert status == 200 and np.array_equal(decode_chunk(body), model.predict_action(
                rgb, INSTRUCTION, unnorm_key=info["default_unnorm_key"], pipeline="processor"))
        # wrong payloads: a 4xx naming the field, never the official server's 200 "error"
        for payload, field, status_wanted in (
            ({"full_image": frame, "wrist_image": frame, "state": np.zeros(8), "instruction": "x"}, "full_image", 422),
            ({"image": frame}, "instruction", 422),
            ({"image": frame, "instruction": INSTRUCTION, "unnorm_key": "bridge_orig"}, "unnorm_key", 422),
            ({"image": frame, "instruction": INSTRUCTION, "unorm_key": KEY}, "unorm_key", 422),
            ({"image": frame.astype(np.float32), "instruction": INSTRUCTION}, "image", 422),
        ):
            status, body = _post(server.url, json_numpy.dumps(payload).encode())
            assert (status, body["field"]) == (status_wanted, field), body
        status, body = _post(server.url, b"{not json")
        assert status == 400 and body["field"] == "body"
    finally:
        assert server.terminate() == 0


def test_the_processor_pipeline_is_torchvisions_bicubic_resize_then_normalisation() -> None:
    """The official processor's resize (torchvision ``Resize((224, 224), bicubic, antialias)`` on
    a PIL image) and its no-op for a frame already 224 x 224, checked against torchvision itself."""
    from torchvision import transforms

    resize = transforms.Resize((224, 224), interpolation=transforms.InterpolationMode.BICUBIC, antialias=True)
    for shape in ((256, 256, 3), (180, 320, 3), (224, 224, 3)):
        frame = _frame(5, shape)
        assert np.array_equal(processor_frame(frame), np.asarray(resize(Image.fromarray(frame))))
    square = _frame(6, (224, 224, 3))
    assert processor_frame(square) is square  # no second resampling


def test_raw_frames_take_the_libero_pipeline_in_a_batch_and_the_request_key_is_used(policy: OpenVLAPolicy) -> None:
    model = policy.model
    preparer = Preparer(model)
    engine = Engine(model, policy.unnorm_key, Sessions(model.compressor))

    def local(frame: np.ndarray, key: str, pipeline: str = "processor") -> np.ndarray:
        model.compressor = engine.sessions.fresh()  # the engine leaves its last forward's compressor attached
        return model.predict_action(frame, INSTRUCTION, unnorm_key=key, pipeline=pipeline)

    def served(*bodies: dict[str, Any]) -> list[np.ndarray]:
        items = [preparer(json_numpy.dumps(b).encode()) for b in bodies]
        answers = engine.run(items, [engine.sessions.fresh() for _ in items])
        assert all(a.batch_size == len(items) and a.actions.shape == (1, 7) for a in answers)
        return [a.actions[0] for a in answers]

    frames = [_frame(10), _frame(11)]
    # the pixels: 'prepared' is the processor alone (torchvision's resize, then normalisation),
    # 'raw' the LIBERO eval's pipeline (rotation, JPEG, Lanczos, 90 % crop): they differ
    from torchvision import transforms

    resize = transforms.Resize((224, 224), interpolation=transforms.InterpolationMode.BICUBIC, antialias=True)
    pixels = preparer(json_numpy.dumps({"image": frames[0], "instruction": INSTRUCTION}).encode()).pixel_values
    want = normalize_for_towers(np.asarray(resize(Image.fromarray(frames[0]))), norms=model.processor.tower_norms)
    assert torch.equal(pixels, want)
    raw_pixels = preparer(json_numpy.dumps({"image": frames[0], "instruction": INSTRUCTION,
                                            "image_mode": "raw"}).encode()).pixel_values
    assert torch.equal(raw_pixels, model.processor.encode_images([[frames[0]]], pipeline="libero")[0])
    assert not torch.equal(raw_pixels, pixels)
    raw = served(*({"image": f, "instruction": INSTRUCTION, "image_mode": "raw"} for f in frames))
    for a, f in zip(raw, frames):  # raw: the local predict_action's own (LIBERO) pipeline
        assert np.array_equal(a, local(f, policy.unnorm_key, "libero"))
    # the request's unnorm_key picks the statistics (the tiny model's LIBERO keys are all alike)
    stats = json.loads(json.dumps(model.norm_stats[policy.unnorm_key]))
    stats["action"]["q99"] = [2 * v + 1 for v in stats["action"]["q99"]]
    model.norm_stats["other_stats"] = stats
    try:
        answer = served({"image": frames[0], "instruction": INSTRUCTION, "unnorm_key": "other_stats"})[0]
        assert np.array_equal(answer, local(frames[0], "other_stats"))
        # q99 moved on every dim, so the default key would un-normalise any bin centre of dims 0-5 otherwise
        centres = np.full((1, 7), 0.5)
        assert np.all(model.unnormalize_actions(centres, "other_stats")[0, :6]
                      != model.unnormalize_actions(centres, policy.unnorm_key)[0, :6])
    finally:
        del model.norm_stats["other_stats"]
    with pytest.raises(RequestError, match="image_mode 'raw' would rotate it again"):
        preparer(json_numpy.dumps({"image": _frame(12, (224, 224, 3)), "instruction": "x", "image_mode": "raw"}).encode())


@pytest.mark.parametrize(
    "payload, field, says",
    [
        ({"image": np.zeros((8, 8, 1), np.uint8), "instruction": "x"}, "image", "(H, W, 3) RGB"),
        ({"image": np.zeros((8, 8, 3), np.uint8), "instruction": "x", "state": [0.0] * 8}, "state", "OpenVLA-OFT"),
        ({"image": np.zeros((8, 8, 3), np.uint8), "instruction": "x", "wrist_image": np.zeros((8, 8, 3), np.uint8)},
         "wrist_image", "no wrist image"),
        ({"image": np.zeros((8, 8, 3), np.uint8), "instruction": " "}, "instruction", "non-empty"),
        ({"image": np.zeros((8, 8, 3), np.uint8), "instruction": "x", "unnorm_key": 3}, "unnorm_key", "str"),
        ({"instruction": "x"}, "image", "missing"),
    ],
)
def test_wrong_openvla_payloads_name_their_field(payload: dict[str, Any], field: str, says: str) -> None:
    with pytest.raises(RequestError) as err:
        parse_openvla_request(json_numpy.dumps(payload).encode())
    assert err.value.field == field and says in err.value.message and err.value.status == 422
    with pytest.raises(RequestError) as err:  # {"encoded": ...} with anything beside it
        parse_openvla_request(json.dumps({"encoded": json_numpy.dumps(payload), "image": 1}).encode())
    assert err.value.field == "encoded"


def test_serve_cli_checks_the_family_before_loading() -> None:
    parser = cli.build_parser()
    with pytest.raises(cli.CliError, match="--model openvla with --random-model 'tiny': expected openvla-tiny"):
        validate_serve_args(parser.parse_args(["serve", "--model", "openvla", "--random-model", "tiny"]))
    spec, _ = validate_serve_args(parser.parse_args(["serve", "--random-model", "openvla-tiny"]))
    assert spec.family == "openvla"  # as team-vla eval: the random model names its family


@pytest.mark.parametrize("model, random_model, family", [("openvla", "openvla-tiny", "OpenVLA"),
                                                         ("pi0", "pi0-tiny", "Pi0")])
def test_eval_ray_workers_build_the_named_familys_policy(tmp_path: Any, model: str, random_model: str,
                                                         family: str) -> None:
    """``eval --ray`` builds each actor's policy with :func:`policy_factory`: it used to build an
    OpenVLA-OFT policy for ``--model openvla`` (``openvla-tiny`` was then an unknown name)."""
    from team_vla.cli.eval_ray import policy_factory

    args = cli.build_parser().parse_args(["eval", "--suite", "libero_spatial", "--ray", "--model", model,
                                          "--random-model", random_model, "--method", "none",
                                          "--db", str(tmp_path / "r.sqlite")])
    cli.validate_eval_args(args)
    torch.manual_seed(0)
    built = policy_factory(args, "libero_spatial")()
    assert type(built.model).__name__ == family
    local = build_policy(PolicySpec(family="openvla", suite="libero_spatial", random_model="openvla-tiny", method="none")) \
        if family == "OpenVLA" else None
    if local is not None:
        assert built.info == local.info and "[openvla]" in built.info.model_id
