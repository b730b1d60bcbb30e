"""Choose the default bucket ladder: padding FLOPs against the graphs a LIBERO suite meets.

A compiled forward is specialised to its sequence widths, so ``model.buckets`` pads every
width to the next rung of a ladder (team_vla.compress.buckets). A coarse ladder means few
graphs to warm up; a fine one wastes few FLOPs on padded slots. This script measures both
for several candidate ladders, over the widths the models really meet:

* the prompts: every task text of the four LIBERO suites (the LIBERO install), through the
  real Llama-2 tokenizer (../shared/reference/llama2_tokenizer) for OpenVLA-OFT and OpenVLA;
  pi0's random model has the synthetic word tokenizer (PaliGemma's tokenizer is not here:
  its counts stand in for PaliGemma's, which splits common English words as little);
* TEAM's kept tokens: each suite's preset on real LIBERO frames (rendered once per task
  and saved: bench.consecutive.render_steps, the fixed action sequence; the frames of
  every 8th env step are the queries), every task text
  of the suite paired with every frame of the suite (one batch per frame), through each
  family's random-weight tiny model at its real token geometry (2 views of 16 x 16 patches;
  2 layers, TEAM merging before layer 1): the widths entering each layer (``last_stats``),
  laid over the full model's layers (stage 1 runs on the embeddings before layer 0 and
  stage 2 keeps its budget, so neither depends on the depth), not timings.

Each query's per-layer widths are priced with the project's analytic FLOPs at the
full-size shape (OpenVLA-OFT 7B, OpenVLA 7B, pi0 3.5B; flops.oft), once as run and once
padded to the ladder (a padded slot costs a real token's projections, MLP and attention).
Per candidate: the FLOPs overhead of the padding (mean over all queries, and the worst
query), the widths met, and the graphs met (distinct (first layer, width) runs: the graphs
a compiled forward would warm up), per suite and over all four. Every query is counted,
so the numbers are exact for this set of frames; no timing is involved.

    python benchmarks/bucket_ladder.py --json docs/bucket_ladder.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from team_vla.config import TeamConfig
from team_vla.compress.buckets import DEFAULT_ALIGN, DEFAULT_RATIO, ladder
from team_vla.compress.layout import bucket_width

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
UNNORM = "libero_spatial_no_noops"
TOKENIZER = Path(__file__).resolve().parents[1] / ".." / "shared" / "reference" / "llama2_tokenizer"
#: (ratio, align) candidates; ratio 1 = plain multiples of align
CANDIDATES = [(1.0, a) for a in (8, 16, 32, 64)] + [(r, a) for r in (1.05, 1.1, 1.15, 1.2, 1.3) for a in (8, 16, 32)]
BUDGET_PCT = 5.0


@dataclass
class Trace:
    """One query's per-layer widths (one sample)."""

    suite: str
    method: str
    seq: list[int]
    kv: list[int] | None
    mlp: list[int] | None


@dataclass
class Family:
    name: str
    model: Any  # the tiny random model that runs (2 layers: TEAM merges before its layer 1)
    price: Any  # (seq, kv, mlp) -> StageFlops at the full-size shape
    top: int  # the full-size model's sequence width (the ladder's top)
    depth: int  # the full-size model's layers
    merge: int  # the full-size model's TEAM merge layer
    traces: list[Trace] = field(default_factory=list)


def at_full_depth(rows: list[list[int]], sample: int, fam: Family) -> list[int] | None:
    """One sample's widths of the 2-layer tiny run laid over the full model's layers: layer 0's
    before the merge layer, layer 1's from it on (TEAM's stage 1 runs before layer 0, from the
    embeddings, and stage 2's width is its budget: neither depends on the depth)."""
    if not rows:
        return None
    return [rows[0][sample]] * fam.merge + [rows[1][sample]] * (fam.depth - fam.merge)


def build_families() -> list[Family]:
    from team_vla.flops.oft import oft_analytic_flops, oft_meta_model
    from team_vla.flops.openvla import openvla_analytic_flops, openvla_meta_model
    from team_vla.flops.pi0 import pi0_analytic_flops
    from team_vla.models.openvla.config import OpenVLAConfig
    from team_vla.models.openvla.model import OpenVLA
    from team_vla.models.openvla_oft import OpenVLAOFT
    from team_vla.models.prismatic.config import OFTConfig
    from team_vla.models.prismatic.processor import OFTProcessor
    from team_vla.models.pi0.config import Pi0Config
    from team_vla.models.pi0.model import Pi0

    import dataclasses

    oft = OpenVLAOFT.random(OFTConfig.tiny(), seed=0)
    oft.processor = OFTProcessor.from_pretrained(TOKENIZER, num_images=2, image_size=oft.vision_backbone.image_size)
    vla = OpenVLA.random(OpenVLAConfig.tiny(), seed=0)
    vla.processor = OFTProcessor.from_pretrained(TOKENIZER, num_images=1, image_size=vla.vision_backbone.image_size)
    tiny = Pi0Config.tiny()
    pi0 = Pi0.random(tiny.with_(vlm=dataclasses.replace(tiny.vlm, depth=2), expert=dataclasses.replace(tiny.expert, depth=2)))
    for m in (oft, vla, pi0):
        if m.num_backbone_layers != 2:
            raise RuntimeError(f"{type(m).__name__}'s tiny preset has {m.num_backbone_layers} layers, this script needs 2")
    oft7, vla7, pi0_cfg = oft_meta_model(OFTConfig.full_size()), openvla_meta_model(OpenVLAConfig.full_size()), Pi0Config.pi0()
    with torch.device("meta"):
        pi0_full = Pi0(pi0_cfg)
    return [
        Family("openvla_oft", oft, lambda s, k, m: oft_analytic_flops(oft7, s, k, m), oft7.sequence_width(),
               oft7.num_backbone_layers, team_preset(oft7, "libero_spatial").merge_layer),
        Family("openvla", vla, lambda s, k, m: openvla_analytic_flops(vla7, s, k, m), vla7.sequence_width(),
               vla7.num_backbone_layers, team_preset(vla7, "libero_spatial").merge_layer),
        Family("pi0", pi0, lambda s, k, m: pi0_analytic_flops(pi0_cfg, 2, s, k, m), pi0_full.sequence_width(),
               pi0_full.num_backbone_layers, team_preset(pi0_full, "libero_spatial").merge_layer),
    ]


def team_preset(model: Any, suite: str) -> TeamConfig:
    """The suite's TEAM preset as ``model`` applies it (OpenVLA scales the budget to its one view)."""
    own = getattr(model, "team_preset", None)
    return own(suite) if own is not None else TeamConfig.preset(suite)


def query(family: Family, frame: dict[str, np.ndarray], texts: list[str]) -> None:
    """One batch: the frame with each of ``texts`` (a batch row's widths equal its single run's)."""
    m, n = family.model, len(texts)
    proprio = np.repeat(frame["proprio"][None], n, axis=0)
    if family.name == "openvla_oft":
        m.predict_action([[frame["agent"], frame["wrist"]]] * n, texts, proprio, unnorm_key=UNNORM)
    elif family.name == "openvla":
        m.predict_action([frame["agent"]] * n, texts, unnorm_key=UNNORM)
    else:
        m.predict_action([[frame["agent"], frame["wrist"]]] * n, texts, proprio, generator=torch.Generator().manual_seed(0))


def collect(families: list[Family], frames_dir: Path, suites: list[str], tasks: list[int], queries: int) -> dict[str, Any]:
    from team_vla.bench.consecutive import STRIDE, load_steps
    from team_vla.compress.api import compress
    from team_vla.eval.libero_env import list_tasks

    texts = {s: [t.language for t in list_tasks(s)] for s in suites}
    frames: dict[str, list[dict[str, np.ndarray]]] = {}
    for s in suites:
        frames[s] = []
        for task in tasks:
            data = load_steps(frames_dir / f"{s}_{task}.npz", queries, s, task)  # every env step
            frames[s] += [{k: data[k][i * STRIDE] for k in ("agent", "wrist", "proprio")} for i in range(queries)]
    for fam in families:
        t0 = time.time()
        for s in suites:
            for method in ("none", "team"):
                # the plain model's widths depend on the text only: one frame
                compress(fam.model, None if method == "none" else team_preset(fam.model, s).replace(merge_layer=1))
                for f in frames[s][:1] if method == "none" else frames[s]:
                    query(fam, f, texts[s])
                    st = fam.model.last_stats
                    for b in range(len(texts[s])):
                        fam.traces.append(Trace(s, method, at_full_depth(st.seq_len_per_layer, b, fam),  # type: ignore[arg-type]
                                                at_full_depth(st.kv_len_per_layer, b, fam), None))
        print(f"{fam.name}: {len(fam.traces)} queries in {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
    return {"texts": {s: len(v) for s, v in texts.items()}, "frames_per_suite": len(tasks) * queries}


def pad(rows: list[int] | None, ladder_: tuple[int, ...] | None) -> list[int] | None:
    if rows is None or ladder_ is None:
        return rows
    return [bucket_width(n, ladder_) if n else 0 for n in rows]


def graphs(seq: list[int]) -> set[tuple[int, int]]:
    """(first layer, width) of each run of layers at one width."""
    return {(i, w) for i, w in enumerate(seq) if i == 0 or seq[i - 1] != w}


def evaluate(fam: Family, ladder_: tuple[int, ...] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for method in ("none", "team", "all"):
        traces = [t for t in fam.traces if method in ("all", t.method)]
        run = padded = run_bb = padded_bb = 0.0
        worst = 0.0
        suites = sorted({t.suite for t in traces})
        per_suite: dict[str, set[tuple[int, int]]] = {s: set() for s in suites}
        widths: dict[str, set[int]] = {s: set() for s in suites}
        for t in traces:
            a = fam.price(t.seq, t.kv, t.mlp)
            ps = pad(t.seq, ladder_)
            b = fam.price(ps, pad(t.kv, ladder_), pad(t.mlp, ladder_))
            run, padded = run + a.total, padded + b.total
            run_bb, padded_bb = run_bb + sum(a.backbone_layers), padded_bb + sum(b.backbone_layers)
            worst = max(worst, b.total / a.total - 1)
            per_suite[t.suite] |= graphs([w for w in ps if w])
            widths[t.suite] |= {w for w in ps if w}
        every = set().union(*per_suite.values())
        out[method] = {
            "queries": len(traces),
            "flops_overhead_pct": 100 * (padded / run - 1),
            "backbone_overhead_pct": 100 * (padded_bb / run_bb - 1),
            "worst_query_overhead_pct": 100 * worst,
            "graphs_met": len(every),
            "graphs_met_per_suite": {s: len(g) for s, g in per_suite.items()},
            "widths_met": len(set().union(*widths.values())),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames-dir", default="results/bucket_frames", help="rendered LIBERO queries (made if missing)")
    p.add_argument("--suites", default=",".join(SUITES))
    p.add_argument("--tasks", default="0,5", help="tasks of each suite whose frames are rendered")
    p.add_argument("--queries", type=int, default=4, help="query frames per task (8 env steps apart)")
    p.add_argument("--json", default="results/bucket_ladder.json")
    args = p.parse_args(argv)
    torch.manual_seed(0)
    t0 = time.time()
    families = build_families()
    info = collect(families, Path(args.frames_dir), args.suites.split(","), [int(t) for t in args.tasks.split(",")],
                   args.queries)
    candidates: list[tuple[str, float | None, int | None]] = [("none (no padding)", None, None)]
    candidates += [(f"ratio {r:g}, align {a}" if r > 1 else f"multiples of {a}", r, a) for r, a in CANDIDATES]
    rows = []
    for label, r, a in candidates:
        row: dict[str, Any] = {"candidate": label, "ratio": r, "align": a, "families": {}}
        for fam in families:
            lad = None if r is None else ladder(fam.top, r, a)
            row["families"][fam.name] = {"ladder_size": None if lad is None else len(lad), **evaluate(fam, lad)}
        rows.append(row)
    result = {
        "command": "python benchmarks/" + Path(__file__).name + " " + " ".join(argv if argv is not None else sys.argv[1:]),
        "default_when_run": {"ratio": DEFAULT_RATIO, "align": DEFAULT_ALIGN},
        "budget_pct": BUDGET_PCT,
        "seconds": time.time() - t0,
        "tops": {f.name: f.top for f in families},
        **info,
        "rows": rows,
    }
    result["choice"] = choose(rows)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1))
    print(table(result))
    print(f"choice: {result['choice']['candidate']}")
    return 0


def choose(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The ladder to default to: among the candidates whose padding costs under BUDGET_PCT of
    the FLOPs (mean over the queries) for every family, with and without TEAM, the one that
    meets the fewest graphs over all families and suites (ties: the fewer rungs, which bound
    a warm-up that compiles every rung)."""
    def fits(row: dict[str, Any]) -> bool:
        return row["ratio"] is not None and all(
            fam[m]["flops_overhead_pct"] < BUDGET_PCT for fam in row["families"].values() for m in ("none", "team")
        )

    def cost(row: dict[str, Any]) -> tuple[int, int]:
        fams = row["families"].values()
        return sum(f["all"]["graphs_met"] for f in fams), sum(f["ladder_size"] for f in fams)

    best = min((r for r in rows if fits(r)), key=cost)
    return {"candidate": best["candidate"], "ratio": best["ratio"], "align": best["align"]}


def table(result: dict[str, Any]) -> str:
    fams = list(result["tops"])
    head = "| ladder | " + " | ".join(f"{f}: rungs / FLOPs + % (worst) / graphs all (max per suite)" for f in fams) + " |"
    lines = [head, "|---" * (1 + len(fams)) + "|"]
    for row in result["rows"]:
        cells = []
        for f in fams:
            r = row["families"][f]
            a = r["all"]
            cells.append(f"{r['ladder_size'] or '-'} / {a['flops_overhead_pct']:.2f} ({a['worst_query_overhead_pct']:.1f}) / "
                         f"{a['graphs_met']} ({max(a['graphs_met_per_suite'].values())})")
        lines.append(f"| {row['candidate']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
