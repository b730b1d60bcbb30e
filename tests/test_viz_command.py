"""``team-vla viz`` end to end: it writes its files, the PNGs have their size and are not
blank, a known bright patch in each view lights the same cell in the figure, a LIBERO
scene is the protocol's first observation, and bad input fails before a model loads."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from team_vla import cli
from team_vla.compress.base import Compressor, SequenceState
from team_vla.compress.wrappers.kept_trace import trace_kept
from team_vla.eval import libero_env
from team_vla.eval.protocol import NOOP_ACTION, NUM_NOOP_STEPS, episode_seed
from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT
from team_vla.viz import overlay as ov
from team_vla.viz.figures import TEAM_COLUMNS, figure_size_px, method_figure
from team_vla.viz.scene import displayed_frames, query, scene_from_libero, scene_from_pngs

S, G = 224, 16
INSTRUCTION = "pick up the black bowl between the plate and the ramekin and place it on the plate"


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models on one thread (conftest's ``one_torch_thread``, for a whole module)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def raw_rows(cell: int) -> tuple[int, int]:
    """Rows (or columns) of an upright 224-pixel picture that the official pipeline puts
    inside patch row ``cell``, worked out by hand: resizing 224 to 224 is the identity, and
    the 90 %-area centre crop samples output pixel y at ``y1 (n - 1) + y side (n - 1) /
    (n - 1)`` with ``side = sqrt(0.9)``, ``y1 = (1 - side) / 2``; one pixel of margin
    each side (JPEG blur)."""
    side = math.sqrt(0.9)
    y1 = (1 - side) / 2 * (S - 1)
    lo = y1 + side * 14 * cell
    hi = y1 + side * (14 * cell + 13)
    return math.ceil(lo) + 1, math.floor(hi) - 1


def bright_frame(r: int, c: int, level: int = 90) -> np.ndarray:
    """A flat grey upright picture with one white block where patch (r, c) will be."""
    frame = np.full((S, S, 3), level, dtype=np.uint8)
    (t, b), (lo, hi) = raw_rows(r), raw_rows(c)
    frame[t : b + 1, lo : hi + 1] = 255
    return frame


class BrightestPatch(Compressor):
    """Keeps, per view, the one patch whose pixels (as the towers read them) are brightest."""

    name = "brightest"

    def before_backbone(self, state: SequenceState) -> SequenceState:
        lay = state.layout
        pv = state.extras["pixel_values"].float()  # (1, 6 V, S, S): per view, DINOv2 RGB first
        v, g, s = lay.num_views, lay.grid, pv.shape[-1]
        light = pv.reshape(1, v, 6, s, s)[:, :, :3].mean(dim=2)
        per_patch = light.reshape(1, v, g, s // g, g, s // g).mean(dim=(3, 5)).reshape(1, v, g * g)
        best = per_patch.argmax(dim=-1)[0]  # (V,)
        keep = ~lay.visual | (lay.patches == best[lay.views.clamp(min=0)])
        return state.select(keep & lay.valid)


def _cell_mean(png: np.ndarray, box: tuple[float, float, float, float], r: int, c: int) -> float:
    left, top, right, bottom = box
    sx, sy = (right - left) / S, (bottom - top) / S
    t, b, lo, hi = ov.cell_box(S, G, r, c)
    crop = png[math.ceil(top + (t + 4) * sy) : math.floor(top + (b - 4) * sy),
               math.ceil(left + (lo + 4) * sx) : math.floor(left + (hi - 4) * sx)]
    assert crop.size
    return float(crop.mean())


def test_a_bright_patch_lights_its_cell_in_both_views(tmp_path, one_thread):
    """White blocks placed (by hand arithmetic) in patch (2, 13) of the agent picture and
    (12, 3) of the wrist picture: a method that keeps each view's brightest patch keeps
    exactly those patch ids, and the saved figure shows those cells lit, their neighbours
    dark, in both rows."""
    cells = [(2, 13), (12, 3)]
    model = OpenVLAOFT.random(OFTConfig.tiny(), seed=0)
    scene = scene_from_pngs([bright_frame(*cells[0]), bright_frame(*cells[1])], INSTRUCTION, "synthetic")
    visual_in, points = trace_kept(model, BrightestPatch(), query(model, scene))
    assert len(points) == 1 and points[0].layer == 0
    for v, (r, c) in enumerate(cells):
        assert np.flatnonzero(points[0].kept[v]).tolist() == [r * G + c]
    frames = displayed_frames(scene, model)
    rendered = method_figure(frames, visual_in, points, ["brightest patch", "test"], ["agent", "wrist"], tmp_path / "b.png")
    png = np.asarray(Image.open(rendered.path).convert("RGB"))
    for v, (r, c) in enumerate(cells):
        box = rendered.boxes[(v, 1)]
        assert _cell_mean(png, box, r, c) > 200
        for rr, cc in [(r - 1, c), (r + 1, c), (r, c - 1), cells[1 - v]]:
            assert _cell_mean(png, box, rr, cc) < 30  # 0.12 x grey 90, or 0.12 x white at most


@pytest.fixture(scope="module")
def viz_run(tmp_path_factory, one_thread):
    """One ``team-vla viz`` run on two PNGs with FastV and SparseVLM next to TEAM."""
    folder = tmp_path_factory.mktemp("viz")
    rng = np.random.default_rng(0)
    pictures = []
    for name in ("agent.png", "wrist.png"):
        small = rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)
        Image.fromarray(np.kron(small, np.ones((32, 32, 1), np.uint8))).save(folder / name)  # 256 x 256 blocks
        pictures.append(str(folder / name))
    out = folder / "out"
    rc = cli.main(
        ["viz", "--frame", pictures[0], "--wrist", pictures[1], "--instruction", INSTRUCTION, "--random-model", "tiny",
         "--method", "fastv", "sparsevlm", "--out", str(out)]
    )
    return rc, out


def test_viz_writes_its_files(viz_run):
    rc, out = viz_run
    assert rc == 0
    assert sorted(p.name for p in out.iterdir()) == ["kept_fastv.png", "kept_sparsevlm.png", "team.png", "viz.json"]
    summary = json.loads((out / "viz.json").read_text())
    assert summary["random_weights"] is True and summary["instruction"] == INSTRUCTION
    team = summary["team"]
    counts = team["counts"]
    assert sum(counts["context"]) == 51 and counts["after_merge"] == 50  # libero_spatial: u = 0.1, M = 50
    merge = team["merge"]
    assert len(merge["sources"]) == 50 and len(merge["sources"]) + len(merge["targets"]) == sum(counts["kept_stage1"])
    for v in range(2):
        assert set(team["anchors"][v]) <= set(team["expanded"][v]) <= set(team["kept_stage1"][v])
    assert [pt["layer"] for pt in summary["methods"]["fastv"]["points"]] == [1]
    assert summary["methods"]["fastv"]["points"][0]["count"] == 256


def test_pngs_have_their_size_and_are_not_blank(viz_run):
    _, out = viz_run
    summary = json.loads((out / "viz.json").read_text())
    columns = {"team": TEAM_COLUMNS}
    for name in ("fastv", "sparsevlm"):
        columns[f"kept_{name}"] = 1 + len(summary["methods"][name]["points"])
    for name, cols in columns.items():
        png = np.asarray(Image.open(out / summary["files"][name]["path"]).convert("RGB")).astype(np.float32)
        assert png.shape[1::-1] == figure_size_px(cols, 2) == tuple(summary["files"][name]["size"])
        assert (png < 250).any(axis=2).mean() > 0.3  # far from a white page
        for panel in summary["files"][name]["panels"]:
            left, top, right, bottom = (int(x) for x in panel["box"])
            crop = png[top + 2 : bottom - 2, left + 2 : right - 2]
            assert crop.std() > 10, (name, panel)  # every panel holds a picture, not a flat fill


def test_viz_needs_the_wrist_view_for_a_two_view_model(tmp_path, capsys, one_thread):
    Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(tmp_path / "a.png")
    rc = cli.main(["viz", "--frame", str(tmp_path / "a.png"), "--instruction", "open the drawer", "--random-model", "tiny",
                   "--out", str(tmp_path / "o")])
    assert rc == 2 and "give --wrist PNG as well" in capsys.readouterr().err


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--frame", "{png}", "--random-model", "tiny"], "--frame needs --instruction"),
        (["--suite", "libero_spatial", "--random-model", "tiny"], "--suite needs --task"),
        (["--suite", "libero_spatial", "--task", "10", "--random-model", "tiny"], "--task 10: expected 0..9"),
        (["--suite", "libero_100", "--task", "0", "--random-model", "tiny"], "unknown suite"),
        (["--frame", "{png}", "--instruction", "x", "--random-model", "big"], "--random-model 'big': expected one of tiny, openvla-tiny"),
        (["--frame", "missing.png", "--instruction", "x", "--random-model", "tiny"], "file not found"),
        (["--frame", "{png}", "--instruction", "x", "--random-model", "tiny", "--method", "nope"], "--method 'nope'"),
        (["--frame", "{png}", "--instruction", "x", "--random-model", "tiny", "--method", "fastv",
          "--option", "fastv.keep=0"], "--option (fastv)"),
        (["--frame", "{png}", "--instruction", "x", "--random-model", "tiny", "--option", "tome.r=3"], "is not drawn"),
        (["--frame", "{png}", "--instruction", "x", "--random-model", "tiny", "--option", "tau=-1"], "tau"),
        (["--frame", "{png}", "--instruction", "x", "--random-model", "tiny", "--preset", "x"], "--preset 'x'"),
    ],
)
def test_bad_input_fails_before_a_model_loads(tmp_path, capsys, monkeypatch, extra, message):
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "f.png")
    monkeypatch.setattr(OpenVLAOFT, "random", classmethod(lambda *a, **k: pytest.fail("a model was built")))
    argv = ["viz"] + [a.replace("{png}", str(tmp_path / "f.png")) for a in extra] + ["--out", str(tmp_path / "o")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("team-vla: error:") and message in err, err


class FakeEnv:
    """Records what the protocol does to it; observations carry the step count in the frames."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.steps = 0

    def obs(self) -> dict:
        agent = np.full((256, 256, 3), self.steps, dtype=np.uint8)
        return {
            "agentview_image": agent,
            "robot0_eye_in_hand_image": 255 - agent,
            "robot0_eef_pos": np.array([0.1, 0.2, 0.3]),
            "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
            "robot0_gripper_qpos": np.array([0.04, -0.04]),
        }

    def seed(self, s: int) -> None:
        self.calls.append(("seed", s))

    def reset(self) -> None:
        self.calls.append(("reset",))

    def set_init_state(self, state: np.ndarray) -> dict:
        self.calls.append(("init", state.tolist()))
        return self.obs()

    def step(self, action: list) -> tuple:
        self.calls.append(("step", tuple(action)))
        self.steps += 1
        return self.obs(), 0.0, False, {}

    def close(self) -> None:
        self.calls.append(("close",))


def test_libero_scene_is_the_first_query_of_trial_0(monkeypatch):
    """Episode seed of trial 0, reset, initial state 0, the 10 no-ops, then the frames and
    state of that observation and the task's own instruction; the env is closed."""
    task = libero_env.TaskInfo("libero_goal", 3, "t", "open the top drawer and put the bowl inside", Path("b"), Path("i"))
    inits = np.arange(50 * 4, dtype=np.float64).reshape(50, 4)
    monkeypatch.setattr(libero_env, "get_task", lambda suite, tid: task if (suite, tid) == ("libero_goal", 3) else None)
    monkeypatch.setattr(libero_env, "load_init_states", lambda t: inits)
    env = FakeEnv()
    scene = scene_from_libero("libero_goal", 3, env_factory=lambda t: env)
    seed = episode_seed(7, "libero_goal", 3, 0)
    assert env.calls[:3] == [("seed", seed), ("reset",), ("init", inits[0].tolist())]
    assert env.calls[3:] == [("step", NOOP_ACTION)] * NUM_NOOP_STEPS + [("close",)]
    assert scene.instruction == task.language
    assert (scene.raw[0] == NUM_NOOP_STEPS).all() and (scene.raw[1] == 255 - NUM_NOOP_STEPS).all()
    np.testing.assert_allclose(scene.proprio, [0.1, 0.2, 0.3, 0, 0, 0, 0.04, -0.04])
    assert "libero_goal task 3" in scene.source


def test_viz_reads_a_checkpoint_folder(tiny_checkpoint, llama2_tokenizer_dir, tmp_path, one_thread):
    """--checkpoint: an official-format folder (tiny recipe weights + the real Llama-2
    tokenizer) loads and the figure is labelled with the folder,
    not with the random-weights caption."""
    import shutil

    folder = shutil.copytree(tiny_checkpoint, tmp_path / "ckpt")
    for name in ("tokenizer.json", "tokenizer_config.json", "special_tokens_map.json", "tokenizer.model"):
        if (llama2_tokenizer_dir / name).is_file():
            shutil.copy(llama2_tokenizer_dir / name, folder / name)
    picture = tmp_path / "f.png"
    Image.fromarray(np.random.default_rng(1).integers(0, 256, (128, 128, 3), dtype=np.uint8)).save(picture)
    out = tmp_path / "out"
    rc = cli.main(["viz", "--frame", str(picture), "--wrist", str(picture), "--instruction", "open the top drawer",
                   "--checkpoint", str(folder), "--dtype", "float32", "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "viz.json").read_text())
    assert summary["random_weights"] is False and summary["model"] == "checkpoint ckpt"
    assert summary["team"]["counts"]["after_merge"] == 50 and sum(summary["team"]["counts"]["anchors"]) > 0
    assert (out / "team.png").is_file()
