"""``team-vla report``: success rate, latency and kept tokens of stored runs."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from team_vla.cli.common import DEFAULT_DB, CliError


def register(sub: Any) -> None:
    """Add the ``report`` subcommand to the CLI's subparsers."""
    rep = sub.add_parser("report", help="success rate, latency and kept tokens per task and suite")
    rep.add_argument(
        "--db", action="append", default=None,
        help=f"SQLite results file (default {DEFAULT_DB}); repeat to merge the files of separate shard runs",
    )
    rep.add_argument("--json", action="store_true", help="print JSON instead of tables")
    rep.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    from team_vla.eval.report import format_report, open_results, summarize

    paths = [Path(p).expanduser() for p in (args.db or [DEFAULT_DB])]
    for path in paths:
        if not path.is_file():
            raise CliError(f"--db {path}: results database not found")
    store = open_results(paths)
    try:
        summary = summarize(store)
    finally:
        store.close()
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_report(summary), end="")
    return 0
