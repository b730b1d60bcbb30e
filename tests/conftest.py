"""Shared fixtures: the golden folder and official-format checkpoint folders written once."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest


def golden_path() -> Path:
    """``$TEAM_VLA_GOLDEN_DIR``, else ``<repo>/../shared/reference/oft_golden``."""
    env = os.environ.get("TEAM_VLA_GOLDEN_DIR")
    if env:
        return Path(env)
    return reference_path("oft_golden")


def reference_path(name: str) -> Path:
    """``<repo>/../shared/reference/<name>`` (the project's shared reference material)."""
    return Path(__file__).resolve().parents[1] / ".." / "shared" / "reference" / name


@pytest.fixture(scope="session")
def llama2_tokenizer_dir() -> Path:
    """The real Llama-2 tokenizer files as OFT checkpoints ship them; fails (never skips) when missing."""
    path = reference_path("llama2_tokenizer")
    if not (path / "tokenizer.json").is_file():
        pytest.fail(f"the real tokenizer is not at {path}: put shared/ beside the repository", pytrace=False)
    return path


@pytest.fixture(scope="session")
def golden_dir() -> Path:
    """The golden folder; a test that needs it fails (never skips) when it is missing."""
    path = golden_path()
    if not (path / "README.md").is_file():
        pytest.fail(
            f"golden data not found at {path}: put shared/ beside the repository or set TEAM_VLA_GOLDEN_DIR",
            pytrace=False,
        )
    return path


@pytest.fixture(scope="session")
def tf_frames(golden_dir: Path) -> dict:
    """The official TensorFlow image pipeline's output at every step (``preprocess_tf.npz``)."""
    import numpy as np

    with np.load(golden_dir / "preprocess_tf.npz") as data:
        return {k: data[k] for k in data.files}


def _write_case(golden: Path, case: str, folder: Path) -> Path:
    from team_vla.models.prismatic.recipe import write_official_checkpoint

    cfg = json.loads((golden / f"config_{case}.json").read_text())
    return write_official_checkpoint(
        folder,
        cfg["state_dict"],
        json.loads((golden / f"checkpoint_config_{case}.json").read_text()),
        json.loads((golden / "norm_stats.json").read_text()),
        shards=2,
    )


@pytest.fixture(scope="session")
def write_golden_case(golden_dir: Path):
    """``write(case, folder) -> folder``: a golden case's recipe weights as an official folder."""
    return lambda case, folder: _write_case(golden_dir, case, Path(folder))


@pytest.fixture(scope="session")
def small_checkpoint(golden_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Recipe weights of the golden ``small`` case as an official checkpoint folder (no tokenizer)."""
    return _write_case(golden_dir, "small", tmp_path_factory.mktemp("oft_small"))


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``OFTConfig.tiny()`` with recipe weights (= ``OpenVLAOFT.random(tiny, seed=0)``), 2 shards."""
    from team_vla.models.openvla_oft import OFTConfig, write_official_checkpoint
    from team_vla.models.openvla_oft.model import model_names_shapes
    from team_vla.models.prismatic.stats import synthetic_libero_stats

    config = OFTConfig.tiny()
    return write_official_checkpoint(
        tmp_path_factory.mktemp("oft_tiny"),
        model_names_shapes(config),
        config.to_checkpoint_dict(),
        synthetic_libero_stats(),
        shards=2,
    )


# ---------------------------------------------------------------------- original OpenVLA
def openvla_golden_path() -> Path:
    """``$TEAM_VLA_OPENVLA_GOLDEN_DIR``, else ``<repo>/../shared/reference/openvla_golden``."""
    env = os.environ.get("TEAM_VLA_OPENVLA_GOLDEN_DIR")
    return Path(env) if env else reference_path("openvla_golden")


def present_golden(path: Path, what: str, env: str) -> Path:
    """``path`` if it holds a golden README, else the test fails (never skips), naming ``env``."""
    if not (path / "README.md").is_file():
        pytest.fail(f"{what} golden data not found at {path}: put shared/ beside the repository or set {env}",
                    pytrace=False)
    return path


@pytest.fixture(scope="session")
def openvla_golden_dir() -> Path:
    """The OpenVLA golden folder; a test that needs it fails (never skips) when it is missing."""
    return present_golden(openvla_golden_path(), "OpenVLA", "TEAM_VLA_OPENVLA_GOLDEN_DIR")


def write_openvla_case(golden: Path, case: str, folder: Path) -> Path:
    """A golden case's recipe weights (the action rows of ``lm_head`` scaled as its config
    says) as an official OpenVLA folder: sharded safetensors, config.json, statistics."""
    import torch

    from team_vla.models.prismatic.recipe import write_official_checkpoint

    cfg = json.loads((golden / f"config_{case}.json").read_text())
    scale = cfg.get("lm_head_action_rows_scale")

    def adjust(name: str, t: "torch.Tensor") -> "torch.Tensor":
        if scale and name == "language_model.lm_head.weight":
            t = t.clone()
            t[scale["rows"][0] : scale["rows"][1]] *= scale["factor"]
        return t

    return write_official_checkpoint(
        folder,
        cfg["state_dict"],
        json.loads((golden / f"checkpoint_config_{case}.json").read_text()),
        json.loads((golden / "norm_stats.json").read_text()),
        shards=2,
        heads=False,
        adjust=adjust,
    )


@pytest.fixture(scope="session")
def openvla_case(openvla_golden_dir: Path, tmp_path_factory: pytest.TempPathFactory):
    """``case -> folder``: the golden case written once per session as an official folder."""
    folders: dict[str, Path] = {}

    def get(case: str) -> Path:
        if case not in folders:
            folders[case] = write_openvla_case(openvla_golden_dir, case, tmp_path_factory.mktemp(f"openvla_{case}"))
        return folders[case]

    return get


# ---------------------------------------------------------------------- hypothesis profiles
# The default run stays fast; CI adds a pass with ``--hypothesis-profile=deep`` (>= 1000
# examples per property). Tests set no max_examples of their own, so the profile decides.
from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile("default", max_examples=40, deadline=None)  # as the ops tests had
settings.register_profile(
    "deep", max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("default")


@pytest.fixture(scope="module")
def small():
    """A 8-layer tiny OFT (real token geometry) and one sample's inputs."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from methods_helpers import batch_inputs, single, small_model

    model = small_model(8)
    return model, single(batch_inputs(model, 1), 0)


# ---------------------------------------------------------------------- pi0 / pi0.5
def pi0_golden_path() -> Path:
    """``$TEAM_VLA_PI0_GOLDEN_DIR``, else ``<repo>/../shared/reference/pi0_golden``."""
    env = os.environ.get("TEAM_VLA_PI0_GOLDEN_DIR")
    return Path(env) if env else reference_path("pi0_golden")


@pytest.fixture(scope="session")
def pi0_golden_dir() -> Path:
    """The pi0 golden folder; a test that needs it fails (never skips) when it is missing."""
    return present_golden(pi0_golden_path(), "pi0", "TEAM_VLA_PI0_GOLDEN_DIR")


@pytest.fixture(scope="session")
def pi0_golden(pi0_golden_dir: Path):
    """``load(case) -> GoldenCase`` (config, tensors, recipe model), cached per case."""
    from team_vla.models.pi0.golden import load_golden_case

    cache: dict = {}

    def load(case: str):
        if case not in cache:
            cache[case] = load_golden_case(pi0_golden_dir, case)
        return cache[case]

    return load


@pytest.fixture(scope="session")
def lerobot_golden(pi0_golden_dir: Path):
    """``load(case) -> LeRobotGoldenCase`` from ``<pi0 golden>/lerobot`` (same layout under
    ``$TEAM_VLA_PI0_GOLDEN_DIR``), cached per case."""
    from team_vla.models.pi0.golden import load_lerobot_case

    cache: dict = {}

    def load(case: str):
        if case not in cache:
            cache[case] = load_lerobot_case(pi0_golden_dir / "lerobot", case)
        return cache[case]

    return load


@pytest.fixture
def one_torch_thread():
    """Small models on one thread: with a second busy process on 2 cores, two OpenMP threads
    made a tiny pi0 call ~25x slower (17.8 s vs 0.66 s measured); results are unchanged
    (golden README: 1 vs 2 threads differ by <= 1e-7)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
