"""TEAM's own cost: stage-1 selection and the stage-2 merge at OpenVLA-OFT's real sizes.

Stage 1: B = 1, V = 2 views of 16 x 16 patches, 30 instruction tokens, D = 4096
(anchors + density expansion + context + the keep mask over the sequence).
Stage 2: merge 200 visual tokens into 80 at D = 4096 (ranking by 86 guides + merge).

    python benchmarks/ops_overhead.py --json results/ops_overhead.json
"""

from __future__ import annotations

import argparse

import torch

from team_vla.bench.timing import environment, time_call, write_json
from team_vla.config import TeamConfig
from team_vla.compress.layout import gather_tokens
from team_vla.compress.team import TeamCompressor
from team_vla.ops import rank_by_guidance, soft_bipartite_merge


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--dtype", choices=["bfloat16", "float32"], default="bfloat16")
    parser.add_argument("--tau", type=float, default=1)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    dtype = getattr(torch, args.dtype)
    g = torch.Generator().manual_seed(0)
    d = 4096

    image = torch.randn(1, 2, 256, d, generator=g).to(dtype)
    text = torch.randn(1, 30, d, generator=g).to(dtype)
    text_mask = torch.ones(1, 30, dtype=torch.bool)
    team = TeamCompressor(TeamConfig.preset("libero_goal", tau=args.tau))
    stage1 = time_call(lambda: team.visual_keep_mask(image, text, text_mask, 16), args.repeats, warmup=10)

    visual = torch.randn(1, 200, d, generator=g).to(dtype)
    guides = torch.randn(1, 30 + 56, d, generator=g).to(dtype)

    def stage2() -> None:
        scores = rank_by_guidance(visual, guides)
        order = torch.argsort(scores, dim=1, descending=True, stable=True)
        soft_bipartite_merge(gather_tokens(visual, order[:, :80]), gather_tokens(visual, order[:, 80:]))

    merge = time_call(stage2, args.repeats, warmup=10)
    total = stage1.median_ms + merge.median_ms
    print(f"device cpu, dtype {args.dtype}, threads {torch.get_num_threads()}, repeats {args.repeats}")
    print(f"stage 1 selection (2x256 patches, 30 text tokens, D=4096): median {stage1.median_ms:.3f} ms  p90 {stage1.p90_ms:.3f} ms")
    print(f"stage 2 merge (200 -> 80 tokens, 86 guides, D=4096):       median {merge.median_ms:.3f} ms  p90 {merge.p90_ms:.3f} ms")
    print(f"together (medians): {total:.3f} ms  (goal on CPU: < 5 ms)")
    write_json(
        args.json,
        {
            "benchmark": "ops_overhead",
            "dtype": args.dtype,
            "tau": args.tau,
            "stage1_selection": stage1.as_dict(),
            "stage2_merge": merge.as_dict(),
            "total_median_ms": total,
            "env": environment(),
        },
    )


if __name__ == "__main__":
    main()
