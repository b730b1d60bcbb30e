"""The FastAPI app: ``POST /act`` (official wire format), ``GET /health``, ``GET /info``.

Every failure is JSON: ``{"error": ..., "field": ...}`` with a 4xx for the client's
mistakes (400 malformed JSON, 401 no/wrong token, 413 body too large, 422 a field that is
missing or wrong) and ``{"error": ..., "id": ...}`` with a 500 for the server's own (the id
is logged with the traceback). The app never answers a bad request with a 200.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import uuid
from contextlib import asynccontextmanager
from typing import Any, AsyncIterator

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, Response

from team_vla.serve.engine import Answer, Batcher, ModelError
from team_vla.serve.wire import DEFAULT_MAX_BODY, RequestError, encode_chunk, parse_request

log = logging.getLogger("team_vla.serve")

STATS_HEADER = "X-Team-Vla-Stats"


def _error(err: RequestError) -> JSONResponse:
    headers = {"WWW-Authenticate": "Bearer"} if err.status == 401 else None
    return JSONResponse(err.as_json(), status_code=err.status, headers=headers)


def token_ok(header: str | None, token: str) -> bool:
    """``Authorization: Bearer <token>`` with a constant-time comparison of the token."""
    if not header:
        return False
    scheme, _, given = header.partition(" ")
    if scheme.lower() != "bearer":
        return False
    return hmac.compare_digest(given.strip().encode("utf-8"), token.encode("utf-8"))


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
        },
        separators=(",", ":"),
    )


def create_app(
    batcher: Batcher,
    info: dict[str, Any],
    *,
    token: str | None = None,
    max_body: int = DEFAULT_MAX_BODY,
) -> FastAPI:
    """The app around a started-on-startup batcher; ``info`` is what ``GET /info`` returns."""
    engine = batcher.engine

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        batcher.start()
        try:
            yield
        finally:
            # uvicorn runs this after in-flight requests were answered (graceful shutdown)
            await asyncio.get_running_loop().run_in_executor(None, batcher.stop)

    app = FastAPI(title="team-vla policy server", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)

    @app.middleware("http")
    async def authenticate(request: Request, call_next: Any) -> Response:
        if token is not None and not token_ok(request.headers.get("authorization"), token):
            return _error(RequestError("Authorization", "expected 'Authorization: Bearer <token>'", status=401))
        return await call_next(request)

    @app.get("/health")
    async def health() -> dict[str, Any]:
        return {
            "status": "ok",
            "pending": batcher.pending,
            "batches": batcher.batches,
            "answered": batcher.answered,
            "largest_batch": batcher.largest_batch,
            "episodes": len(engine.sessions),
        }

    @app.get("/info")
    async def get_info() -> dict[str, Any]:
        return info

    @app.post("/act")
    async def act(request: Request) -> Response:
        try:
            body = await read_body(request, max_body)
            req = parse_request(body, num_images=engine.num_images, proprio_dim=engine.proprio_dim)
            future = batcher.submit(req)
        except RequestError as err:
            return _error(err)
        except RuntimeError as err:  # shutting down
            return JSONResponse({"error": str(err), "field": None}, status_code=503)
        try:
            answer: Answer = await asyncio.wrap_future(future)
        except ModelError as err:
            return JSONResponse(
                {"error": f"the model failed on this request; the server log has the traceback under id {err.error_id}",
                 "id": err.error_id},
                status_code=500,
            )
        content = encode_chunk(answer.actions, double_encoded=req.double_encoded, key=req.array_key)
        return JSONResponse(content, headers={STATS_HEADER: stats_header(answer)})

    @app.exception_handler(Exception)
    async def internal(_: Request, exc: Exception) -> JSONResponse:
        error_id = uuid.uuid4().hex[:12]
        log.error("internal error %s", error_id, exc_info=exc)
        return JSONResponse({"error": f"internal server error (id {error_id} in the server log)", "id": error_id},
                            status_code=500)

    return app
