"""Load the policy, build the app, run uvicorn on a socket we bind ourselves.

Binding the socket here (not in uvicorn) lets ``--port 0`` pick a free port and print it
before serving starts; it is a TCP socket with ``TCP_NODELAY``, so an answer written in two
pieces (headers, body) is not held back by Nagle's algorithm against the client's delayed
ACK (44 ms on every reused connection otherwise). uvicorn handles SIGTERM/SIGINT: it stops
accepting connections, answers the requests in flight for at most ``--drain-s`` seconds,
then the app's lifespan stops the batcher (which first answers everything already queued);
a second signal exits at once. A connection must deliver its request headers within
``--header-timeout-s`` of opening (or of starting a new request); bodies are bounded by
``--body-timeout-s`` in the app.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import stat
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from team_vla.serve.limits import (
    DEFAULT_BODY_TIMEOUT_S,
    DEFAULT_DRAIN_S,
    DEFAULT_HEADER_TIMEOUT_S,
    DEFAULT_IMAGE_MODE,
    DEFAULT_MAX_BODY,
    DEFAULT_MAX_PROMPT_TOKENS,
    DEFAULT_MAX_QUEUE,
    DEFAULT_MAX_SESSIONS,
    DEFAULT_REQUEST_TIMEOUT_S,
    DEFAULT_STATE_BYTES,
    DEFAULT_STATE_TTL_S,
    DEFAULT_WORKERS,
)

LOOPBACK = ("127.0.0.1", "localhost", "::1")
log = logging.getLogger("team_vla.serve")


@dataclass(frozen=True)
class ServeOptions:
    """How ``team-vla serve`` serves (validated by the CLI): address, batching and limits. The
    model it serves is a :class:`~team_vla.families.PolicySpec` beside it."""

    host: str = "127.0.0.1"
    port: int = 8777
    max_batch: int = 8
    max_wait_ms: float = 5.0
    token: str | None = None
    max_body: int = DEFAULT_MAX_BODY
    image_mode: str = DEFAULT_IMAGE_MODE
    max_prompt_tokens: int = DEFAULT_MAX_PROMPT_TOKENS
    max_queue: int = DEFAULT_MAX_QUEUE
    request_timeout_s: float = DEFAULT_REQUEST_TIMEOUT_S
    max_episodes: int = DEFAULT_MAX_SESSIONS
    state_bytes: int = DEFAULT_STATE_BYTES
    state_ttl_s: float = DEFAULT_STATE_TTL_S
    workers: int = DEFAULT_WORKERS
    header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S
    body_timeout_s: float = DEFAULT_BODY_TIMEOUT_S
    drain_s: float = DEFAULT_DRAIN_S
    protocol: str = "json"  # "openpi": the openpi websocket protocol (pi0 / pi0.5; team_vla.serve.websocket)
    idle_timeout_s: float = 600.0  # openpi protocol: a connection without a whole frame this long is closed
    seed: int = 0  # pi0: every episode's noise generator starts from this seed


def server_info(policy: Any, engine: Any, opts: ServeOptions, family: str = "oft") -> dict[str, Any]:
    """What ``GET /info`` reports (and what a remote eval stores as the policy's identity);
    ``family``: the served spec's family."""
    import team_vla

    cfg = policy.model.config
    layout = engine.layout() if hasattr(engine, "layout") else {
        "num_images": int(cfg.num_images), "proprio_dim": 0 if family == "openvla" else int(cfg.proprio_dim),
        "chunk": int(cfg.chunk), "action_dim": int(cfg.action_dim)}
    return {
        "name": "team-vla",
        "family": family,
        "version": team_vla.__version__,
        "model_id": policy.info.model_id,
        "method": policy.info.method,
        "preset": policy.info.preset,
        "config": policy.info.config,
        "device": policy.info.device,
        "dtype": policy.info.dtype,
        "compile": policy.info.compile,  # the --compile mode, None when eager
        "compile_warmup": _warmup_info(getattr(policy, "warmup", None)),
        "unnorm_keys": engine.unnorm_keys,
        "default_unnorm_key": engine.default_unnorm_key,
        **layout,
        "max_batch": opts.max_batch,
        "max_wait_ms": opts.max_wait_ms,
        "max_queue": opts.max_queue,
        "request_timeout_s": opts.request_timeout_s,
        "state": {"max_episodes": opts.max_episodes, "max_bytes": opts.state_bytes, "ttl_s": opts.state_ttl_s,
                  "stateless": engine.sessions.stateless},
        "auth": opts.token is not None,
        # the method compares with env-step frames between queries: a client posts them to /observe
        "needs_step_frames": bool(getattr(policy.model.compressor, "needs_step_frames", False)),
    }


def _warmup_info(report: dict[str, Any] | None) -> dict[str, Any] | None:
    """The start-up warm-up of a compiled model as ``/info`` shows it (JSON values only)."""
    if report is None:
        return None
    return {k: report[k] for k in ("graphs", "seconds", "widths", "buckets", "total_s") if k in report}


def _ignore(signum: int, frame: Any) -> None:
    """A signal that arrives after uvicorn's own handlers were removed: nothing to do."""


def bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port`` (``port`` 0: a free one), ``TCP_NODELAY`` set.

    ``proto=IPPROTO_TCP`` matters: asyncio sets ``TCP_NODELAY`` on accepted sockets only
    when their ``proto`` says TCP (an accepted socket inherits the listener's).
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise ValueError(f"--host {host} --port {port}: cannot bind ({e.strerror or e})") from e
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def timed_protocol(header_timeout_s: float) -> type:
    """uvicorn's h11 protocol with a header deadline: a connection that has not sent a whole
    request head within ``header_timeout_s`` of opening (or of its previous answer being
    complete and it starting to send again) is closed. uvicorn itself only times out idle
    keep-alive connections, so a silent or slow-loris socket would be held forever."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class TimedH11Protocol(H11Protocol):
        def connection_made(self, transport: Any) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._head_timer: Any = None
            self._arm()

        def _arm(self) -> None:
            if self._head_timer is None:
                self._head_timer = self.loop.call_later(header_timeout_s, self._head_timed_out)

        def _disarm(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _in_request(self) -> bool:
            return self.cycle is not None and not self.cycle.response_complete

        def data_received(self, data: bytes) -> None:
            if not self._in_request():
                self._arm()
            super().data_received(data)
            if self._in_request():
                self._disarm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._disarm()  # idle from here on: uvicorn's keep-alive timeout applies

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

        def send_400_response(self, msg: str) -> None:
            """uvicorn's answer to what h11 cannot parse, in our JSON error shape (its own is text)."""
            import h11

            body = json.dumps({"error": msg, "field": "request"}).encode("ascii")
            headers = [(b"content-type", b"application/json"), (b"connection", b"close"),
                       (b"content-length", str(len(body)).encode("ascii"))]
            try:
                for event in (h11.Response(status_code=400, headers=headers, reason=b"Bad Request"), h11.Data(data=body),
                              h11.EndOfMessage()):
                    self.transport.write(self.conn.send(event))
            except h11.LocalProtocolError:  # h11 is past the point of answering: just close
                pass
            self.transport.close()

        def handle_websocket_upgrade(self, event: Any) -> None:
            self._disarm()  # the websocket has its own idle bound; the head deadline would close it
            super().handle_websocket_upgrade(event)

        def _head_timed_out(self) -> None:
            self._head_timer = None
            if not self._in_request() and not self.transport.is_closing():
                log.info("closed a connection that sent no complete request head within %g s", header_timeout_s)
                self.transport.close()

    return TimedH11Protocol


def _server_class() -> type:
    import uvicorn

    class Server(uvicorn.Server):
        """uvicorn's server, but a second SIGTERM/SIGINT during the drain exits at once."""

        def handle_exit(self, sig: int, frame: Any) -> None:
            if self.should_exit:
                print("team-vla serve: second signal: exiting now, without waiting for requests in flight",
                      file=sys.stderr, flush=True)
                os._exit(1)
            super().handle_exit(sig, frame)

    return Server


def serve(spec: Any, opts: ServeOptions, log: Any = None) -> int:
    """Load the policy ``spec`` describes (compiled and warmed up with ``spec.compile``, each
    step told to ``log``), then serve it until SIGTERM/SIGINT; returns the exit status."""
    from team_vla.families import build_policy
    from team_vla.serve.app import create_app
    from team_vla.serve.engine import Batcher, Sessions
    from team_vla.serve.payloads import payload

    say = log or (lambda m: print(m, file=sys.stderr, flush=True))
    wire = payload(spec.entry.wire)  # the family's protocol: its preparer and engine
    policy = build_policy(spec, say)
    sessions = Sessions(policy.model.compressor, opts.max_episodes, opts.state_bytes, opts.state_ttl_s)
    engine = wire.engine(policy, sessions, opts)
    preparer = wire.preparer(policy.model, opts.image_mode, opts.max_prompt_tokens)
    batcher = Batcher(engine, max_batch=opts.max_batch, max_wait_s=opts.max_wait_ms / 1e3, max_queue=opts.max_queue,
                      timeout_s=opts.request_timeout_s)
    info = {**server_info(policy, engine, opts, str(spec.family)), **preparer.describe()}
    app = create_app(batcher, info, preparer, token=opts.token, max_body=opts.max_body,
                     body_timeout_s=opts.body_timeout_s, workers=opts.workers, drain_s=opts.drain_s)
    banner = (
        f"team-vla serve: {policy.info.model_id}, method {policy.info.method}, {policy.info.dtype} on "
        f"{policy.info.device}, max batch {opts.max_batch}, max wait {opts.max_wait_ms:g} ms, "
        f"image mode {opts.image_mode}{', token required' if opts.token else ''}"
        + (f", compiled ({spec.compile})" if spec.compile else ", eager")
    )
    return run_app(app, opts, banner, say)


def run_app(app: Any, opts: ServeOptions, banner: str, say: Any, scheme: str = "http",
            ws_options: dict[str, Any] | None = None) -> int:
    """Bind, say ``banner``, serve ``app`` on uvicorn until SIGTERM/SIGINT (the drain, a second
    signal exits at once); ``ws_options``: uvicorn's websocket settings (``ws_max_size``...)."""
    import uvicorn

    sock = bind(opts.host, opts.port)
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    if opts.host not in LOOPBACK and opts.token is None:
        say(f"warning: serving on {opts.host} without --token-file: anyone who reaches this port can drive the robot")
    say(banner)
    print(f"team-vla serve: listening on {scheme}://{shown}:{port}", flush=True)
    config = uvicorn.Config(
        app, log_level="warning", access_log=False, timeout_graceful_shutdown=opts.drain_s, lifespan="on",
        http=timed_protocol(opts.header_timeout_s), **(ws_options or {}),
    )
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    server = _server_class()(config)
    # uvicorn re-raises the signal it shut down for; after a graceful stop that is our
    # normal exit, so the handlers it restores (and re-raises into) are no-ops.
    previous = {sig: signal.signal(sig, _ignore) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    say("team-vla serve: stopped")
    return 0


def read_token(path: str | Path, warn: Any = None) -> str:
    """The bearer token in ``path`` (surrounding whitespace removed); ValueError if none.

    The token must be printable ASCII: HTTP headers carry Latin-1 and clients send UTF-8,
    so any other character would never match. ``warn`` (if given) hears when the file is
    readable by group or others.
    """
    p = Path(path).expanduser()
    if not p.is_file():
        raise FileNotFoundError(f"--token-file {p}: file not found")
    try:
        token = p.read_bytes().decode("ascii").strip()
    except UnicodeDecodeError as e:
        raise ValueError(f"--token-file {p}: the token must be printable ASCII (byte {e.start} is not): "
                         "a client's header would never match it") from e
    if not token or any(c.isspace() for c in token):
        raise ValueError(f"--token-file {p}: expected one token without spaces, got {'nothing' if not token else 'spaces'}")
    if not token.isprintable():
        raise ValueError(f"--token-file {p}: the token must be printable ASCII (it holds control characters)")
    if len(token) < 16:
        raise ValueError(f"--token-file {p}: the token has {len(token)} characters; use at least 16")
    mode = p.stat().st_mode
    if warn is not None and mode & (stat.S_IRGRP | stat.S_IROTH):
        warn(f"warning: --token-file {p} is readable by {'others' if mode & stat.S_IROTH else 'its group'} "
             f"(mode {stat.filemode(mode)}): chmod 600 it")
    return token
