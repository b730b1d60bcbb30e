"""Every registered family on every surface, through each surface's real entry point.

Parametrised over ``team_vla.families.available()`` x {eval, serve, bench, viz, ablate}: a
family registered later is picked up with no edit here. Each case runs the family's tiny
random model: ``eval`` one capped LIBERO episode into a results store, ``serve`` a real
``team-vla serve`` process answering a request of its own payload's client, ``bench`` a
table whose method row has a FLOPs %, ``viz`` the PNG of the kept tokens of every view the
family has, ``ablate`` one row of a study that applies to the family. The default run
keeps one case per family and one per surface (the cheapest measured); the others join CI's
slow pass.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from team_vla import cli, families
from team_vla.cli.families_table import SURFACES, surface_table

FAMILIES = tuple(families.available())
INSTRUCTION = "put the bowl on the plate"


#: the default run's cases: per surface the family measured cheapest there (durations of one
#: run of the whole grid on the shared 2-core machine, load ~10: oft-viz 1.1 s, openvla-bench
#: 0.5 s, pi0-serve 6.5 s, pi0-ablate 11.2 s, pi05-eval 11.7 s; the others 0.3-31 s)
MEASURED_CHEAPEST = {("oft", "viz"), ("openvla", "bench"), ("pi0", "serve"), ("pi0", "ablate"), ("pi05", "eval")}


def _default_cases() -> set[tuple[str, str]]:
    """Every surface once and every family at least once: the measured set, plus ``bench`` for
    a family registered after it (under 1 s for each family but OpenVLA-OFT's 7B-shaped table)."""
    known = {f for f, _ in MEASURED_CHEAPEST}
    extra = {(f, "bench") for f in FAMILIES if f not in known}
    return {c for c in MEASURED_CHEAPEST if c[0] in FAMILIES} | extra


CASES = [
    pytest.param(f, s, id=f"{f}-{s}", marks=() if (f, s) in _default_cases() else pytest.mark.slow)
    for f in FAMILIES for s in SURFACES
]


def _frames(seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.kron(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), np.ones((16, 16, 1), np.uint8))
            for _ in range(2)]


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    rc = cli.main(argv)
    out = capsys.readouterr()
    assert rc == 0, out.err[-3000:]
    return out.out


def check_eval(entry: Any, tmp: Path, capsys: pytest.CaptureFixture[str]) -> None:
    db = tmp / "eval.sqlite"
    out = _run(["eval", "--suite", "libero_spatial", "--random-model", entry.tiny, "--tasks", "0", "--trials", "1",
                "--max-steps", "2", "--db", str(db), "--no-progress"], capsys)
    assert "libero_spatial: 0/1 successful" in out or "libero_spatial: 1/1 successful" in out
    with sqlite3.connect(db) as con:
        con.row_factory = sqlite3.Row
        (row,) = con.execute("SELECT e.status, e.steps, e.num_queries, r.model_id FROM episodes e JOIN runs r "
                             "USING (run_key)").fetchall()
    assert row["status"] == "finished" and row["steps"] == 2 and row["num_queries"] >= 1
    assert row["model_id"].startswith(f"random:{entry.tiny}:seed=0")


def check_serve(entry: Any, tmp: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from team_vla.serve.client import PolicyClient
    from team_vla.serve.payloads import PAYLOADS, payload
    from team_vla.serve.process import ServerProcess

    if entry.wire not in PAYLOADS:  # the README's table says "no"; the server refuses by name, before loading
        assert cli.main(["serve", "--random-model", entry.tiny, "--protocol", "json"]) == 2
        assert f"has no '{entry.wire}' JSON payload yet" in capsys.readouterr().err
        return
    # our JSON payloads over HTTP (pi0's other protocol, openpi's websocket one: tests/test_serve_openpi.py)
    server = ServerProcess("--random-model", entry.tiny, "--suite", "libero_spatial", "--method", "team", "--protocol",
                           "json")
    try:
        client = PolicyClient(server.url)
        info = client.info()
        assert info["family"] == entry.name and info["model_id"].startswith(f"random:{entry.tiny}")
        chunk = payload(entry.wire).ask(client, _frames(), INSTRUCTION, np.zeros(8), "episode-1")
        assert chunk.ndim == 2 and chunk.shape[0] == info["chunk"] and chunk.shape[1] == 7
        assert np.all(np.isfinite(chunk)) and client.last_stats["kept_stage1"] > 0
    finally:
        assert server.terminate() == 0


def check_bench(entry: Any, tmp: Path, capsys: pytest.CaptureFixture[str]) -> None:
    oft = entry.name == "oft"  # OpenVLA-OFT's own table: FLOPs % at the 7B shape, the 32-layer probe's traces
    _run(["bench", "--model", entry.name, "--config", "tiny", "--methods", "uniform" if oft else "team", "--repeats",
          "1", "--warmup", "0", "--out", str(tmp)], capsys)
    if oft:
        rows = {r["config"]: r["flops_percent_7b"] for r in json.loads((tmp / "bench.json").read_text())["rows"]}
        method = "uniform_default"
    else:  # any other family: through its policy, FLOPs % at the timed model's shape
        rows = {r["config"]: r["flops_percent"] for r in json.loads((tmp / f"bench_{entry.name}.json").read_text())["rows"]}
        method = "team_libero_spatial"
    assert rows["full"] == pytest.approx(100.0)
    assert 0 < rows[method] < 100  # the method keeps fewer visual tokens: fewer FLOPs


def check_viz(entry: Any, tmp: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from PIL import Image

    pictures = []
    for i, frame in enumerate(_frames()[: len(entry.views)]):
        pictures.append(tmp / f"view{i}.png")
        Image.fromarray(frame).save(pictures[-1])
    argv = ["viz", "--frame", str(pictures[0]), "--instruction", INSTRUCTION, "--random-model", entry.tiny,
            "--out", str(tmp / "viz")]
    if len(pictures) > 1:
        argv[3:3] = ["--wrist", str(pictures[1])]
    _run(argv, capsys)
    summary = json.loads((tmp / "viz" / "viz.json").read_text())
    assert summary["views"] == list(entry.views)
    kept = summary["team"]["counts"]["kept_stage1"]
    assert len(kept) == len(entry.views) and all(k > 0 for k in kept)  # TEAM's kept set on every view
    with Image.open(tmp / "viz" / "team.png") as png:
        assert png.size == tuple(summary["files"]["team"]["size"]) and png.getextrema() != ((0, 0),) * 3


def check_ablate(entry: Any, tmp: Path, capsys: pytest.CaptureFixture[str]) -> None:
    study = "tau" if entry.studies is None or "tau" in entry.studies else entry.studies[0]
    row = {"tau": "tau=1", "budget": "M=80", "layer": "merge@8", "components": "top-80"}[study]
    _run(["ablate", "--study", study, "--suite", "libero_spatial", "--random-model", entry.tiny, "--rows", row,
          "--tasks", "0", "--trials", "1", "--max-steps", "1", "--db", str(tmp / "ablate.sqlite"), "--out", str(tmp),
          "--no-progress"], capsys)
    (result,) = json.loads((tmp / f"ablate_{study}_libero_spatial.json").read_text())["rows"]
    assert result["key"] == row and result["episodes"] == 1 and result["kept_stage1"] > 0


CHECKS = {"eval": check_eval, "serve": check_serve, "bench": check_bench, "viz": check_viz, "ablate": check_ablate}


@pytest.mark.usefixtures("one_torch_thread")
@pytest.mark.parametrize("family, surface", CASES)
def test_every_family_runs_on_every_surface(family: str, surface: str, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    CHECKS[surface](families.get(family), tmp_path, capsys)


def test_the_grid_covers_every_family_and_surface_in_the_default_run() -> None:
    fast = _default_cases()
    assert {f for f, _ in fast} == set(FAMILIES) and {s for _, s in fast} == set(SURFACES)
    assert set(CHECKS) == set(SURFACES)


def test_the_readme_table_is_the_registry_s() -> None:
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    start, end = "<!-- families-table: generated by team_vla.cli.families_table.surface_table() -->", \
        "<!-- /families-table -->"
    assert start in readme and end in readme
    assert readme.split(start, 1)[1].split(end, 1)[0].strip("\n") + "\n" == surface_table()
