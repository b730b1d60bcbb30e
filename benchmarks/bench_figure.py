"""Draw ``speedup_vs_flops.png`` from a stored ``team-vla bench`` result, without measuring.

    python benchmarks/bench_figure.py docs/bench-7b/bench.json docs/bench-7b/speedup_vs_flops.png

Each configuration's measured speed-up (``predict_action``; hollow: the backbone alone)
against its FLOPs % of the full model, beside the FLOPs-ideal curve 100 / FLOPs %; the
same figure ``team-vla bench`` writes with every new run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from team_vla.bench.command import draw_speedup  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bench_json", type=Path, help="a bench.json that team-vla bench wrote")
    parser.add_argument("png", type=Path, help="where the figure goes")
    args = parser.parse_args(argv)
    draw_speedup(json.loads(args.bench_json.read_text()), args.png)
    print(f"wrote {args.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
