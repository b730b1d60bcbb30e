"""The FastAPI app: ``POST /act`` (the official wire format of the served family: OpenVLA-OFT's
or the original OpenVLA's ``deploy.py``), ``POST /observe`` (an executed env
step's frames, for a method that keeps a per-step buffer: SpecPrune-VLA), ``GET /health``,
``GET /info``.

Every failure is JSON: ``{"error": ..., "field": ...}`` with a 4xx for the client's
mistakes (400 malformed JSON, 401 no/wrong token, 408 body too slow, 409 episode state
expired, 413 body too large, 422 a field that is missing or wrong), a 503 (with
``Retry-After``) when the queue is full or the server is stopping, a 504 when a request's
deadline passed before its forward, and ``{"error": ..., "id": ...}`` with a 500 for the
server's own failures (the id is logged with the traceback). The app never answers a bad
request with a 200.

The event loop only moves bytes: parsing, decoding and the image pipeline run on a worker
pool (:mod:`team_vla.serve.prepare`), the forward on the batcher's thread, so a large body
never stalls other clients or ``/health``.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import uuid
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import replace
from typing import Any, AsyncIterator, Awaitable, Callable

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from team_vla.serve.engine import Answer, Batcher, DeadlineExceeded, ModelError, QueueFull
from team_vla.serve.prepare import Prepared, Preparer
from team_vla.serve.limits import DEFAULT_BODY_TIMEOUT_S, DEFAULT_MAX_BODY, DEFAULT_WORKERS
from team_vla.serve.wire import RequestError

log = logging.getLogger("team_vla.serve")

STATS_HEADER = "X-Team-Vla-Stats"
AUTHED = "team_vla.authed"  # scope key: the request carried the right token


def _error(err: RequestError, headers: dict[str, str] | None = None) -> JSONResponse:
    headers = dict(headers or {})
    if err.status == 401:
        headers["WWW-Authenticate"] = "Bearer"
    return JSONResponse(err.as_json(), status_code=err.status, headers=headers or None)


def token_ok(header: str | None, token: str) -> bool:
    """``Authorization: Bearer <token>`` with a constant-time comparison of the token."""
    if not header:
        return False
    scheme, _, given = header.partition(" ")
    if scheme.lower() != "bearer":
        return False
    return hmac.compare_digest(given.strip().encode("utf-8", "replace"), token.encode("utf-8"))


class BearerAuth:
    """Pure ASGI middleware: every path needs the token, except ``GET /health``, which then
    answers only ``{"status": "ok"}`` (a liveness probe needs no secret and learns nothing)."""

    def __init__(self, app: Any, token: str) -> None:
        self.app, self.token = app, token

    async def __call__(self, scope: dict[str, Any], receive: Callable[..., Awaitable[Any]],
                       send: Callable[..., Awaitable[None]]) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        header = next((v.decode("latin-1") for k, v in scope.get("headers", []) if k == b"authorization"), None)
        authed = token_ok(header, self.token)
        if not authed and scope.get("path") != "/health":
            response = _error(RequestError("Authorization", "expected 'Authorization: Bearer <token>'", status=401))
            await response(scope, receive, send)
            return
        scope[AUTHED] = authed
        await self.app(scope, receive, send)


async def read_body(request: Request, limit: int) -> bytes:
    """The request body, or a 413 as soon as it is known to exceed ``limit`` bytes."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            size = int(declared)
        except ValueError as e:
            raise RequestError("Content-Length", f"not an integer: {declared!r}", status=400) from e
        if size > limit:
            raise RequestError("body", f"{size} bytes is over the limit of {limit} bytes", status=413)
    chunks, total = [], 0
    async for chunk in request.stream():
        total += len(chunk)
        if total > limit:
            raise RequestError("body", f"over the limit of {limit} bytes", status=413)
        chunks.append(chunk)
    return b"".join(chunks)


def as_observation(prepared: Prepared) -> Prepared:
    """The prepared ``/act`` body as a ``/observe`` request (frames only, of a known episode)."""
    if prepared.request.episode is None:
        raise RequestError("episode", "missing: a step's frames belong to an episode (the id its /act requests carry)")
    return replace(prepared, request=replace(prepared.request, observe=True))


def stats_header(answer: Answer) -> str:
    """Kept tokens and forward cost as compact JSON (a header the official client ignores)."""
    return json.dumps(
        {
            "kept_stage1": answer.kept_stage1,
            "kept_stage2": answer.kept_stage2,
            "batch_size": answer.batch_size,
            "forward_ms": round(answer.forward_ms, 3),
            "timings_ms": {k: round(v, 3) for k, v in answer.timings_ms.items()},
            "layer_lengths": answer.layer_lengths,
            "visual_in": answer.visual_in,
            "execute": answer.execute,
        },
        separators=(",", ":"),
    )


def create_app(
    batcher: Batcher,
    info: dict[str, Any],
    preparer: Preparer,
    *,
    token: str | None = None,
    max_body: int = DEFAULT_MAX_BODY,
    body_timeout_s: float = DEFAULT_BODY_TIMEOUT_S,
    workers: int = DEFAULT_WORKERS,
    drain_s: float | None = None,
) -> FastAPI:
    """The app around a started-on-startup batcher; ``info`` is what ``GET /info`` returns.

    ``workers`` threads prepare requests (parse, decode, image pipeline) beside the forward.
    """
    pool = ThreadPoolExecutor(max(1, workers), thread_name_prefix="team-vla-prepare")

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        batcher.start()
        try:
            yield
        finally:
            # uvicorn runs this after in-flight requests were answered (graceful shutdown)
            await asyncio.get_running_loop().run_in_executor(None, batcher.stop, drain_s)
            pool.shutdown(wait=False, cancel_futures=True)

    # redirect_slashes=False: starlette answers ``POST /act/`` with a 307 whose Location echoes
    # the client's Host header; a wrong path is a 404 here
    app = FastAPI(title="team-vla policy server", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None,
                  redirect_slashes=False)
    if token is not None:
        app.add_middleware(BearerAuth, token=token)

    @app.get("/health")
    async def health(request: Request) -> dict[str, Any]:
        if token is not None and not request.scope.get(AUTHED):
            return {"status": "ok"}
        return {"status": "ok", **batcher.summary()}

    @app.get("/info")
    async def get_info() -> dict[str, Any]:
        return info

    async def run(request: Request, observe: bool = False) -> tuple[Any, Any] | Response:
        """Read, prepare, queue and await one request: (the prepared request, its answer), or
        the error response."""
        loop = asyncio.get_running_loop()
        try:
            body = await asyncio.wait_for(read_body(request, max_body), body_timeout_s)
        except TimeoutError:
            return _error(RequestError("body", f"not received within {body_timeout_s:g} s (--body-timeout-s)",
                                       status=408), {"Connection": "close"})
        except ClientDisconnect:
            log.info("a client hung up before its request body was read")
            return Response(status_code=400)  # nobody reads it
        except RequestError as err:
            return _error(err)
        try:
            prepared = await loop.run_in_executor(pool, preparer, body)
            if observe:
                prepared = as_observation(prepared)
            future = batcher.submit(prepared)
        except RequestError as err:
            return _error(err)
        except QueueFull as err:
            return JSONResponse({"error": str(err), "field": None}, status_code=503,
                                headers={"Retry-After": str(err.retry_after_s)})
        except RuntimeError as err:  # shutting down
            return JSONResponse({"error": str(err), "field": None}, status_code=503)
        answer_future = asyncio.wrap_future(future)
        hang_up = asyncio.ensure_future(_disconnected(request))
        try:
            await asyncio.wait({answer_future, hang_up}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            hang_up.cancel()
        if not answer_future.done():  # the client is gone: drop its request unless it already runs
            future.cancel()
            answer_future.cancel()
            log.info("a client hung up while its request waited (episode=%r)", prepared.request.episode)
            return Response(status_code=400)  # nobody reads it
        try:
            return prepared, answer_future.result()
        except RequestError as err:  # episode state expired
            return _error(err)
        except DeadlineExceeded as err:
            return JSONResponse({"error": str(err), "field": None}, status_code=504)
        except ModelError as err:
            return JSONResponse(
                {"error": f"the model failed on this request; the server log has the traceback under id {err.error_id}",
                 "id": err.error_id},
                status_code=500,
            )

    @app.post("/act")
    async def act(request: Request) -> Response:
        done = await run(request)
        if isinstance(done, Response):
            return done
        prepared, answer = done
        content = preparer.encode_answer(prepared.request, answer.actions)
        return JSONResponse(content, headers={STATS_HEADER: stats_header(answer)})

    @app.post("/observe")
    async def observe(request: Request) -> Response:
        """An executed env step's frames for a method that keeps a per-step buffer (``GET /info``'s
        ``needs_step_frames``): the body of an ``/act`` request with its episode id; answered on
        the batcher's thread, in order with the episode's queries; ``{"observed": true}``."""
        done = await run(request, observe=True)
        return done if isinstance(done, Response) else JSONResponse({"observed": True})

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        """Routing's own 404 / 405 in our error shape (FastAPI's is ``{"detail": ...}``)."""
        field = "method" if exc.status_code == 405 else "path"
        text = f"{request.method} {request.url.path[:200]}: {exc.detail}"
        return _error(RequestError(field, text, status=exc.status_code), getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def internal(_: Request, exc: Exception) -> JSONResponse:
        error_id = uuid.uuid4().hex[:12]
        log.error("internal error %s", error_id, exc_info=exc)
        return JSONResponse({"error": f"internal server error (id {error_id} in the server log)", "id": error_id},
                            status_code=500)

    return app


async def _disconnected(request: Request) -> None:
    """Returns once the client has hung up (after its body was read, the next ASGI message
    is ``http.disconnect``; uvicorn also sends it once the response is complete)."""
    while True:
        message = await request.receive()
        if message["type"] == "http.disconnect":
            return
