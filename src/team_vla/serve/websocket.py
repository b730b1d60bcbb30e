"""The openpi websocket protocol on our FastAPI / uvicorn server (``--protocol openpi``).

One app, the same one process and port model as the JSON server: ``ws://HOST:PORT/`` (any
path: openpi's client connects to the bare address) speaks openpi's protocol
(:mod:`team_vla.serve.openpi_wire`), ``GET /healthz`` answers ``OK`` as openpi's server does,
``GET /info`` the metadata. The event loop only moves frames: decoding and image preparation
run on the worker pool, the forward on the batcher's thread, as for ``/act``.

Safer than openpi's server, still compatible with its client:

* with a token set, the upgrade needs ``Authorization: Api-Key KEY`` (what openpi's client
  sends; ``Bearer KEY`` too), compared in constant time; without it the handshake is
  refused (HTTP 403) before any frame;
* an error (a bad frame, a full queue, a passed deadline, the model failing) is one text
  frame naming the field, with no traceback, and the connection stays usable;
* frames are bounded in size (uvicorn's ``ws_max_size``: a larger one closes the connection
  with 1009), a connection that sends no whole frame within ``idle_timeout_s`` is closed
  (1000, "idle"), pings detect dead peers;
* the same queue, deadline, drain and episode-state bounds as ``/act``: each connection is
  one episode (its first frame starts it; ``"reset": true`` starts it over).
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import replace
from typing import Any, AsyncIterator, Callable

from fastapi import FastAPI, Request, WebSocket
from fastapi.responses import JSONResponse, PlainTextResponse
from starlette.websockets import WebSocketDisconnect, WebSocketState

from team_vla.serve.app import stats_header
from team_vla.serve.engine import Answer, Batcher, DeadlineExceeded, ModelError, QueueFull
from team_vla.serve.limits import DEFAULT_WORKERS
from team_vla.serve.msgpack_wire import pack
from team_vla.serve.prepare import Prepared
from team_vla.serve.wire import RequestError

log = logging.getLogger("team_vla.serve")

DEFAULT_IDLE_TIMEOUT_S = 600.0  # a connection silent this long is closed (an env reset takes seconds)
POLICY_VIOLATION = 1008


def api_key_ok(header: str | None, token: str) -> bool:
    """``Authorization: Api-Key <token>`` (openpi's client) or ``Bearer <token>``, the token
    compared in constant time."""
    if not header:
        return False
    scheme, _, given = header.partition(" ")
    if scheme.lower() not in ("api-key", "bearer"):
        return False
    return hmac.compare_digest(given.strip().encode("utf-8", "replace"), token.encode("utf-8"))


def error_text(err: RequestError) -> str:
    """The text frame of a refused observation: ``"<field>: <message>"`` (an empty key shown as ``''``)."""
    return f"{err.field or repr(err.field)}: {err.message}"


def answer_frame(answer: Answer, infer_ms: float, prev_total_ms: float | None) -> dict[str, Any]:
    """openpi's answer (``actions``, ``server_timing``) with our stats beside (``team_vla``)."""
    timing = {"infer_ms": infer_ms}
    if prev_total_ms is not None:
        timing["prev_total_ms"] = prev_total_ms
    return {"actions": answer.actions, "server_timing": timing, "team_vla": json.loads(stats_header(answer))}


def create_openpi_app(
    batcher: Batcher,
    metadata: dict[str, Any],
    preparer: Callable[[bytes], Prepared],
    *,
    token: str | None = None,
    workers: int = DEFAULT_WORKERS,
    idle_timeout_s: float = DEFAULT_IDLE_TIMEOUT_S,
    drain_s: float | None = None,
) -> FastAPI:
    """The app around a started-on-startup batcher; ``metadata`` is the frame every connection
    gets first (and ``GET /info``); ``preparer`` turns one client frame into a :class:`Prepared`."""
    pool = ThreadPoolExecutor(max(1, workers), thread_name_prefix="team-vla-prepare")
    metadata_frame = pack(metadata)

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        batcher.start()
        try:
            yield
        finally:
            await asyncio.get_running_loop().run_in_executor(None, batcher.stop, drain_s)
            pool.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(title="team-vla policy server (openpi protocol)", lifespan=lifespan, docs_url=None, redoc_url=None,
                  openapi_url=None, redirect_slashes=False)

    def authed(header: str | None) -> bool:
        return token is None or api_key_ok(header, token)

    @app.get("/healthz")
    async def healthz() -> PlainTextResponse:
        return PlainTextResponse("OK\n")

    @app.get("/info")
    async def info(request: Request) -> JSONResponse:
        if not authed(request.headers.get("authorization")):
            return JSONResponse({"error": "expected 'Authorization: Api-Key <token>'", "field": "Authorization"},
                                status_code=401)
        return JSONResponse({**metadata, **batcher.summary()})

    async def serve_connection(ws: WebSocket) -> None:
        if not authed(ws.headers.get("authorization")):
            log.info("refused a websocket without the right Api-Key")
            await ws.close(code=POLICY_VIOLATION)  # before accept: the handshake gets HTTP 403
            return
        await ws.accept()
        await ws.send_bytes(metadata_frame)
        episode = f"ws-{uuid.uuid4().hex}"
        started = False  # the first answered frame starts the connection's episode
        prev_total_ms: float | None = None
        loop = asyncio.get_running_loop()
        while True:
            try:
                message = await asyncio.wait_for(ws.receive(), idle_timeout_s)
            except TimeoutError:
                log.info("closed a websocket idle for %g s", idle_timeout_s)
                await ws.close(code=1000, reason="idle")
                return
            if message["type"] == "websocket.disconnect":
                return
            t0 = time.monotonic()
            data = message.get("bytes")
            if data is None:
                await ws.send_text("frame: expected a binary msgpack observation, got a text frame")
                continue
            try:
                prepared = await loop.run_in_executor(pool, preparer, data)
                request = replace(prepared.request, episode=episode, reset=prepared.request.reset or not started)
                future = batcher.submit(replace(prepared, request=request))
                t_infer = time.monotonic()
                answer = await asyncio.wrap_future(future)
            except RequestError as err:
                await ws.send_text(error_text(err))
                continue
            except QueueFull as err:
                await ws.send_text(f"queue: {err} (retry after {err.retry_after_s} s)")
                continue
            except DeadlineExceeded as err:
                await ws.send_text(f"deadline: {err}")
                continue
            except ModelError as err:
                await ws.send_text(f"model: the model failed on this observation; the server log has the traceback "
                                   f"under id {err.error_id}")
                continue
            except RuntimeError as err:  # shutting down
                await ws.send_text(f"server: {err}")
                continue
            started = True
            reply = answer_frame(answer, (time.monotonic() - t_infer) * 1e3, prev_total_ms)
            await ws.send_bytes(pack(reply))
            prev_total_ms = (time.monotonic() - t0) * 1e3

    @app.websocket("/{path:path}")
    async def openpi(ws: WebSocket, path: str) -> None:
        try:
            await serve_connection(ws)
        except (WebSocketDisconnect, OSError):  # the client hung up (uvicorn's ClientDisconnected is an OSError)
            log.info("a websocket client hung up")
        except Exception:  # our own failure: logged with an id, the client hears the id (no traceback)
            error_id = uuid.uuid4().hex[:12]
            log.error("internal error %s on a websocket", error_id, exc_info=True)
            if ws.client_state == WebSocketState.CONNECTED:
                try:
                    await ws.send_text(f"server: internal error (id {error_id} in the server log)")
                    await ws.close(code=1011)
                except Exception:  # the peer is gone
                    pass

    @app.exception_handler(Exception)
    async def internal(_: Request, exc: Exception) -> JSONResponse:
        error_id = uuid.uuid4().hex[:12]
        log.error("internal error %s", error_id, exc_info=exc)
        return JSONResponse({"error": f"internal server error (id {error_id} in the server log)", "id": error_id},
                            status_code=500)

    return app
