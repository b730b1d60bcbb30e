"""FLOPs of OpenVLA-OFT (real 7B shape) with and without TEAM, per stage.

Analytic closed forms, checked against torch's FlopCounterMode on the meta device (no
memory, no weights). Token counts are the paper's Table 4 averages (342 / 196 / 151 visual
tokens kept after stage 1 for tau = 0 / 1 / 2) with M = 80 after layer 16, or your own.

    python benchmarks/flops_report.py --json results/flops.json
    python benchmarks/flops_report.py --kept 196 --merge-budget 80 --prompt-tokens 35
"""

from __future__ import annotations

import argparse

from team_vla.flops.oft import (
    oft_analytic_flops,
    oft_counted_flops,
    oft_meta_model,
    team_method_flops,
    token_counts,
)
from team_vla.bench.timing import environment, write_json
from team_vla.models.prismatic.config import OFTConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kept", type=int, nargs="+", default=[342, 196, 151], help="visual tokens after stage 1")
    parser.add_argument("--merge-budget", type=int, default=80, help="visual tokens after the merge (0: no merge)")
    parser.add_argument("--merge-layer", type=int, default=16)
    parser.add_argument("--prompt-tokens", type=int, default=35, help="prompt tokens after BOS (golden input: 35)")
    parser.add_argument("--instruction-tokens", type=int, default=26, help="task-text tokens (anchors, guides)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    model = oft_meta_model(OFTConfig.full_size())
    cfg = model.config
    layers = cfg.text.num_hidden_layers
    visual = cfg.num_images * model.vision_backbone.patches_per_image
    full_len = 1 + visual + 1 + args.prompt_tokens + cfg.chunk * cfg.action_dim + 1
    budget = args.merge_budget or None

    def report(name: str, schedule: list[int], kept: int | None = None) -> dict:
        analytic = oft_analytic_flops(model, schedule)
        counted = oft_counted_flops(model, schedule)
        if kept is not None:  # the method's own cost, in both counts
            guides = args.instruction_tokens + cfg.chunk * cfg.action_dim
            method = team_method_flops(args.instruction_tokens, visual, kept, budget, guides, cfg.text.hidden_size)
            analytic.method = counted.method = method
        rel = abs(analytic.total - counted.total) / counted.total
        return {"name": name, "schedule": schedule, "analytic": analytic.as_dict(), "counted": counted.as_dict(), "rel_diff": rel}

    rows = [report("full", [full_len] * layers)]
    for kept in args.kept:
        rows.append(report(f"team kept={kept} M={budget}", token_counts(full_len, visual, kept, budget, args.merge_layer, layers), kept))
    base = rows[0]["counted"]
    print(f"OpenVLA-OFT 7B, sequence {full_len} tokens ({visual} visual), merge at layer {args.merge_layer}")
    header = f"{'config':<26}{'vision':>9}{'proj':>8}{'backbone':>10}{'head':>8}{'TEAM':>8}{'total':>9}{'% full':>9}{'bb %':>7}{'analytic-counted':>18}"
    print(header + "\n" + "-" * len(header))
    for row in rows:
        c = row["counted"]
        row["percent_of_full"] = 100 * c["total"] / base["total"]
        row["backbone_percent_of_full"] = 100 * c["backbone"] / base["backbone"]
        print(
            f"{row['name']:<26}{c['vision'] / 1e12:>8.3f}T{c['projector'] / 1e12:>7.3f}T{c['backbone'] / 1e12:>9.3f}T"
            f"{c['head'] / 1e12:>7.4f}T{c['method'] / 1e12:>7.4f}T{c['total'] / 1e12:>8.3f}T{row['percent_of_full']:>8.1f}%"
            f"{row['backbone_percent_of_full']:>6.1f}%{row['rel_diff']:>18.2e}"
        )
    print("(paper: TEAM at 39 % of the full model's FLOPs; 'bb %' is the backbone alone; analytic and\n"
          " FlopCounterMode counts agree to the printed relative difference; TEAM's own matmuls in 'TEAM')")
    write_json(args.json, {"benchmark": "flops_report", "rows": rows, "env": environment()})


if __name__ == "__main__":
    main()
