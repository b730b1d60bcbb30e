"""``team-vla eval --ray``'s command line: its flags, their checks, the actors' policy factory
and the driver's run (:mod:`team_vla.eval.distributed` runs the episodes on Ray)."""

from __future__ import annotations

import argparse
import functools
import sys
from typing import Any, Callable

from team_vla.cli.common import CliError
from team_vla.eval.distributed import EpisodeAborted, run_eval_ray
from team_vla.eval.ray_connection import RayConnectError, RayUnavailable, connect, import_ray, split_address
from team_vla.eval.ray_pool import RayOptions, WorkerStartError


def add_ray_arguments(parser: argparse.ArgumentParser) -> None:
    """``--ray [auto|ADDRESS]``, ``--workers``, ``--cpus-per-worker``, ``--gpus-per-worker``."""
    parser.add_argument(
        "--ray", nargs="?", const="local", default=None, metavar="auto|ADDRESS",
        help="run the episodes on Ray actors: alone, a local cluster on this machine; 'auto', the cluster this "
        "machine belongs to; or a head node's HOST:PORT (needs the 'ray' extra; see docs/ray.md)",
    )
    parser.add_argument("--workers", type=int, default=None, help="with --ray: actors (default: as many as fit)")
    parser.add_argument("--cpus-per-worker", type=float, default=None, help="with --ray: CPUs per actor (default 1)")
    parser.add_argument("--gpus-per-worker", type=float, default=None, help="with --ray: GPUs per actor (default 0)")


def check_ray_args(args: argparse.Namespace) -> RayOptions | None:
    """The actors' options with ``--ray``, None without (then the other Ray options are refused)."""

    flags = {"--workers": "workers", "--cpus-per-worker": "cpus_per_worker", "--gpus-per-worker": "gpus_per_worker"}
    given = [flag for flag, name in flags.items() if getattr(args, name, None) is not None]
    if getattr(args, "ray", None) is None:
        if given:
            raise CliError(f"{given[0]} only applies with --ray")
        return None
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers {args.workers}: expected >= 1")
    if args.cpus_per_worker is not None and not args.cpus_per_worker > 0:
        raise CliError(f"--cpus-per-worker {args.cpus_per_worker:g}: expected > 0")
    if args.gpus_per_worker is not None and not args.gpus_per_worker >= 0:
        raise CliError(f"--gpus-per-worker {args.gpus_per_worker:g}: expected >= 0")
    if not args.ray.strip():
        raise CliError("--ray '': expected nothing, 'auto' or a head node's HOST:PORT")
    if args.ray not in ("local", "auto"):
        try:
            split_address(args.ray)
        except ValueError as err:
            raise CliError(str(err)) from None
    if args.video_dir is not None:
        raise CliError("--video-dir does not work with --ray (each worker would write on its own node)")
    return RayOptions(
        workers=args.workers,
        cpus_per_worker=1.0 if args.cpus_per_worker is None else args.cpus_per_worker,
        gpus_per_worker=0.0 if args.gpus_per_worker is None else args.gpus_per_worker,
    )


def policy_factory(args: argparse.Namespace, suite: str) -> Callable[[], Any] | list[Callable[[], Any]]:
    """A picklable callable that builds, on an actor, the policy ``team-vla eval`` would build.

    With ``--server`` the driver asks each server's ``/info`` first (a bad URL, token or
    method, or servers of different policies, fail here, before any actor starts) and each
    actor gets its own client: with several servers, one factory per server, which the
    actors take in turn.
    """
    if args.server is not None:
        from team_vla.cli.eval_server import remote_policy_from_args
        from team_vla.serve.client import remote_policy
        from team_vla.serve.server import read_token

        remote_policy_from_args(args, suite)  # CliError now, not in every actor
        token = read_token(args.token_file) if args.token_file is not None else None
        return [functools.partial(remote_policy, url, suite=suite, unnorm_key=args.unnorm_key, token=token)
                for url in server_urls(args)]
    from team_vla.families import build_policy

    return functools.partial(build_policy, args.spec.replace(suite=suite))  # the spec validate_eval_args parsed


def server_urls(args: argparse.Namespace) -> list[str]:
    """Every ``--server`` URL given (``args.servers`` after ``validate_eval_args``)."""
    return list(getattr(args, "servers", None) or ([args.server] if args.server else []))


def eval_on_ray(args: argparse.Namespace, plan: Any) -> Any:
    """``team-vla eval ... --ray`` after its checks (``plan``: the checked EvalPlan): connect,
    run, return the EvalOutcome (the caller prints the same summary line as a local run)."""
    import team_vla
    from team_vla.eval.interrupts import deferred_interrupts
    from team_vla.eval.store import ResultStore

    options = check_ray_args(args)
    assert options is not None
    try:
        ray = import_ray(loopback=args.ray == "local")
    except RayUnavailable as err:
        raise CliError(str(err)) from None
    make_policy = policy_factory(args, plan.suite)
    store = ResultStore(args.db)
    try:
        try:
            owns = connect(ray, args.ray)  # before the signal handlers: ray.init sets its own SIGTERM one
        except RayConnectError as err:
            raise CliError(str(err)) from None
        try:
            with deferred_interrupts():  # Ctrl-C / SIGTERM stop at the next safe point
                outcome = run_eval_ray(
                    plan, make_policy, store, version=team_vla.__version__, options=options,
                    progress=not args.no_progress, log=lambda msg: print(msg, file=sys.stderr, flush=True),
                )
        except (WorkerStartError, EpisodeAborted) as err:
            raise CliError(f"{err}; finished episodes are stored, rerun the same command to resume") from err
        finally:
            if owns:
                ray.shutdown()
    finally:
        store.close()
    return outcome
