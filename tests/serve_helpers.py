"""The app of ``team-vla serve`` on uvicorn in a thread of the test process, and raw HTTP
helpers: a server per test module for a fraction of a child process's start-up cost."""

from __future__ import annotations

import http.client
import json
import logging
import threading
import time
from contextlib import contextmanager
from typing import Any, Iterator


class ErrorLog(logging.Handler):
    """Collects the server's log records at ERROR and above (a traceback is logged there)."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@contextmanager
def serving(app: Any, ws_options: dict[str, Any] | None = None,
            header_timeout_s: float = 5.0) -> Iterator[tuple[str, ErrorLog]]:
    """``app`` served on a free 127.0.0.1 port with ``team-vla serve``'s protocol class:
    yields ``("127.0.0.1:PORT", the error log)``; stops the server afterwards."""
    import uvicorn

    from team_vla.serve.server import bind, timed_protocol

    errors = ErrorLog()
    logging.getLogger().addHandler(errors)
    sock = bind("127.0.0.1", 0)
    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on", http=timed_protocol(header_timeout_s),
                            **(ws_options or {}))
    srv = uvicorn.Server(config)
    thread = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not srv.started and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        assert srv.started, "the in-process server did not start"
        yield "127.0.0.1:%d" % sock.getsockname()[1], errors
    finally:
        srv.should_exit = True
        thread.join(30)
        sock.close()
        logging.getLogger().removeHandler(errors)


def post(hostport: str, body: bytes, path: str = "/act",
         headers: dict[str, str] | None = None) -> tuple[int, Any, dict[str, str]]:
    """One HTTP POST on a new connection: (status, the JSON answer or None, lower-cased headers)."""
    host, port = hostport.split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=60)
    try:
        conn.request("POST", path, body=body, headers={"Content-Type": "application/json", **(headers or {})})
        resp = conn.getresponse()
        data = resp.read()
        return resp.status, json.loads(data) if data else None, {k.lower(): v for k, v in resp.getheaders()}
    finally:
        conn.close()
