"""The ``team-vla serve`` subcommand (registered by :mod:`team_vla.cli`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from team_vla.serve import limits as L

MAX_BATCH = 256
MAX_WAIT_MS = 10_000.0
MAX_QUEUE = 100_000
MAX_WORKERS = 64


def register(sub: Any) -> None:
    p = sub.add_parser(
        "serve",
        help="serve a policy over HTTP (POST /act, wire-compatible with OpenVLA-OFT's deploy.py, or with OpenVLA's "
        "with --model openvla), batching requests",
        description="Serve a policy over HTTP: POST /act takes the official OpenVLA-OFT payload (json-numpy or "
        "double-encoded) and answers the action chunk, or with --model openvla the official OpenVLA payload "
        "(image, instruction, unnorm_key) answered with one action; GET /health, GET /info. Binds 127.0.0.1 by default. "
        "SIGTERM answers the requests in flight (for at most --drain-s), then exits; a second signal exits at once.",
    )
    model = p.add_mutually_exclusive_group(required=True)
    model.add_argument("--checkpoint", metavar="DIR",
                       help="folder of an OpenVLA-OFT LIBERO checkpoint, or of an original OpenVLA one with "
                       "--model openvla (read-only)")
    from team_vla.cli.model_args import add_family_argument, add_towers_argument, random_model_help

    model.add_argument("--random-model", metavar="NAME", help=random_model_help())
    add_family_argument(p)
    p.add_argument("--protocol", default=None, choices=("json", "openpi"),
                   help="wire protocol: 'json' (POST /act, the OFT / OpenVLA deploy.py payloads; their default) or "
                   "'openpi' (the openpi websocket protocol, openpi_client.WebsocketClientPolicy's; the default for "
                   "pi0 / pi0.5; docs/serve.md)")
    p.add_argument("--idle-timeout-s", type=float, default=600.0,
                   help="openpi protocol: a connection that sends no whole frame this long is closed (default 600)")
    p.add_argument("--seed", type=int, default=0,
                   help="pi0: the seed every episode's noise generator starts from (default 0)")
    p.add_argument("--tokenizer", metavar="FILE", default=None,
                   help="pi0: PaliGemma tokenizer.model if the folder has none")
    p.add_argument("--pi0-option", metavar="KEY=VALUE", action="append", default=None,
                   help="pi0: a checkpoint convention the folder does not state (as team-vla eval; docs/pi0.md)")
    p.add_argument("--method", default="team",
                   help="compression method: 'team' (default), 'none', or any of team_vla.methods.available()")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a method option, repeatable, e.g. --option keep=196 (see docs/methods.md)")
    p.add_argument("--preset", default=None, help="TEAM preset (default: the --suite's own); --method team only")
    add_towers_argument(p)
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
    p.add_argument("--max-body-mb", type=float, default=L.DEFAULT_MAX_BODY / 2**20,
                   help=f"largest request body in MiB (default {L.DEFAULT_MAX_BODY / 2**20:g})")
    p.add_argument("--image-mode", choices=("prepared", "raw"), default=L.DEFAULT_IMAGE_MODE,
                   help="what a request's frames are unless it says 'image_mode': 'prepared' (default, as the official "
                   "server): the official client's 224 x 224 frames, already rotated and resized; 'raw': frames as "
                   "the LIBERO env renders them (the server rotates, JPEG round-trips, resizes); with --model openvla, "
                   "'prepared' is its official server's: any frame through the processor alone")
    p.add_argument("--max-prompt-tokens", type=int, default=L.DEFAULT_MAX_PROMPT_TOKENS,
                   help=f"longest prompt in tokens (default {L.DEFAULT_MAX_PROMPT_TOKENS}; at most what the "
                   "model's positions leave)")
    p.add_argument("--max-queue", type=int, default=L.DEFAULT_MAX_QUEUE,
                   help=f"requests waiting for a forward before new ones get a 503 with Retry-After "
                   f"(default {L.DEFAULT_MAX_QUEUE})")
    p.add_argument("--request-timeout-s", type=float, default=L.DEFAULT_REQUEST_TIMEOUT_S,
                   help=f"a request not in a forward this long after it was queued gets a 504 "
                   f"(default {L.DEFAULT_REQUEST_TIMEOUT_S:g})")
    p.add_argument("--max-episodes", type=int, default=L.DEFAULT_MAX_SESSIONS,
                   help=f"episodes whose method state is held (default {L.DEFAULT_MAX_SESSIONS})")
    p.add_argument("--state-mb", type=float, default=L.DEFAULT_STATE_BYTES / 2**20,
                   help=f"all episodes' method state together, in MiB (default {L.DEFAULT_STATE_BYTES / 2**20:g}); "
                   "least recently used episodes are evicted past it")
    p.add_argument("--state-ttl-s", type=float, default=L.DEFAULT_STATE_TTL_S,
                   help=f"an episode idle this long is forgotten (default {L.DEFAULT_STATE_TTL_S:g}); its next request "
                   "gets a 409 unless it says reset")
    p.add_argument("--workers", type=int, default=L.DEFAULT_WORKERS,
                   help=f"threads that parse requests and prepare their images beside the forward "
                   f"(default {L.DEFAULT_WORKERS})")
    p.add_argument("--header-timeout-s", type=float, default=L.DEFAULT_HEADER_TIMEOUT_S,
                   help=f"a connection must send its request head within this (default {L.DEFAULT_HEADER_TIMEOUT_S:g})")
    p.add_argument("--body-timeout-s", type=float, default=L.DEFAULT_BODY_TIMEOUT_S,
                   help=f"a request body must arrive within this, else 408 (default {L.DEFAULT_BODY_TIMEOUT_S:g})")
    p.add_argument("--drain-s", type=float, default=L.DEFAULT_DRAIN_S,
                   help=f"after SIGTERM, longest wait for requests in flight (default {L.DEFAULT_DRAIN_S:g})")
    from team_vla.cli.common import add_compile_argument

    add_compile_argument(p, "and warm its graphs up before listening (progress and time on stderr; /info names the "
                         "mode)")
    p.set_defaults(func=cmd_serve)


def validate_serve_args(args: argparse.Namespace) -> Any:
    """Check everything cheap before a model is loaded; returns (the PolicySpec, the ServeOptions)."""
    from team_vla.cli.common import CliError, check_device, check_method_args
    from team_vla.cli.model_args import policy_spec
    from team_vla.eval.protocol import SUITES
    from team_vla.serve.server import ServeOptions, read_token

    if args.suite not in SUITES:
        raise CliError(f"--suite {args.suite!r}: unknown suite; expected one of {', '.join(SUITES)}")
    options = check_method_args(args)
    if args.checkpoint is not None:
        folder = Path(args.checkpoint).expanduser()
        if not folder.is_dir():
            raise CliError(f"--checkpoint {folder}: folder not found")
    if args.dtype is not None and args.dtype not in ("bfloat16", "float32", "float16"):
        raise CliError(f"--dtype {args.dtype!r}: expected bfloat16, float32 or float16")
    if args.tokenizer is not None and not Path(args.tokenizer).expanduser().is_file():
        raise CliError(f"--tokenizer {args.tokenizer}: file not found (PaliGemma's SentencePiece tokenizer.model)")
    spec = policy_spec(args, args.suite, options)
    protocol = args.protocol or ("openpi" if spec.entry.wire == OPENPI_WIRE else "json")
    check_served(spec.entry, protocol)
    if not 0 <= args.seed < 2**63:
        raise CliError(f"--seed {args.seed}: expected 0..2**63-1")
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
    for name, value, low, high in (
        ("--max-queue", args.max_queue, 1, MAX_QUEUE),
        ("--max-episodes", args.max_episodes, 1, 10**7),
        ("--workers", args.workers, 1, MAX_WORKERS),
        ("--max-prompt-tokens", args.max_prompt_tokens, 1, 100_000),
    ):
        if not low <= value <= high:
            raise CliError(f"{name} {value}: expected {low}..{high}")
    for name, value, low, high in (
        ("--request-timeout-s", args.request_timeout_s, 0.01, 86_400.0),
        ("--state-mb", args.state_mb, 0.0, 2.0**30),
        ("--state-ttl-s", args.state_ttl_s, 1.0, 10.0**7),
        ("--header-timeout-s", args.header_timeout_s, 0.1, 3600.0),
        ("--body-timeout-s", args.body_timeout_s, 0.1, 3600.0),
        ("--drain-s", args.drain_s, 0.0, 3600.0),
        ("--idle-timeout-s", args.idle_timeout_s, 0.1, 86_400.0),
    ):
        if not low <= value <= high:  # NaN fails too
            raise CliError(f"{name} {value:g}: expected {low:g}..{high:g}")
    check_device(args.device)
    token = read_token(args.token_file, warn=_warn) if args.token_file is not None else None
    return spec, ServeOptions(
        host=args.host, port=args.port, max_batch=args.max_batch, max_wait_ms=args.max_wait_ms, token=token,
        max_body=int(args.max_body_mb * 2**20), image_mode=args.image_mode, max_prompt_tokens=args.max_prompt_tokens,
        max_queue=args.max_queue, request_timeout_s=args.request_timeout_s, max_episodes=args.max_episodes,
        state_bytes=int(args.state_mb * 2**20), state_ttl_s=args.state_ttl_s, workers=args.workers,
        header_timeout_s=args.header_timeout_s, body_timeout_s=args.body_timeout_s, drain_s=args.drain_s,
        protocol=protocol, idle_timeout_s=args.idle_timeout_s, seed=args.seed,
    )


#: the family wire whose models speak the openpi websocket protocol (``--protocol openpi``)
OPENPI_WIRE = "pi0"


def check_served(entry: Any, protocol: str = "json") -> None:
    """A family whose wire payload this server does not speak (in ``protocol``) is refused by name."""
    from team_vla.cli.common import CliError
    from team_vla.serve.payloads import PAYLOADS

    if protocol == "openpi":
        if entry.wire != OPENPI_WIRE:
            raise CliError(f"--protocol openpi: the openpi protocol serves pi0 / pi0.5 (--model pi0|pi05); --model "
                           f"{entry.name} speaks its deploy.py JSON payload (--protocol json)")
        return
    if entry.wire not in PAYLOADS:
        hint = " (pi0 / pi0.5: --protocol openpi, the openpi websocket protocol)" if entry.wire == OPENPI_WIRE else ""
        raise CliError(f"--protocol json --model {entry.name}: team-vla serve has no '{entry.wire}' JSON payload yet "
                       f"(it serves {', '.join(PAYLOADS)}){hint}")


def _warn(message: str) -> None:
    import sys

    print(message, file=sys.stderr, flush=True)


def cmd_serve(args: argparse.Namespace) -> int:
    from team_vla.cli.common import CliError
    from team_vla.serve.server import serve

    spec, opts = validate_serve_args(args)
    try:
        import fastapi  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as e:
        raise CliError(f"team-vla serve needs FastAPI and uvicorn ({e}): pip install 'team-vla[serve]'") from e
    if opts.protocol == "openpi":
        try:
            import websockets  # noqa: F401  (uvicorn's websocket protocol)
        except ImportError as e:
            raise CliError(f"--protocol openpi needs the websockets library ({e}): pip install 'team-vla[serve]'") from e
        from team_vla.serve.openpi_server import serve_openpi

        return serve_openpi(spec, opts)
    return serve(spec, opts)
