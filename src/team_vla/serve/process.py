"""A ``team-vla serve`` child process on a free loopback port (tests, the load benchmark)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

SRC = Path(__file__).resolve().parents[2]  # the folder holding the team_vla package
START_TIMEOUT_S = 120


class ServerProcess:
    """``team-vla serve --port 0 ARGS`` in a child process; ``url`` once it listens.

    Only 127.0.0.1 is ever bound. Output is drained by threads (``stdout``/``stderr``
    lists), so the child never blocks on a full pipe.
    """

    def __init__(self, *args: str, token: str | None = None) -> None:
        env = {k: v for k, v in os.environ.items() if k != "TEAM_VLA_DEBUG"}
        src = str(SRC)
        env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "team_vla.cli", "serve", "--host", "127.0.0.1", "--port", "0", *args],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self._listening = threading.Event()
        self.url = ""
        threading.Thread(target=self._drain, args=(self.proc.stdout, self.stdout, True), daemon=True).start()
        threading.Thread(target=self._drain, args=(self.proc.stderr, self.stderr, False), daemon=True).start()
        if not self._listening.wait(START_TIMEOUT_S) or not self.url:
            self.kill()
            raise RuntimeError(f"server did not start: {''.join(self.stderr)[-2000:]}")
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:  # the socket listens before uvicorn serves: wait for a first answer
            try:
                self._health(token)
                break
            except Exception:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    self.kill()
                    raise
                time.sleep(0.2)

    @property
    def http_url(self) -> str:
        """The server's HTTP address (``url`` is ``ws://...`` for the openpi protocol)."""
        return self.url.replace("ws://", "http://", 1)

    def _health(self, token: str | None) -> None:
        if self.url.startswith("ws://"):  # the openpi protocol: GET /healthz answers OK
            import urllib.request

            with urllib.request.urlopen(self.http_url + "/healthz", timeout=10) as resp:
                if resp.status != 200:
                    raise RuntimeError(f"/healthz answered {resp.status}")
            return
        from team_vla.serve import PolicyClient

        PolicyClient(self.url, token=token, timeout=10).health()

    def _drain(self, stream: Any, sink: list[str], watch: bool) -> None:
        for line in stream:
            sink.append(line)
            if watch:
                m = re.search(r"listening on ((?:http|ws)://127\.0\.0\.1:\d+)", line)
                if m:
                    self.url = m.group(1)
                    self._listening.set()
        if watch:
            self._listening.set()  # the process ended without listening

    def terminate(self, timeout: float = 120) -> int:
        """SIGTERM, then wait; returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)
