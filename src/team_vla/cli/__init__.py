"""The ``team-vla`` command line: the parser on top of one module per subcommand.

Bad input gets one line on stderr (``team-vla: error: ...``) and exit status 2, never a
traceback (set ``TEAM_VLA_DEBUG=1`` to see one); an interrupted eval (Ctrl-C, SIGTERM)
exits 130 and resumes when the same command is rerun.

Layout (imports point down only): :mod:`team_vla.cli.common` (``CliError``, exit codes,
the shared argument checks) at the bottom; the subcommands above it, one module each with a
``register(subparsers)`` (``cli/<name>_command.py``: eval, report, quickstart, serve, viz,
ablate, bench; eval's ``--ray`` and ``--server`` parts in ``cli/eval_ray.py`` and
``cli/eval_server.py``); this parser on top. A subcommand module never imports this one,
and nothing below ``cli/`` imports ``cli/`` (``tests/test_import_graph.py``).
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any, Callable, Sequence

from team_vla.cli.common import (  # noqa: F401  (the command line's public names, re-exported)
    DEFAULT_DB,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    PRESETS,
    PROG,
    CliError,
    check_device,
    check_method_args,
    int_in,
    parse_option_value,
    parse_options,
    parse_shard,
    parse_tasks,
)
from team_vla.cli.eval_command import cmd_eval, eval_summary, validate_eval_args  # noqa: F401
from team_vla.cli.report_command import cmd_report  # noqa: F401

#: callables ``register(subparsers)`` adding more subcommands (see build_parser)
EXTRA_SUBCOMMANDS: list[Callable[[Any], None]] = []


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description="TEAM (Token Expand-And-Merge) for Vision-Language-Action policies"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    # Each subcommand module adds itself as
    #   p = sub.add_parser("name", help=...); p.add_argument(...); p.set_defaults(func=cmd_name)
    # where ``cmd_name(args) -> int`` raises CliError for bad input. Imported here, not at the
    # top: importing team_vla.cli.common (which runs this package's __init__ first) must not
    # pull in the subcommands that import it.
    from team_vla.cli import quickstart_command as quickstart
    from team_vla.cli import ablate_command as ablate_cli
    from team_vla.cli import bench_command as bench_cli
    from team_vla.cli import eval_command, report_command
    from team_vla.cli import serve_command as serve_cli
    from team_vla.cli import viz_command

    eval_command.register(sub)
    report_command.register(sub)
    quickstart.register(sub)
    serve_cli.register(sub)
    viz_command.register(sub)
    ablate_cli.register(sub)
    bench_cli.register(sub)
    for register in EXTRA_SUBCOMMANDS:
        register(sub)
    return parser


def _user_errors() -> tuple[type[BaseException], ...]:
    from team_vla.eval.libero_env import LiberoUnavailable

    return (CliError, ValueError, FileNotFoundError, LiberoUnavailable)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (``sys.exit(main())``)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(
            f"{PROG}: interrupted; finished episodes are stored, rerun the same command to resume",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    except _user_errors() as err:
        if os.environ.get("TEAM_VLA_DEBUG"):
            raise
        msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"{PROG}: error: {msg}", file=sys.stderr)
        return EXIT_USAGE
