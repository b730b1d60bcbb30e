"""``team-vla quickstart``: the embedded default run, end to end, with no files needed.

A random-weight tiny OpenVLA-OFT (the real 2 x 16 x 16 token geometry) drives one real
LIBERO episode, capped, with TEAM and once more without compression, both stored in one
SQLite file, then the report. It exercises exactly what a run with real weights does
(``team-vla eval --checkpoint DIR ...``), only smaller.
"""

from __future__ import annotations

import argparse
from typing import Any

from team_vla.cli.common import PROG

DEFAULT_DB = "results/quickstart.db"


def register(sub: Any) -> None:
    p = sub.add_parser(
        "quickstart",
        help="short real LIBERO run on a random tiny model: TEAM vs no compression, then the report",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--suite", default="libero_spatial")
    p.add_argument("--task", default="0", help="task id (default 0)")
    p.add_argument("--max-steps", type=int, default=40, help="policy steps per episode (default 40)")
    p.add_argument("--db", default=DEFAULT_DB, help=f"SQLite results file (default {DEFAULT_DB})")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_quickstart)


def cmd_quickstart(args: argparse.Namespace) -> int:
    common = [
        "--suite", args.suite, "--random-model", "tiny", "--tasks", str(args.task), "--trials", "1",
        "--max-steps", str(args.max_steps), "--db", args.db,
    ]  # fmt: skip
    if args.no_progress:
        common.append("--no-progress")
    for method in ("team", "none"):
        print(f"== {PROG} eval --method {method} {' '.join(common)}", flush=True)
        run_subcommand(["eval", "--method", method, *common])
    print(f"== {PROG} report --db {args.db}", flush=True)
    return run_subcommand(["report", "--db", args.db])


def run_subcommand(argv: list[str]) -> int:
    """``team-vla eval|report ARGS`` in this process, its errors left to the command line's
    handler (the quickstart sits below the parser: it registers only the two it drives)."""
    from team_vla.cli import eval_command, report_command

    parser = argparse.ArgumentParser(prog=PROG)
    sub = parser.add_subparsers(dest="command", required=True)
    eval_command.register(sub)
    report_command.register(sub)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)
