"""What a newcomer's Ray mistakes print: one line, exit status 2, no traceback, no hang.

No cluster is started: ``--ray auto`` runs Ray's own discovery for real (with this
machine's other clusters hidden from it, as other developers' runs may hold some); a
version mismatch is Ray's own error (its own check, fed another cluster's versions);
the free-CPU check sees what ``ray.available_resources()`` would say of a busy cluster.
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest

from team_vla import cli
from team_vla.eval import ray_pool
from team_vla.eval.ray_connection import import_ray
from team_vla.eval.ray_pool import RayOptions, free_resources, worker_count

ray = import_ray(loopback=True)  # as `--ray` imports it (a local cluster of a later test listens on 127.0.0.1)



def _eval(tmp_path: Path, *extra: str) -> list[str]:
    return ["eval", "--suite", "libero_spatial", "--random-model", "tiny", "--tasks", "0", "--trials", "1",
            "--no-progress", "--db", str(tmp_path / "r.sqlite"), *extra]


def _one_line_error(capfd: pytest.CaptureFixture[str]) -> str:
    """The run's whole stderr (file descriptor 2: Ray's own C++ logging included), one line."""
    err = capfd.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("team-vla: error: "), err
    return lines[0]


@pytest.fixture
def no_cluster_here(monkeypatch: pytest.MonkeyPatch) -> None:
    """Ray finds no cluster on this machine (no $RAY_ADDRESS, no `ray start` record, no GCS process)."""
    from ray._private import services

    def no_gcs_process() -> set[str]:
        return set()

    no_gcs_process.cache_clear = lambda: None  # type: ignore[attr-defined]  # ray.init clears Ray's cache
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    monkeypatch.setattr(services, "find_gcs_addresses", no_gcs_process)
    monkeypatch.setattr(services, "find_bootstrap_address", lambda temp_dir: None)


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ray_auto_without_a_cluster_says_what_auto_means(
    tmp_path: Path, no_cluster_here: None, capfd: pytest.CaptureFixture[str]
) -> None:
    assert not ray.is_initialized()
    assert cli.main(_eval(tmp_path, "--ray", "auto")) == cli.EXIT_USAGE  # Ray's real ray.init(address="auto")
    line = _one_line_error(capfd)
    assert line.startswith("team-vla: error: --ray auto: no Ray cluster runs on this machine ('auto' joins")
    assert "`ray start --head`" in line and "plain --ray for a local cluster" in line
    assert not ray.is_initialized()


@pytest.mark.parametrize(
    ("address", "message"),
    [
        ("127.0.0.1:{closed}", "--ray 127.0.0.1:{closed}: no Ray head node answers at 127.0.0.1:{closed} ("),
        ("ray://127.0.0.1:{closed}", "no Ray head node answers at 127.0.0.1:{closed}"),
        ("no-such-head.invalid:6379", "--ray no-such-head.invalid:6379: host 'no-such-head.invalid' is not known"),
    ],
)
def test_a_head_node_address_that_does_not_answer_fails_at_once(
    address: str, message: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    closed = _closed_port()
    monkeypatch.setattr(ray, "init", lambda **kw: pytest.fail("ray.init waits minutes for a missing head node"))
    assert cli.main(_eval(tmp_path, "--ray", address.format(closed=closed))) == cli.EXIT_USAGE
    line = _one_line_error(capfd)
    assert message.format(closed=closed) in line and "`ray start --head`" in line


def test_a_stale_ray_address_is_probed_for_auto_too(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    closed = _closed_port()
    monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{closed}")
    monkeypatch.setattr(ray, "init", lambda **kw: pytest.fail("ray.init waits minutes for a missing head node"))
    assert cli.main(_eval(tmp_path, "--ray", "auto")) == cli.EXIT_USAGE
    assert f"--ray auto ($RAY_ADDRESS) 127.0.0.1:{closed}: no Ray head node answers" in _one_line_error(capfd)


@pytest.mark.parametrize("address", ["head", "head:0", "http://head:8265"])
def test_a_malformed_address_is_refused_before_anything_starts(
    address: str, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(_eval(tmp_path, "--ray", address)) == cli.EXIT_USAGE
    line = _one_line_error(capfd)
    assert f"--ray {address!r}: expected nothing (a local cluster), 'auto' or a head node's HOST:PORT" in line
    assert not (tmp_path / "r.sqlite").exists()


def test_a_cluster_of_another_ray_version_is_one_line_saying_what_to_install(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    from ray._private.utils import check_version_info

    def init_against_an_older_cluster(**kwargs: object) -> None:  # Ray's own check and message
        check_version_info({"ray_version": "2.9.3", "python_version": "3.10.12"}, "node 10.0.0.5")

    monkeypatch.setattr(ray, "init", init_against_an_older_cluster)
    with socket.socket() as head:  # something answers at the address
        head.bind(("127.0.0.1", 0))
        head.listen()
        port = head.getsockname()[1]
        assert cli.main(_eval(tmp_path, "--ray", f"127.0.0.1:{port}")) == cli.EXIT_USAGE
    line = _one_line_error(capfd)
    assert f"--ray 127.0.0.1:{port}: the cluster runs Ray 2.9.3 on Python 3.10.12, this process Ray {ray.__version__}" in line
    assert "pip install 'ray==2.9.3'" in line


def test_no_free_cpus_for_the_workers_is_an_error_not_a_silent_wait(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    calls: list[str] = []
    monkeypatch.setattr(ray, "init", lambda **kw: calls.append("init"))
    monkeypatch.setattr(ray, "shutdown", lambda: calls.append("shutdown"))
    monkeypatch.setattr(ray, "cluster_resources", lambda: {"CPU": 2.0})
    monkeypatch.setattr(ray, "available_resources", lambda: {"CPU": 0.5})  # other jobs hold 1.5 CPU
    monkeypatch.setattr(ray_pool, "FREE_WAIT_S", 0.3)  # they keep holding it past the grace period
    assert cli.main(_eval(tmp_path, "--ray", "auto", "--workers", "2")) == cli.EXIT_USAGE
    line = _one_line_error(capfd)
    assert "--workers 2: no Ray worker can start now: one asks for 1 CPU and 0 GPU, the cluster has 0.5 of 2 CPU" in line
    assert calls == ["init", "shutdown"]  # it connected, saw no room, and let go


def test_worker_count_refuses_only_when_no_worker_fits_what_is_free() -> None:
    busy = {"CPU": 3.0}
    assert worker_count(RayOptions(workers=5), {"CPU": 8.0}, episodes=100, free=busy) == 5  # 3 start, 2 wait
    assert worker_count(RayOptions(), {"CPU": 8.0}, episodes=100, free=busy) == 8
    with pytest.raises(ValueError, match=r"^--ray: no Ray worker can start now: one asks for 4 CPU"):
        worker_count(RayOptions(cpus_per_worker=4), {"CPU": 8.0}, episodes=100, free=busy)
    with pytest.raises(ValueError, match="1 GPU, the cluster has 3 of 8 CPU and 0 of 1 GPU free"):
        worker_count(RayOptions(gpus_per_worker=1), {"CPU": 8.0, "GPU": 1.0}, episodes=100, free=busy)


def test_resources_an_ended_run_still_holds_are_waited_for_not_refused() -> None:
    """A rerun right after a Ctrl-C: the interrupted run's actor gives its CPU back to Ray's
    resource view a moment after its process is gone; the driver waits for it."""

    class ReleasingRay:
        readings = [{"CPU": 0.0}, {"CPU": 0.0}, {"CPU": 2.0}]

        def available_resources(self) -> dict[str, float]:
            return self.readings.pop(0) if len(self.readings) > 1 else self.readings[0]

    free = free_resources(ReleasingRay(), RayOptions(workers=1), wait_s=10)
    assert free == {"CPU": 2.0}
    assert worker_count(RayOptions(workers=1), {"CPU": 2.0}, episodes=1, free=free) == 1

    class BusyRay:
        def available_resources(self) -> dict[str, float]:
            return {"CPU": 0.5, "GPU": 0.0}

    t0 = time.monotonic()
    assert free_resources(BusyRay(), RayOptions(workers=1), wait_s=0.3) == {"CPU": 0.5, "GPU": 0.0}
    assert time.monotonic() - t0 < 5  # bounded: then worker_count says none fits
