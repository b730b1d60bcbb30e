"""``team-vla eval --server``'s command line: the flags a served model makes meaningless, and
the served policy (:mod:`team_vla.serve.client` talks to the server)."""

from __future__ import annotations

from typing import Any
from urllib.parse import urlsplit

from team_vla.cli.common import CliError
from team_vla.serve import client
from team_vla.serve.client import RemotePolicy, ServerError


def check_eval_server_args(args: Any) -> None:
    """With ``--server`` the model options are the server's: refuse ones that would be ignored."""
    if args.preset is not None:
        raise CliError("--preset does not apply with --server: the server's method and preset are used (GET /info)")
    if getattr(args, "option", None):
        raise CliError("--option does not apply with --server: the server's method options are used (GET /info)")
    if getattr(args, "towers", None):
        raise CliError("--towers does not apply with --server: start the server with 'team-vla serve --towers ...'")
    if args.dtype is not None:
        raise CliError("--dtype does not apply with --server: the server's dtype is used")
    if args.device != "cpu":
        raise CliError("--device does not apply with --server: the model runs on the server's device")
    if getattr(args, "compile", None) is not None:
        raise CliError(f"--compile does not apply with --server: start the server with 'team-vla serve --compile "
                       f"{args.compile}' (its /info names the mode)")
    for url in getattr(args, "servers", None) or [args.server]:
        parts = urlsplit(url if "://" in url else f"http://{url}")
        if parts.scheme not in ("http", "https", "ws", "wss") or not parts.hostname:
            raise CliError(f"--server {url!r}: expected a URL like http://127.0.0.1:8777 (our JSON protocol) or "
                           "ws://127.0.0.1:8000 (the openpi websocket protocol)")
        if parts.scheme in ("ws", "wss") and args.unnorm_key is not None:
            raise CliError("--unnorm-key does not apply to an openpi server (--server ws://...): its policy carries "
                           "its own statistics")


def _openpi_policy(args: Any, token: str | None) -> Any:
    """An openpi-protocol server (``ws://``) as the policy, its token sent as ``Api-Key``."""
    from team_vla.serve.ws_client import OpenpiRemotePolicy, OpenpiServerError

    if len(getattr(args, "servers", None) or [args.server]) > 1:
        raise CliError("--server ws://...: one openpi server per run")
    try:
        policy = OpenpiRemotePolicy(args.server, api_key=token)
    except OpenpiServerError as e:
        raise CliError(f"--server {args.server}: {e}") from e
    if args.method not in ("team", policy.info.method):
        raise CliError(f"--method {args.method}: the server runs method {policy.info.method!r}")
    return policy


def remote_policy_from_args(args: Any, suite: str) -> Any:
    """The policy of ``team-vla eval --server URL [--token-file F] [--unnorm-key K]``."""
    from team_vla.serve.server import read_token

    token = read_token(args.token_file) if args.token_file is not None else None
    if urlsplit(args.server).scheme in ("ws", "wss"):
        return _openpi_policy(args, token)
    policies = []
    for url in getattr(args, "servers", None) or [args.server]:
        try:
            policies.append((url, client.remote_policy(url, suite=suite, unnorm_key=args.unnorm_key, token=token)))
        except ServerError as e:
            raise CliError(f"--server {url}: {e}") from e
    first_url, policy = policies[0]
    for url, other in policies[1:]:  # workers that share servers must all evaluate one policy
        if other.info != policy.info:
            raise CliError(f"--server {url} serves another policy than --server {first_url}: "
                           f"{other.info.model_id} / {other.info.method} vs {policy.info.model_id} / {policy.info.method}")
    if args.method not in ("team", policy.info.method):
        raise CliError(f"--method {args.method}: the server runs method {policy.info.method!r}")
    return policy
