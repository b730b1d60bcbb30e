"""The ``team-vla`` command line: ``eval`` (LIBERO rollouts) and ``report`` (their results).

Bad input gets one line on stderr (``team-vla: error: ...``) and exit status 2, never a
traceback (set ``TEAM_VLA_DEBUG=1`` to see one); an interrupted eval (Ctrl-C, SIGTERM)
exits 130 and resumes when the same command is rerun.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

from team_vla.eval.protocol import DEFAULT_SEED, NUM_INIT_STATES, SUITES

if __name__ == "__main__":  # `python -m team_vla.cli`: one module, so `from team_vla.cli import CliError` matches
    sys.modules.setdefault("team_vla.cli", sys.modules[__name__])

PROG = "team-vla"
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
DEFAULT_DB = "team-vla-results.sqlite"
PRESETS = ("libero_spatial", "libero_object", "libero_goal", "libero_10")


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


# ---------------------------------------------------------------------- argument parsing
def parse_tasks(text: str, num_tasks: int) -> tuple[int, ...]:
    """``"all"``, ``"0,3"`` or ``"2-5"`` (mixable: ``"0,4-6"``) -> sorted unique task ids."""
    text = text.strip()
    if text == "all":
        return tuple(range(num_tasks))
    ids: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise CliError(f"--tasks {text!r}: expected 'all' or ids like '0,3' or '2-5', got {part!r}")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if lo > hi:
            raise CliError(f"--tasks {text!r}: range {part!r} runs backwards")
        ids.update(range(lo, hi + 1))
    bad = sorted(i for i in ids if not 0 <= i < num_tasks)
    if bad:
        raise CliError(f"--tasks: task id {bad[0]} is out of range; expected 0..{num_tasks - 1}")
    return tuple(sorted(ids))


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` with 0 <= i < n -> (i, n)."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if not m:
        raise CliError(f"--shard {text!r}: expected i/n with 0 <= i < n, e.g. 0/4")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not 0 <= i < n:
        raise CliError(f"--shard {text!r}: expected i/n with n >= 1 and 0 <= i < n (0-based), got i={i}, n={n}")
    return i, n


def parse_option_value(text: str) -> Any:
    """``196`` -> 196, ``0.5`` -> 0.5, ``true``/``false``/``none``, ``2,6,15`` -> (2, 6, 15),
    JSON (``[2, 6]``, ``"x"``), anything else stays a string."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        if "," in text:
            return tuple(parse_option_value(p) for p in text.split(",") if p.strip())
        return text
    return tuple(value) if isinstance(value, list) else value


def parse_options(items: Sequence[str]) -> dict[str, Any]:
    """``["keep=196", "query=last"]`` -> ``{"keep": 196, "query": "last"}``."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise CliError(f"--option {item!r}: expected KEY=VALUE, e.g. --option keep=196")
        if key in out:
            raise CliError(f"--option {key!r} given twice")
        if key == "preset":
            raise CliError("--option preset=...: use --preset")
        out[key] = parse_option_value(value)
    return out


def check_method_args(args: argparse.Namespace) -> dict[str, Any]:
    """``--method``, ``--option`` and ``--preset`` (eval and serve): the parsed options, checked
    against the registry before anything heavy loads."""
    from team_vla.compress.api import make_options, registry

    methods = registry()
    if args.method not in methods:
        raise CliError(f"--method {args.method!r}: unknown method; expected one of {', '.join(methods)}")
    options = parse_options(args.option)
    try:
        make_options(args.method, **options)  # unknown or bad options fail here
    except ValueError as e:
        raise CliError(f"--option: {e}") from None
    if args.preset is not None:
        if args.method != "team":
            raise CliError("--preset only applies to --method team")
        if args.preset not in PRESETS:
            raise CliError(f"--preset {args.preset!r}: expected one of {', '.join(PRESETS)}")
    return options


def _int_in(name: str, value: int, low: int, high: int | None = None) -> int:
    if value < low or (high is not None and value > high):
        allowed = f"{low}..{high}" if high is not None else f">= {low}"
        raise CliError(f"{name} {value}: expected {allowed}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description="TEAM (Token Expand-And-Merge) for Vision-Language-Action policies"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    ev = sub.add_parser(
        "eval",
        help="run LIBERO episodes under the OpenVLA-OFT protocol and store results per episode",
        description="Run LIBERO episodes under the official OpenVLA-OFT protocol. Results go to an SQLite "
        "file as each episode finishes; rerunning the same command resumes.",
    )
    ev.add_argument("--suite", required=True, help=f"one of {', '.join(SUITES)}")
    model = ev.add_mutually_exclusive_group(required=True)
    model.add_argument("--checkpoint", metavar="DIR", help="folder of an OpenVLA-OFT LIBERO checkpoint (read-only)")
    model.add_argument(
        "--random-model", metavar="NAME", help="random weights, no files needed: 'tiny' (OFT), 'pi0-tiny', 'pi05-tiny'"
    )
    model.add_argument(
        "--server", metavar="URL", action="append",
        help="query a policy served by 'team-vla serve' at URL (sim runs here); with --ray, repeat it to spread the "
        "workers over several servers of the same policy",
    )
    ev.add_argument("--token-file", default=None, help="with --server: file holding the server's bearer token")
    ev.add_argument("--model", default="oft", help="model family: 'oft' (default), 'pi0' or 'pi05' (openpi protocol)")
    ev.add_argument("--tokenizer", metavar="FILE", default=None, help="pi0: PaliGemma tokenizer.model if the folder has none")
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
    from team_vla.eval.distributed import add_ray_arguments

    add_ray_arguments(ev)  # --ray, --workers, --cpus-per-worker, --gpus-per-worker (docs/ray.md)
    ev.set_defaults(func=cmd_eval)

    rep = sub.add_parser("report", help="success rate, latency and kept tokens per task and suite")
    rep.add_argument(
        "--db", action="append", default=None,
        help=f"SQLite results file (default {DEFAULT_DB}); repeat to merge the files of separate shard runs",
    )
    rep.add_argument("--json", action="store_true", help="print JSON instead of tables")
    rep.set_defaults(func=cmd_report)

    # ------------------------------------------------------------------ more subcommands
    # The lead registers further subcommands (``demo``, ``bench``, ...) here, each as
    #   p = sub.add_parser("name", help=...); p.add_argument(...); p.set_defaults(func=cmd_name)
    # where ``cmd_name(args) -> int`` raises CliError for bad input.
    from team_vla import quickstart
    from team_vla.bench import ablate as ablate_cli
    from team_vla.bench import command as bench_cli
    from team_vla.serve import cli as serve_cli
    from team_vla.viz import command as viz_command

    quickstart.register(sub)
    serve_cli.register(sub)
    viz_command.register(sub)
    ablate_cli.register(sub)
    bench_cli.register(sub)
    for register in EXTRA_SUBCOMMANDS:
        register(sub)
    return parser


#: callables ``register(subparsers)`` adding more subcommands (see build_parser)
EXTRA_SUBCOMMANDS: list[Callable[[Any], None]] = []


# ---------------------------------------------------------------------- eval
def _check_device(device: str, here: bool = True) -> None:
    """``here``: the model runs in this process (with --ray it runs on the workers' devices)."""
    if not re.fullmatch(r"cpu|cuda(:\d+)?|mps", device):
        raise CliError(f"--device {device!r}: expected cpu, cuda, cuda:N or mps")
    if here and device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise CliError(f"--device {device}: CUDA is not available on this machine")
        index = int(device.split(":")[1]) if ":" in device else 0
        if index >= torch.cuda.device_count():
            raise CliError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) (0-based)")


def _normalise_servers(args: argparse.Namespace) -> None:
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

    _normalise_servers(args)
    if args.suite not in SUITES:
        raise CliError(f"--suite {args.suite!r}: unknown suite; expected one of {', '.join(SUITES)}")
    spec = SUITES[args.suite]
    tasks = parse_tasks(args.tasks, spec.num_tasks)
    trials = _int_in("--trials", args.trials, 1, NUM_INIT_STATES)
    shard_index, shard_count = parse_shard(args.shard)
    if args.max_steps is not None:
        _int_in("--max-steps", args.max_steps, 1, spec.max_steps)
    _int_in("--seed", args.seed, 0, 2**31 - 1)
    args.options = check_method_args(args)
    if args.checkpoint is not None:
        folder = Path(args.checkpoint).expanduser()
        if not folder.exists():
            raise CliError(f"--checkpoint {folder}: folder not found")
        if not folder.is_dir():
            raise CliError(f"--checkpoint {folder}: not a folder (expected the checkpoint directory)")
    from team_vla.eval.pi0_policy import PI0_MODELS, RANDOM_PI0_MODELS

    if args.model not in ("oft",) + PI0_MODELS:
        raise CliError(f"--model {args.model!r}: expected oft, {', '.join(PI0_MODELS)}")
    if args.random_model is not None:
        from team_vla.eval.policy import RANDOM_MODELS

        if args.random_model not in RANDOM_MODELS + RANDOM_PI0_MODELS:
            raise CliError(
                f"--random-model {args.random_model!r}: expected one of {', '.join(RANDOM_MODELS + RANDOM_PI0_MODELS)}"
            )
    pi0_family = args.model in PI0_MODELS or (args.random_model or "").startswith("pi0")
    if pi0_family and args.unnorm_key is not None:
        raise CliError("--unnorm-key applies to OpenVLA-OFT; a pi0 folder carries one set of norm stats (assets/<id>/)")
    if args.tokenizer is not None and not Path(args.tokenizer).is_file():
        raise CliError(f"--tokenizer {args.tokenizer}: file not found (PaliGemma's SentencePiece tokenizer.model)")
    if args.video_all and args.video_dir is None:
        raise CliError("--video-all needs --video-dir")
    if args.dtype is not None and args.dtype not in ("bfloat16", "float32", "float16"):
        raise CliError(f"--dtype {args.dtype!r}: expected bfloat16, float32 or float16")
    from team_vla.eval.distributed import check_ray_args

    check_ray_args(args)
    _check_device(args.device, here=getattr(args, "ray", None) is None)
    if getattr(args, "server", None) is not None:
        from team_vla.serve.client import check_eval_server_args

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


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def cmd_eval(args: argparse.Namespace) -> int:
    if getattr(args, "ray", None) is not None:  # the same run on Ray actors (docs/ray.md)
        from team_vla.eval.distributed import cmd_eval_ray

        return cmd_eval_ray(args)
    import team_vla
    from team_vla.eval.interrupts import deferred_interrupts
    from team_vla.eval.libero_env import list_tasks
    from team_vla.eval.policy import build_policy
    from team_vla.eval.runner import run_eval
    from team_vla.eval.store import ResultStore

    plan = validate_eval_args(args)
    video_dir = None
    if args.video_dir is not None:
        from team_vla.eval.video import check_video_dir, check_video_support

        check_video_support()
        video_dir = check_video_dir(args.video_dir)
    store = ResultStore(args.db)
    try:
        tasks = list_tasks(plan.suite)  # LIBERO problems surface before a model is loaded
        if args.server is not None:  # the model runs in a `team-vla serve` elsewhere
            from team_vla.serve.client import remote_policy_from_args

            policy = remote_policy_from_args(args, plan.suite)
        elif args.model in ("pi0", "pi05") or (args.random_model or "").startswith("pi0"):
            from team_vla.eval.pi0_policy import build_pi0_policy

            policy = build_pi0_policy(
                suite=plan.suite,
                model=None if args.model == "oft" else args.model,
                checkpoint=args.checkpoint,
                random_model=args.random_model,
                method=args.method,
                preset=args.preset,
                options=args.options,
                device=args.device,
                dtype=args.dtype,
                tokenizer=args.tokenizer,
            )
        else:
            policy = build_policy(
                suite=plan.suite,
                checkpoint=args.checkpoint,
                random_model=args.random_model,
                method=args.method,
                preset=args.preset,
                options=args.options,
                device=args.device,
                dtype=args.dtype,
                unnorm_key=args.unnorm_key,
            )
        with deferred_interrupts():  # Ctrl-C / SIGTERM stop at the next safe point
            outcome = run_eval(
                plan,
                policy,
                store,
                version=team_vla.__version__,
                video_dir=video_dir,
                video_all=args.video_all,
                progress=not args.no_progress,
                tasks=tasks,
                log=_log,
            )
    finally:
        store.close()
    print(eval_summary(plan.suite, outcome, args.db))
    return 0


def eval_summary(suite: str, outcome: Any, db: Any) -> str:
    """The line ``team-vla eval`` ends with, local or on Ray: successes, what ran, where it is stored."""
    rate = 100 * outcome.successes / outcome.total if outcome.total else 0.0
    return (
        f"{suite}: {outcome.successes}/{outcome.total} successful ({rate:.1f}%); ran {outcome.ran}, "
        f"{outcome.skipped} already done"
        + (f", {outcome.errors} raised (stored as failures with their errors)" if outcome.errors else "")
        + f"; run {outcome.run_key} in {db} (see: {PROG} report --db {db})"
    )


# ---------------------------------------------------------------------- report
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


# ---------------------------------------------------------------------- entry point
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


if __name__ == "__main__":
    sys.exit(main())
