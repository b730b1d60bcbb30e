"""``team-vla eval``: LIBERO rollouts, here or on Ray workers, stored per episode (resumable)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from team_vla.cli.common import DEFAULT_DB, PROG, CliError, add_compile_argument, check_device, check_method_args
from team_vla.cli.common import int_in, log, parse_buckets
from team_vla.cli.common import parse_shard, parse_tasks
from team_vla.cli.model_args import add_family_argument, add_towers_argument, policy_spec, random_model_help
from team_vla.eval.protocol import DEFAULT_SEED, NUM_INIT_STATES, SUITES


def register(sub: Any) -> None:
    """Add the ``eval`` subcommand to the CLI's subparsers."""
    ev = sub.add_parser(
        "eval",
        help="run LIBERO episodes under the OpenVLA-OFT protocol and store results per episode",
        description="Run LIBERO episodes under the official OpenVLA-OFT protocol. Results go to an SQLite "
        "file as each episode finishes; rerunning the same command resumes.",
    )
    ev.add_argument("--suite", required=True, help=f"one of {', '.join(SUITES)}")
    model = ev.add_mutually_exclusive_group(required=True)
    model.add_argument("--checkpoint", metavar="DIR", help="folder of an OpenVLA-OFT LIBERO checkpoint (read-only)")
    model.add_argument("--random-model", metavar="NAME", help=random_model_help())
    model.add_argument(
        "--server", metavar="URL", action="append",
        help="query a policy served by 'team-vla serve' at URL (sim runs here); with --ray, repeat it to spread the "
        "workers over several servers of the same policy",
    )
    ev.add_argument("--token-file", default=None, help="with --server: file holding the server's bearer token")
    add_family_argument(ev)
    ev.add_argument("--tokenizer", metavar="FILE", default=None, help="pi0: PaliGemma tokenizer.model if the folder has none")
    ev.add_argument(
        "--pi0-option", metavar="KEY=VALUE", action="append", default=None,
        help="pi0: override a checkpoint convention the folder does not state (repeatable): delta_actions=true|false, "
        "state_in_prompt=true|false, prompt_state_dims=8|32; stored in the run key (docs/pi0.md)",
    )
    ev.add_argument(
        "--method", default="team",
        help="compression method: 'team' (default), 'none', 'random', 'uniform', 'fastv', 'sparsevlm', "
        "'efficientvla', 'tome' (see docs/methods.md)",
    )
    ev.add_argument(
        "--option", action="append", default=[], metavar="KEY=VALUE",
        help="a method option, repeatable, e.g. --option keep=196 --option layers=2,6,15 (JSON values work too)",
    )
    ev.add_argument("--preset", default=None, help="TEAM preset (default: the suite's own); --method team only")
    add_towers_argument(ev)
    ev.add_argument("--tasks", default="all", help="task ids: 'all' (default), '0,3', '2-5'")
    ev.add_argument("--trials", type=int, default=NUM_INIT_STATES, help=f"trials per task, 1..{NUM_INIT_STATES}")
    ev.add_argument("--shard", default="0/1", help="run shard i of n (0-based), e.g. 1/4 (default 0/1)")
    ev.add_argument("--db", default=DEFAULT_DB, help=f"SQLite results file (default {DEFAULT_DB})")
    ev.add_argument("--video-dir", default=None, help="write an MP4 of the agent view per failed episode here")
    ev.add_argument("--video-all", action="store_true", help="with --video-dir: keep successful episodes too")
    ev.add_argument("--max-steps", type=int, default=None, help="cap on policy steps per episode (smoke runs)")
    ev.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"base seed (default {DEFAULT_SEED})")
    ev.add_argument("--device", default="cpu", help="torch device, e.g. cpu (default), cuda, cuda:1")
    ev.add_argument("--dtype", default=None, help="bfloat16 (checkpoint default), float32 (random default), float16")
    ev.add_argument("--unnorm-key", default=None, help="action statistics key (default: <suite>_no_noops)")
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_compile_argument(ev, "and warm it up before the first episode; the mode is part of the run key")
    from team_vla.cli.eval_ray import add_ray_arguments

    add_ray_arguments(ev)  # --ray, --workers, --cpus-per-worker, --gpus-per-worker (docs/ray.md)
    ev.set_defaults(func=cmd_eval)


def normalise_servers(args: argparse.Namespace) -> None:
    """``--server`` (repeatable) -> ``args.servers`` (every URL) and ``args.server`` (the first,
    or None): one server for a local run, several only for Ray workers to share."""
    given = getattr(args, "server", None)
    servers = list(given) if isinstance(given, (list, tuple)) else ([given] if given else [])
    if len(set(servers)) != len(servers):
        raise CliError(f"--server: the same URL given twice ({', '.join(servers)})")
    if len(servers) > 1 and getattr(args, "ray", None) is None:
        raise CliError(f"--server given {len(servers)} times: several servers need --ray (its workers share them); "
                       "a local run queries one")
    args.servers = servers
    args.server = servers[0] if servers else None


def validate_eval_args(args: argparse.Namespace) -> Any:
    """Check everything cheap before LIBERO or a model is loaded; returns the EvalPlan."""
    from team_vla.eval.runner import EvalPlan

    normalise_servers(args)
    if args.suite not in SUITES:
        raise CliError(f"--suite {args.suite!r}: unknown suite; expected one of {', '.join(SUITES)}")
    spec = SUITES[args.suite]
    tasks = parse_tasks(args.tasks, spec.num_tasks)
    trials = int_in("--trials", args.trials, 1, NUM_INIT_STATES)
    shard_index, shard_count = parse_shard(args.shard)
    if args.max_steps is not None:
        int_in("--max-steps", args.max_steps, 1, spec.max_steps)
    int_in("--seed", args.seed, 0, 2**31 - 1)
    args.options = check_method_args(args)
    parse_buckets(args)  # --buckets needs --compile (the spec carries the ladder)
    if args.checkpoint is not None:
        folder = Path(args.checkpoint).expanduser()
        if not folder.exists():
            raise CliError(f"--checkpoint {folder}: folder not found")
        if not folder.is_dir():
            raise CliError(f"--checkpoint {folder}: not a folder (expected the checkpoint directory)")
    if args.tokenizer is not None and not Path(args.tokenizer).is_file():
        raise CliError(f"--tokenizer {args.tokenizer}: file not found (PaliGemma's SentencePiece tokenizer.model)")
    if args.dtype is not None and args.dtype not in ("bfloat16", "float32", "float16"):
        raise CliError(f"--dtype {args.dtype!r}: expected bfloat16, float32 or float16")
    args.spec = None if args.server else policy_spec(args, args.suite, args.options)
    if args.video_all and args.video_dir is None:
        raise CliError("--video-all needs --video-dir")
    from team_vla.cli.eval_ray import check_ray_args

    check_ray_args(args)
    check_device(args.device, here=getattr(args, "ray", None) is None)
    if getattr(args, "server", None) is not None:
        from team_vla.cli.eval_server import check_eval_server_args

        check_eval_server_args(args)
    elif getattr(args, "token_file", None) is not None:
        raise CliError("--token-file only applies with --server")
    return EvalPlan(
        suite=args.suite,
        tasks=tasks,
        trials=trials,
        shard_index=shard_index,
        shard_count=shard_count,
        max_steps=args.max_steps,
        seed=args.seed,
    )


def cmd_eval(args: argparse.Namespace) -> int:
    plan = validate_eval_args(args)
    if getattr(args, "ray", None) is not None:  # the same run on Ray actors (docs/ray.md)
        from team_vla.cli.eval_ray import eval_on_ray

        outcome = eval_on_ray(args, plan)
    else:
        outcome = eval_here(args, plan)
    print(eval_summary(plan.suite, outcome, args.db))
    return 0


def eval_here(args: argparse.Namespace, plan: Any) -> Any:
    """The checked run ``plan`` in this process; returns the EvalOutcome."""
    import team_vla
    from team_vla.eval.interrupts import deferred_interrupts
    from team_vla.eval.libero_env import list_tasks
    from team_vla.families import build_policy
    from team_vla.eval.runner import run_eval
    from team_vla.eval.store import ResultStore

    video_dir = None
    if args.video_dir is not None:
        from team_vla.eval.video import check_video_dir, check_video_support

        check_video_support()
        video_dir = check_video_dir(args.video_dir)
    store = ResultStore(args.db)
    try:
        tasks = list_tasks(plan.suite)  # LIBERO problems surface before a model is loaded
        if args.server is not None:  # the model runs in a `team-vla serve` elsewhere
            from team_vla.cli.eval_server import remote_policy_from_args

            policy = remote_policy_from_args(args, plan.suite)
        else:
            policy = build_policy(args.spec, progress=log)
        with deferred_interrupts():  # Ctrl-C / SIGTERM stop at the next safe point
            return run_eval(
                plan,
                policy,
                store,
                version=team_vla.__version__,
                video_dir=video_dir,
                video_all=args.video_all,
                progress=not args.no_progress,
                tasks=tasks,
                log=log,
            )
    finally:
        store.close()


def eval_summary(suite: str, outcome: Any, db: Any) -> str:
    """The line ``team-vla eval`` ends with, local or on Ray: successes, what ran, where it is stored."""
    rate = 100 * outcome.successes / outcome.total if outcome.total else 0.0
    return (
        f"{suite}: {outcome.successes}/{outcome.total} successful ({rate:.1f}%); ran {outcome.ran}, "
        f"{outcome.skipped} already done"
        + (f", {outcome.errors} raised (stored as failures with their errors)" if outcome.errors else "")
        + f"; run {outcome.run_key} in {db} (see: {PROG} report --db {db})"
    )
