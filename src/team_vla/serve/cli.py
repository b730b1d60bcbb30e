"""The ``team-vla serve`` subcommand (registered by :mod:`team_vla.cli`)."""

from __future__ import annotations

import argparse
from typing import Any

from team_vla.serve.wire import DEFAULT_MAX_BODY

MAX_BATCH = 256
MAX_WAIT_MS = 10_000.0


def register(sub: Any) -> None:
    p = sub.add_parser(
        "serve",
        help="serve a policy over HTTP (POST /act, wire-compatible with OpenVLA-OFT's deploy.py), batching requests",
        description="Serve a policy over HTTP: POST /act takes the official OpenVLA-OFT payload (json-numpy or "
        "double-encoded) and answers the action chunk; GET /health, GET /info. Binds 127.0.0.1 by default. "
        "SIGTERM answers the requests in flight, then exits.",
    )
    model = p.add_mutually_exclusive_group(required=True)
    model.add_argument("--checkpoint", metavar="DIR", help="folder of an OpenVLA-OFT LIBERO checkpoint (read-only)")
    model.add_argument("--random-model", metavar="NAME", help="random weights, no files needed: 'tiny'")
    p.add_argument("--method", default="team",
                   help="compression method: 'team' (default), 'none', or any of team_vla.methods.available()")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a method option, repeatable, e.g. --option keep=196 (see docs/methods.md)")
    p.add_argument("--preset", default=None, help="TEAM preset (default: the --suite's own); --method team only")
    p.add_argument("--suite", default="libero_spatial",
                   help="LIBERO suite the checkpoint was fine-tuned on: picks the default preset and action "
                   "statistics (default libero_spatial)")
    p.add_argument("--unnorm-key", default=None, help="default action statistics key (default: <suite>_no_noops); "
                   "a request may name another with 'unnorm_key'")
    p.add_argument("--device", default="cpu", help="torch device, e.g. cpu (default), cuda, cuda:1")
    p.add_argument("--dtype", default=None, help="bfloat16 (checkpoint default), float32 (random default), float16")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8777, help="TCP port (default 8777; 0 picks a free one)")
    p.add_argument("--max-batch", type=int, default=8, help=f"requests per forward, 1..{MAX_BATCH} (default 8)")
    p.add_argument("--max-wait-ms", type=float, default=5.0,
                   help=f"longest wait for a batch to fill after its first request, 0..{MAX_WAIT_MS:g} ms (default 5)")
    p.add_argument("--token-file", default=None,
                   help="file holding a bearer token; every request then needs 'Authorization: Bearer <token>'")
    p.add_argument("--max-body-mb", type=float, default=DEFAULT_MAX_BODY / 2**20,
                   help=f"largest request body in MiB (default {DEFAULT_MAX_BODY / 2**20:g})")
    p.set_defaults(func=cmd_serve)


def validate_serve_args(args: argparse.Namespace) -> Any:
    """Check everything cheap before a model is loaded; returns the ServeOptions."""
    from team_vla.cli.common import CliError, check_device, check_method_args
    from team_vla.eval.policy import RANDOM_MODELS
    from team_vla.eval.protocol import SUITES
    from team_vla.serve.server import ServeOptions, read_token

    if args.suite not in SUITES:
        raise CliError(f"--suite {args.suite!r}: unknown suite; expected one of {', '.join(SUITES)}")
    options = check_method_args(args)
    if args.random_model is not None and args.random_model not in RANDOM_MODELS:
        raise CliError(f"--random-model {args.random_model!r}: expected one of {', '.join(RANDOM_MODELS)}")
    if args.checkpoint is not None:
        from pathlib import Path

        folder = Path(args.checkpoint).expanduser()
        if not folder.is_dir():
            raise CliError(f"--checkpoint {folder}: folder not found")
    if args.dtype is not None and args.dtype not in ("bfloat16", "float32", "float16"):
        raise CliError(f"--dtype {args.dtype!r}: expected bfloat16, float32 or float16")
    if not 0 <= args.port <= 65535:
        raise CliError(f"--port {args.port}: expected 0..65535")
    if not 1 <= args.max_batch <= MAX_BATCH:
        raise CliError(f"--max-batch {args.max_batch}: expected 1..{MAX_BATCH}")
    if not 0 <= args.max_wait_ms <= MAX_WAIT_MS:
        raise CliError(f"--max-wait-ms {args.max_wait_ms:g}: expected 0..{MAX_WAIT_MS:g}")
    if not 0.01 <= args.max_body_mb <= 1024:
        raise CliError(f"--max-body-mb {args.max_body_mb:g}: expected 0.01..1024")
    if not args.host.strip():
        raise CliError("--host: expected an address such as 127.0.0.1")
    check_device(args.device)
    token = read_token(args.token_file) if args.token_file is not None else None
    return ServeOptions(
        checkpoint=args.checkpoint, random_model=args.random_model, method=args.method, preset=args.preset,
        options=options, suite=args.suite, device=args.device, dtype=args.dtype, unnorm_key=args.unnorm_key, host=args.host,
        port=args.port, max_batch=args.max_batch, max_wait_ms=args.max_wait_ms, token=token,
        max_body=int(args.max_body_mb * 2**20),
    )


def cmd_serve(args: argparse.Namespace) -> int:
    from team_vla.cli.common import CliError
    from team_vla.serve.server import serve

    opts = validate_serve_args(args)
    try:
        import fastapi  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as e:
        raise CliError(f"team-vla serve needs FastAPI and uvicorn ({e}): pip install 'team-vla[serve]'") from e
    return serve(opts)
