"""The served model: per-episode method state and dynamic batching of concurrent requests.

How batching and per-episode state combine:

* Each episode id owns a copy of the method's compressor, made and ``reset()`` when the id
  is first seen or when a request says ``"reset": true`` (that episode only). A request
  without an id is answered as the first frame of a fresh episode (its own reset copy),
  so its answer depends only on its own inputs.
* The batcher gathers up to ``max_batch`` requests, waiting at most ``max_wait_s`` after
  the first one arrived, into one batched ``predict_action``; row ``i`` runs its own
  episode's compressor (:class:`~team_vla.compress.wrappers.rows.RowwiseCompressor`), so a batch gives
  every episode exactly what a sequence of single calls would.
* Two requests of the same episode never share a forward: the later one waits for the
  next batch, so an episode's state advances in arrival order.
* Requests with different ``unnorm_key`` values share the queue but not a forward.
* Episode state is bounded by count, by bytes and by idle time; a request for an episode
  whose state is gone (evicted, expired, or never started here, e.g. before a restart) is
  refused with a 409 unless it says ``reset``: state is never lost silently.
* The queue is bounded (a full queue is the caller's 503), a request whose caller gave up
  (hung up, or its deadline passed) before its forward is dropped, never computed.
"""

from __future__ import annotations

import copy
import logging
import math
import threading
import time
import uuid
from collections import OrderedDict, deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import torch

from team_vla.compress.base import Compressor
from team_vla.eval.policy import LayerLengths, kept_tokens, layer_lengths, visual_tokens_in
from team_vla.serve.limits import (
    DEFAULT_MAX_QUEUE,
    DEFAULT_MAX_SESSIONS,
    DEFAULT_REQUEST_TIMEOUT_S,
    DEFAULT_STATE_BYTES,
    DEFAULT_STATE_TTL_S,
)
from team_vla.serve.prepare import Prepared
from team_vla.compress.wrappers.rows import RowwiseCompressor, is_stateless
from team_vla.serve.wire import RequestError

log = logging.getLogger("team_vla.serve")

_GONE_REMEMBERED = 65536  # ids whose state was dropped, remembered to say why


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
    #: how many of the chunk's actions to execute before the next request (SpecPrune-VLA's
    #: re-plan on entering precise mode); None: all of them
    execute: int | None = None


class ModelError(RuntimeError):
    """The model failed on a valid request; ``error_id`` is in the server log."""

    def __init__(self, error_id: str) -> None:
        super().__init__(f"model error {error_id}")
        self.error_id = error_id


class EpisodeExpired(RequestError):
    """A request continues an episode whose state the server no longer holds (409)."""

    def __init__(self, episode: str, why: str) -> None:
        super().__init__("episode", f"episode state expired ({why}): send \"reset\": true to start it over",
                         status=409)


class QueueFull(RuntimeError):
    """The batcher's queue is at its bound (503 with ``retry_after_s``)."""

    def __init__(self, pending: int, retry_after_s: int) -> None:
        super().__init__(f"the server is busy: {pending} requests are queued (--max-queue); retry later")
        self.retry_after_s = retry_after_s


class DeadlineExceeded(RuntimeError):
    """A request's deadline passed before its forward ran (504)."""


def held_bytes(compressor: Compressor) -> int:
    """Bytes a compressor holds between frames: every tensor storage and array buffer it
    reaches (its attributes, their containers and objects, its stats), each counted once and
    whole (a view holds its whole storage), or what the method reports
    (``stats.state_bytes``) where that is more. Modules are skipped (shared weights are no
    episode's state)."""
    reported = getattr(compressor.stats, "state_bytes", None)
    return max(int(sum(reported)) if reported else 0, reachable_bytes(compressor))


def reachable_bytes(root: Any) -> int:
    """The tensor storages and numpy buffers reachable from ``root``, each counted once."""
    seen: set[int] = set()
    buffers: dict[Any, int] = {}
    stack = [root]
    while stack:
        value = stack.pop()
        if id(value) in seen or value is None or isinstance(value, (str, bytes, int, float, bool, type)):
            continue
        seen.add(id(value))
        if isinstance(value, torch.Tensor):
            storage = value.untyped_storage()
            key = ("t", storage.data_ptr() or id(storage), value.device)
            buffers[key] = max(buffers.get(key, 0), storage.nbytes())
        elif isinstance(value, np.ndarray):
            base = value
            while isinstance(base.base, np.ndarray):
                base = base.base
            buffers[("a", id(base))] = base.nbytes
        elif isinstance(value, torch.nn.Module):
            continue
        elif isinstance(value, dict):
            stack.extend(value.keys())
            stack.extend(value.values())
        elif isinstance(value, (list, tuple, set, frozenset, deque)):
            stack.extend(value)
        else:
            stack.extend(getattr(value, "__dict__", {}).values())
            stack.extend(getattr(value, slot) for slot in getattr(type(value), "__slots__", ()) if
                         isinstance(slot, str) and hasattr(value, slot))
    return sum(buffers.values())


@dataclass
class _Episode:
    compressor: Compressor
    last_used: float
    nbytes: int = 0


class Sessions:
    """Episode id -> that episode's compressor, bounded by count, total bytes and idle time.

    The least recently used episodes go first when a bound is passed; each dropped id is
    remembered (bounded) so that its next request hears why. An id the table does not hold
    is only started by a request with ``reset`` (for stateless methods nothing is held).
    """

    def __init__(self, template: Compressor, max_sessions: int = DEFAULT_MAX_SESSIONS,
                 max_bytes: int = DEFAULT_STATE_BYTES, ttl_s: float = DEFAULT_STATE_TTL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        template.reset()
        self.template = template
        self.stateless = is_stateless(template)
        self.max_sessions, self.max_bytes, self.ttl_s, self.clock = max_sessions, max_bytes, ttl_s, clock
        self._table: OrderedDict[str, _Episode] = OrderedDict()
        self._gone: OrderedDict[str, str] = OrderedDict()
        self.evicted = 0
        self.expired = 0

    def fresh(self) -> Compressor:
        if self.stateless:
            return self.template
        c = copy.deepcopy(self.template)
        c.reset()
        return c

    def get(self, episode: str | None, reset: bool) -> Compressor:
        """The compressor for this request (a new one where the request says ``reset``);
        :class:`EpisodeExpired` for an id without state and without ``reset``."""
        if episode is None or self.stateless:
            return self.fresh()
        now = self.clock()
        self.expire(now)
        entry = self._table.get(episode)
        if entry is None and not reset:
            why = self._gone.get(episode, "the server holds no state for this id: it was never started with "
                                          "\"reset\": true here, or the server restarted")
            raise EpisodeExpired(episode, why)
        if entry is None or reset:
            entry = _Episode(self.fresh(), now)
            self._table[episode] = entry
            self._gone.pop(episode, None)
        entry.last_used = now
        self._table.move_to_end(episode)
        self._bound(keep=episode)
        return entry.compressor

    def account(self, episodes: Sequence[str | None]) -> None:
        """After a forward: measure what these episodes now hold, then apply the byte bound."""
        for ep in episodes:
            entry = self._table.get(ep) if ep is not None else None
            if entry is not None:
                entry.nbytes = held_bytes(entry.compressor)
        self._bound(keep=episodes[-1] if episodes else None)

    def expire(self, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        while self._table:
            ep, entry = next(iter(self._table.items()))
            idle = now - entry.last_used
            if idle <= self.ttl_s:
                break
            self._drop(ep, f"idle for {idle:.0f} s, over the --state-ttl-s of {self.ttl_s:g} s")
            self.expired += 1

    def next_expiry_s(self, now: float | None = None) -> float | None:
        """Seconds until the least recently used episode passes its idle bound (None: none held)."""
        if not self._table:
            return None
        now = self.clock() if now is None else now
        return max(0.0, next(iter(self._table.values())).last_used + self.ttl_s - now)

    def _bound(self, keep: str | None) -> None:
        while len(self._table) > self.max_sessions:
            self._drop(next(iter(self._table)), f"evicted: more than --max-episodes {self.max_sessions} episodes held")
            self.evicted += 1
        while self.nbytes > self.max_bytes and len(self._table) > 1:
            ep = next(iter(self._table))
            if ep == keep:
                break
            self._drop(ep, f"evicted: episodes' state over the --state-mb bound of {self.max_bytes / 2**20:g} MiB")
            self.evicted += 1

    def _drop(self, episode: str, why: str) -> None:
        del self._table[episode]
        self._gone[episode] = why
        while len(self._gone) > _GONE_REMEMBERED:
            self._gone.popitem(last=False)

    @property
    def nbytes(self) -> int:
        # a snapshot first (one C call, atomic under the GIL): /health reads this on the event
        # loop while the batcher's thread may drop expired episodes
        return sum(e.nbytes for e in list(self._table.values()))

    def summary(self) -> dict[str, Any]:
        return {"episodes": len(self._table), "state_bytes": self.nbytes, "episodes_evicted": self.evicted,
                "episodes_expired": self.expired}

    def __len__(self) -> int:
        return len(self._table)


class Engine:
    """Runs batches of prepared requests through one model (from one thread at a time)."""

    def __init__(self, model: Any, default_unnorm_key: str, sessions: Sessions | None = None) -> None:
        self.model = model
        self.default_unnorm_key = model.resolve_unnorm_key(default_unnorm_key)
        self.sessions = sessions if sessions is not None else Sessions(model.compressor)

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

    def run(self, items: Sequence[Prepared], compressors: Sequence[Compressor]) -> list[Answer]:
        """One batched forward; every request must use the same unnorm key."""
        requests = [p.request for p in items]
        keys = {self.resolve_key(r.unnorm_key) for r in requests}
        if len(keys) != 1:
            raise ValueError(f"one forward needs one unnorm_key, got {sorted(keys)}")
        key = keys.pop()
        shared = self.sessions.stateless or len(requests) == 1
        self.model.compressor = compressors[0] if shared else RowwiseCompressor(compressors)
        t0 = time.perf_counter()
        inputs = self.model.processor.encode_text([r.instruction for r in requests])
        inputs["pixel_values"] = torch.stack([p.pixel_values for p in items])
        actions = self.model.predict_from_inputs(inputs, np.stack([r.state for r in requests]), key)
        actions = actions.reshape(len(requests), -1, actions.shape[-1])  # one action (OpenVLA): a chunk of 1
        forward_ms = (time.perf_counter() - t0) * 1e3
        execute = observe_chunks(compressors, actions, shared)
        answers = []
        for i in range(len(requests)):
            stats = self.model.last_stats if shared else compressors[i].stats.resolve()
            row = i if shared else 0
            s1, s2 = kept_tokens(stats, row)
            timings = dict(getattr(self.model.last_stats, "timings_ms", {}) or {})
            answers.append(Answer(np.asarray(actions[i], dtype=np.float64), len(requests), forward_ms, s1, s2, timings,
                                  layer_lengths(stats, row), visual_tokens_in(stats, row), execute[i]))
        return answers

    def observe(self, prepared: Prepared) -> None:
        """``POST /observe``: an executed env step's frames (prepared as a query's) to that
        episode's method, if it keeps a per-step buffer (``needs_step_frames``: SpecPrune-VLA)."""
        request = prepared.request
        compressor = self.sessions.get(request.episode, request.reset)
        if getattr(compressor, "needs_step_frames", False):
            compressor.observe_step_frames(self.model.pixel_frames(prepared.pixel_values[None]))


def observe_chunks(compressors: Sequence[Compressor], actions: np.ndarray, shared: bool) -> list[int | None]:
    """Hand each row's answered chunk to its episode's method, as the local policy does before
    executing it (SpecPrune-VLA's velocity switch); per row, how many actions to execute."""
    if shared:
        if len(actions) != 1:
            return [None] * len(actions)  # a stateless method shared by several rows: no motion state
        return [compressors[0].observe_actions(np.asarray(actions[0]))]
    return [c.observe_actions(np.asarray(a)) for c, a in zip(compressors, actions)]


@dataclass
class _Item:
    prepared: Prepared
    future: Future
    arrived: float
    deadline: float

    @property
    def request(self) -> Any:
        return self.prepared.request


class Batcher:
    """Gathers concurrent requests into batched forwards on one worker thread.

    At most ``max_queue`` requests wait (:class:`QueueFull` past that). A request whose
    future was cancelled (its client hung up) or whose deadline passed before its forward
    is dropped without being computed.
    """

    def __init__(self, engine: Engine, max_batch: int = 8, max_wait_s: float = 0.005,
                 max_queue: int = DEFAULT_MAX_QUEUE, timeout_s: float = DEFAULT_REQUEST_TIMEOUT_S) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if max_wait_s < 0:
            raise ValueError(f"max_wait_s must be >= 0, got {max_wait_s}")
        if max_queue < 1:
            raise ValueError(f"max_queue must be >= 1, got {max_queue}")
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        self.engine, self.max_batch, self.max_wait_s = engine, max_batch, max_wait_s
        self.max_queue, self.timeout_s = max_queue, timeout_s
        self._pending: list[_Item] = []
        self._cond = threading.Condition()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self.batches = 0
        self.answered = 0
        self.largest_batch = 0
        self.dropped = 0  # cancelled (client gone) or past their deadline before their forward
        self.refused = 0  # queue full
        self._forward_s = 0.0  # running mean of a forward's wall time

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="team-vla-batcher", daemon=True)
        self._thread.start()

    def stop(self, timeout: float | None = None) -> None:
        """Answer everything already queued, then stop the worker (wait at most ``timeout`` s)."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def pending(self) -> int:
        """Requests waiting for a forward (not counting those whose client hung up)."""
        with self._cond:
            return sum(not i.future.cancelled() for i in self._pending)

    def _purge(self) -> None:
        """Forget queued requests whose client hung up (their futures were cancelled)."""
        live = [i for i in self._pending if not i.future.cancelled()]
        self.dropped += len(self._pending) - len(live)
        self._pending = live

    def submit(self, prepared: Prepared) -> Future:
        """Queue a prepared request; the future resolves to its :class:`Answer`."""
        self.engine.resolve_key(prepared.request.unnorm_key)  # a bad key is the client's error, not a batch's
        fut: Future = Future()
        now = time.monotonic()
        with self._cond:
            if self._stopping:
                raise RuntimeError("the server is shutting down")
            self._purge()
            if len(self._pending) >= self.max_queue:
                self.refused += 1
                raise QueueFull(len(self._pending), self.retry_after_s(len(self._pending)))
            self._pending.append(_Item(prepared, fut, now, now + self.timeout_s))
            self._cond.notify_all()
        return fut

    def retry_after_s(self, pending: int) -> int:
        """Seconds until a queue of ``pending`` requests has likely been served (at least 1)."""
        return max(1, math.ceil((pending / self.max_batch + 1) * self._forward_s))

    # ------------------------------------------------------------------ worker
    def _take(self) -> list[_Item]:
        """The next batch: oldest first, one request per episode, one unnorm key."""
        self._purge()
        if not self._pending:
            return []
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
                while True:
                    self._purge()
                    if self._pending or self._stopping:
                        break
                    # idle: wake when the oldest episode's state expires, so that it is freed
                    # by time, not only when the next request with an episode id arrives
                    self._cond.wait(self._expire_idle())
                if not self._pending:
                    return  # stopping and drained
                while len(self._pending) < self.max_batch and not self._stopping:
                    self._purge()  # the window runs from the oldest request still wanted
                    if not self._pending:
                        break
                    left = self._pending[0].arrived + self.max_wait_s - time.monotonic()
                    if left <= 0:
                        break
                    self._cond.wait(left)
                batch = self._take()
            if batch:
                self._run(batch)

    def _expire_idle(self) -> float | None:
        """Drop the episodes past their idle bound; the seconds until the next one is due."""
        sessions = self.engine.sessions
        sessions.expire()
        due = sessions.next_expiry_s()
        return None if due is None else due + 0.01

    def _live(self, batch: list[_Item]) -> list[_Item]:
        """The items still worth a forward: not cancelled, not past their deadline, and (for
        stateful methods) with episode state to continue; the others are answered here."""
        now = time.monotonic()
        live = []
        for item in batch:
            if not item.future.set_running_or_notify_cancel():
                self.dropped += 1
                continue
            if now > item.deadline:
                self.dropped += 1
                item.future.set_exception(DeadlineExceeded(
                    f"the request waited {now - item.arrived:.1f} s, past its deadline of {self.timeout_s:g} s "
                    "(--request-timeout-s), before its forward"))
                continue
            live.append(item)
        return live

    def _run(self, batch: list[_Item]) -> None:
        live = self._live(batch)
        for item in [i for i in live if i.request.observe]:  # frames only, in arrival order on this thread
            live.remove(item)
            self._observe(item)
        if not live:
            return
        try:
            answers, live = self._forward(live)
        except Exception as err:
            if len(live) > 1:  # one poisoned sample must not fail the others: retry one by one
                for item in live:
                    self._run_alone(item)
            elif isinstance(err, RequestError):  # the engine refused it (e.g. pi0's episode noise is gone)
                live[0].future.set_exception(err)
            else:
                self._fail(live[0])
            return
        for item, answer in zip(live, answers):
            item.future.set_result(answer)
        if live:
            self._count(len(live), answers[0].forward_ms)

    def _observe(self, item: _Item) -> None:
        try:
            self.engine.observe(item.prepared)
        except RequestError as err:  # e.g. the episode's state expired (409)
            item.future.set_exception(err)
            return
        except Exception:
            self._fail(item)
            return
        item.future.set_result(None)

    def _run_alone(self, item: _Item) -> None:
        try:
            answers, live = self._forward([item])
        except RequestError as err:  # the engine refused this request (e.g. pi0's episode noise is gone)
            item.future.set_exception(err)
            return
        except Exception:
            self._fail(item)
            return
        if live:
            item.future.set_result(answers[0])
            self._count(1, answers[0].forward_ms)

    def _forward(self, items: list[_Item]) -> tuple[list[Answer], list[_Item]]:
        """The forward of the items whose episode state exists (the others get their 409)."""
        sessions = self.engine.sessions
        compressors, live = [], []
        for item in items:
            if item.future.done():  # answered (a 409) by an earlier try of this batch
                continue
            try:
                compressors.append(sessions.get(item.request.episode, item.request.reset))
            except RequestError as err:
                item.future.set_exception(err)
                continue
            live.append(item)
        if not live:
            return [], []
        if not sessions.stateless and len({id(c) for c in compressors}) != len(compressors):
            raise RuntimeError("two rows of one batch share an episode's state")  # _take prevents this
        answers = self.engine.run([i.prepared for i in live], compressors)
        sessions.account([i.request.episode for i in live])
        return answers, live

    def _fail(self, item: _Item) -> None:
        error_id = uuid.uuid4().hex[:12]
        log.exception("model error %s on a request (episode=%r)", error_id, item.request.episode)
        item.future.set_exception(ModelError(error_id))

    def _count(self, n: int, forward_ms: float) -> None:
        self.batches += 1
        self.answered += n
        self.largest_batch = max(self.largest_batch, n)
        self._forward_s += (forward_ms / 1e3 - self._forward_s) * (0.2 if self.batches > 1 else 1.0)

    def summary(self) -> dict[str, Any]:
        """Traffic figures for an authenticated ``/health``."""
        return {"pending": self.pending, "batches": self.batches, "answered": self.answered,
                "largest_batch": self.largest_batch, "dropped": self.dropped, "refused_queue_full": self.refused,
                "max_queue": self.max_queue, **self.engine.sessions.summary()}
