"""The served model: per-episode method state and dynamic batching of concurrent requests.

How batching and per-episode state combine:

* Each episode id owns a copy of the method's compressor, made and ``reset()`` when the id
  is first seen or when a request says ``"reset": true`` (that episode only). A request
  without an id is answered as the first frame of a fresh episode (its own reset copy),
  so its answer depends only on its own inputs.
* The batcher gathers up to ``max_batch`` requests, waiting at most ``max_wait_s`` after
  the first one arrived, into one batched ``predict_action``; row ``i`` runs its own
  episode's compressor (:class:`~team_vla.serve.rows.RowwiseCompressor`), so a batch gives
  every episode exactly what a sequence of single calls would.
* Two requests of the same episode never share a forward: the later one waits for the
  next batch, so an episode's state advances in arrival order.
* Requests with different ``unnorm_key`` values share the queue but not a forward.
"""

from __future__ import annotations

import copy
import logging
import threading
import time
import uuid
from collections import OrderedDict
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from team_vla.compress.base import Compressor
from team_vla.eval.policy import LayerLengths, kept_tokens, layer_lengths, visual_tokens_in
from team_vla.serve.rows import RowwiseCompressor, is_stateless
from team_vla.serve.wire import ActRequest, RequestError

log = logging.getLogger("team_vla.serve")

DEFAULT_MAX_SESSIONS = 4096


@dataclass(frozen=True)
class Answer:
    """One request's chunk and what its forward cost."""

    actions: np.ndarray  # (K, action_dim) float64, un-normalised
    batch_size: int  # rows of the forward it shared
    forward_ms: float  # wall time of that forward
    kept_stage1: float | None = None
    kept_stage2: float | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    layer_lengths: LayerLengths | None = None  # this row's per-layer (tokens, keys, MLP tokens)
    visual_in: float | None = None  # this row's visual tokens before any method


class ModelError(RuntimeError):
    """The model failed on a valid request; ``error_id`` is in the server log."""

    def __init__(self, error_id: str) -> None:
        super().__init__(f"model error {error_id}")
        self.error_id = error_id


class Sessions:
    """Episode id -> that episode's compressor (least recently used ids are forgotten)."""

    def __init__(self, template: Compressor, max_sessions: int = DEFAULT_MAX_SESSIONS) -> None:
        template.reset()
        self.template = template
        self.stateless = is_stateless(template)
        self.max_sessions = max_sessions
        self._table: OrderedDict[str, Compressor] = OrderedDict()

    def fresh(self) -> Compressor:
        if self.stateless:
            return self.template
        c = copy.deepcopy(self.template)
        c.reset()
        return c

    def get(self, episode: str | None, reset: bool) -> Compressor:
        """The compressor for this request (a new or reset one where the request asks)."""
        if episode is None:
            return self.fresh()
        c = self._table.get(episode)
        if c is None or reset:
            c = self.fresh()
            self._table[episode] = c
            while len(self._table) > self.max_sessions:
                self._table.popitem(last=False)
        self._table.move_to_end(episode)
        return c

    def __len__(self) -> int:
        return len(self._table)


class Engine:
    """Runs batches of validated requests through one model (from one thread at a time)."""

    def __init__(self, model: Any, default_unnorm_key: str, max_sessions: int = DEFAULT_MAX_SESSIONS) -> None:
        self.model = model
        self.default_unnorm_key = model.resolve_unnorm_key(default_unnorm_key)
        self.sessions = Sessions(model.compressor, max_sessions)

    @property
    def num_images(self) -> int:
        return int(self.model.config.num_images)

    @property
    def proprio_dim(self) -> int:
        return int(self.model.config.proprio_dim)

    @property
    def unnorm_keys(self) -> list[str]:
        return sorted(self.model.norm_stats)

    def resolve_key(self, key: str | None) -> str:
        """The request's statistics key, or a 422 naming the available ones."""
        if key is None:
            return self.default_unnorm_key
        if key not in self.model.norm_stats:
            raise RequestError("unnorm_key", f"{key!r} is not in the model's statistics; available: {self.unnorm_keys}")
        return key

    def run(self, requests: Sequence[ActRequest], compressors: Sequence[Compressor]) -> list[Answer]:
        """One batched forward; every request must use the same unnorm key."""
        keys = {self.resolve_key(r.unnorm_key) for r in requests}
        if len(keys) != 1:
            raise ValueError(f"one forward needs one unnorm_key, got {sorted(keys)}")
        key = keys.pop()
        shared = self.sessions.stateless or len(requests) == 1
        self.model.compressor = compressors[0] if shared else RowwiseCompressor(compressors)
        t0 = time.perf_counter()
        actions = self.model.predict_action(
            [list(r.images) for r in requests],
            [r.instruction for r in requests],
            np.stack([r.state for r in requests]),
            unnorm_key=key,
        )
        forward_ms = (time.perf_counter() - t0) * 1e3
        answers = []
        for i in range(len(requests)):
            stats = self.model.last_stats if shared else compressors[i].stats
            row = i if shared else 0
            s1, s2 = kept_tokens(stats, row)
            timings = dict(getattr(self.model.last_stats, "timings_ms", {}) or {})
            answers.append(Answer(np.asarray(actions[i], dtype=np.float64), len(requests), forward_ms, s1, s2, timings,
                                  layer_lengths(stats, row), visual_tokens_in(stats, row)))
        return answers


@dataclass
class _Item:
    request: ActRequest
    future: Future
    arrived: float


class Batcher:
    """Gathers concurrent requests into batched forwards on one worker thread."""

    def __init__(self, engine: Engine, max_batch: int = 8, max_wait_s: float = 0.005) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if max_wait_s < 0:
            raise ValueError(f"max_wait_s must be >= 0, got {max_wait_s}")
        self.engine, self.max_batch, self.max_wait_s = engine, max_batch, max_wait_s
        self._pending: list[_Item] = []
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self.batches = 0
        self.answered = 0
        self.largest_batch = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="team-vla-batcher", daemon=True)
        self._thread.start()

    def stop(self, timeout: float | None = None) -> None:
        """Answer everything already queued, then stop the worker."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def pending(self) -> int:
        with self._cond:
            return len(self._pending)

    def submit(self, request: ActRequest) -> Future:
        """Queue a validated request; the future resolves to its :class:`Answer`."""
        self.engine.resolve_key(request.unnorm_key)  # a bad key is the client's error, not a batch's
        fut: Future = Future()
        with self._cond:
            if self._stopping:
                raise RuntimeError("the server is shutting down")
            self._pending.append(_Item(request, fut, time.monotonic()))
            self._cond.notify_all()
        return fut

    # ------------------------------------------------------------------ worker
    def _take(self) -> list[_Item]:
        """The next batch: oldest first, one request per episode, one unnorm key."""
        first = self._pending[0]
        key = self.engine.resolve_key(first.request.unnorm_key)
        batch, episodes, rest = [], set(), []
        for item in self._pending:
            ep = item.request.episode
            same_key = self.engine.resolve_key(item.request.unnorm_key) == key
            if len(batch) < self.max_batch and same_key and (ep is None or ep not in episodes):
                batch.append(item)
                if ep is not None:
                    episodes.add(ep)
            else:
                rest.append(item)
        self._pending = rest
        return batch

    def _loop(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._stopping:
                    self._cond.wait()
                if not self._pending:
                    return  # stopping and drained
                deadline = self._pending[0].arrived + self.max_wait_s
                while len(self._pending) < self.max_batch and not self._stopping:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                batch = self._take()
            self._run(batch)

    def _run(self, batch: list[_Item]) -> None:
        live = [item for item in batch if item.future.set_running_or_notify_cancel()]
        if not live:
            return
        try:
            answers = self._forward(live)
        except Exception:
            if len(live) > 1:  # one poisoned sample must not fail the others: retry one by one
                for item in live:
                    self._run_alone(item)
                return
            self._fail(live[0])
            return
        for item, answer in zip(live, answers):
            item.future.set_result(answer)
        self._count(len(live))

    def _run_alone(self, item: _Item) -> None:
        try:
            (answer,) = self._forward([item])
        except Exception:
            self._fail(item)
            return
        item.future.set_result(answer)
        self._count(1)

    def _forward(self, items: list[_Item]) -> list[Answer]:
        sessions = self.engine.sessions
        compressors = [sessions.get(i.request.episode, i.request.reset) for i in items]
        if not sessions.stateless and len({id(c) for c in compressors}) != len(compressors):
            raise RuntimeError("two rows of one batch share an episode's state")  # _take prevents this
        return self.engine.run([i.request for i in items], compressors)

    def _fail(self, item: _Item) -> None:
        error_id = uuid.uuid4().hex[:12]
        log.exception("model error %s on a request (episode=%r)", error_id, item.request.episode)
        item.future.set_exception(ModelError(error_id))

    def _count(self, n: int) -> None:
        self.batches += 1
        self.answered += n
        self.largest_batch = max(self.largest_batch, n)
