"""Per-episode results in SQLite, written as episodes finish, so that a rerun resumes.

A *run* is identified by a key over everything that changes what an episode means: the
suite, the method and its full config, the model id, the step cap, the base seed and the
simulator's package versions (other physics, other episodes). Each episode row is keyed
(run, task, trial). It is inserted as ``started`` before the episode runs and turned
``finished`` in one transaction when it ends; only ``finished`` rows count. An episode
that raised is ``finished`` as a failure with its error's type and message (as the official
eval counts it), so a reproducible crash cannot raise the success rate. A real
interruption (Ctrl-C, SIGTERM, SIGKILL) leaves at most a ``started`` row, which the next
run reruns; the primary key makes an episode impossible to count twice. WAL journaling
and a busy timeout let shards of one run write the same file concurrently.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import socket
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

SCHEMA_VERSION = 3
#: columns each schema version added, in order; older files are upgraded in place on open
_MIGRATIONS: dict[int, list[str]] = {
    2: [
        "ALTER TABLE runs ADD COLUMN simulator_json TEXT NOT NULL DEFAULT '{}'",
        "ALTER TABLE episodes ADD COLUMN error_type TEXT",
        "ALTER TABLE episodes ADD COLUMN error_message TEXT",
    ],
    3: ["ALTER TABLE episodes ADD COLUMN layer_lengths_json TEXT"],
}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    run_key TEXT PRIMARY KEY,
    suite TEXT NOT NULL,
    method TEXT NOT NULL,
    preset TEXT,
    config_json TEXT NOT NULL,
    model_id TEXT NOT NULL,
    max_steps INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    team_vla_version TEXT NOT NULL,
    created_at TEXT NOT NULL,
    simulator_json TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE IF NOT EXISTS episodes (
    run_key TEXT NOT NULL REFERENCES runs(run_key),
    suite TEXT NOT NULL,
    task_id INTEGER NOT NULL,
    task_name TEXT NOT NULL,
    instruction TEXT NOT NULL,
    trial INTEGER NOT NULL,
    seed INTEGER NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('started', 'finished')),
    attempts INTEGER NOT NULL DEFAULT 1,
    success INTEGER,
    steps INTEGER,
    max_steps INTEGER NOT NULL,
    num_queries INTEGER,
    latency_mean_ms REAL,
    latency_p50_ms REAL,
    latency_p90_ms REAL,
    latencies_ms TEXT,
    kept_stage1_mean REAL,
    kept_stage2_mean REAL,
    timings_ms TEXT,
    method TEXT NOT NULL,
    config_json TEXT NOT NULL,
    model_id TEXT NOT NULL,
    team_vla_version TEXT NOT NULL,
    device TEXT,
    dtype TEXT,
    host TEXT,
    pid INTEGER,
    wall_s REAL,
    video_path TEXT,
    started_at TEXT NOT NULL,
    finished_at TEXT,
    error_type TEXT,
    error_message TEXT,
    layer_lengths_json TEXT,  -- per-layer means of the queries' (tokens, keys, MLP tokens): report's FLOPs
    PRIMARY KEY (run_key, task_id, trial)
);
"""


def now_utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


#: the per-layer series a query's ``layer_lengths`` holds, in order
LAYER_SERIES = ("seq", "kv", "mlp")


def mean_layer_lengths_json(
    per_query: Sequence[Sequence[Sequence[int]]] | None, visual_in: Sequence[float] | None = None
) -> str | None:
    """``{"queries": n, "seq": [...], "kv": [...], "mlp": [...], "visual_in": v}``: the per-layer
    means of an episode's queries' (sequence, key, MLP lengths) and the mean visual tokens the
    model produced before any method (None if not reported), or None without any lengths."""
    if not per_query:
        return None
    if any(len(q) != len(LAYER_SERIES) for q in per_query):
        raise ValueError(f"each query's layer_lengths must hold {len(LAYER_SERIES)} series {LAYER_SERIES}")
    depths = {len(series) for q in per_query for series in q}
    if len(depths) != 1:
        raise ValueError(f"layer_lengths of one episode must all have the same depth, got depths {sorted(depths)}")
    out: dict[str, Any] = {"queries": len(per_query)}
    for i, name in enumerate(LAYER_SERIES):
        mean = np.mean(np.array([q[i] for q in per_query], dtype=np.float64), axis=0)
        out[name] = [round(float(x), 3) for x in mean]
    out["visual_in"] = round(float(np.mean(visual_in)), 3) if visual_in else None
    return json.dumps(out)


def latency_stats(values: Iterable[float]) -> dict[str, float | int | None]:
    """mean / p50 / p90 (numpy's linear interpolation) and count of a list of latencies."""
    arr = np.asarray(list(values), dtype=np.float64)
    if arr.size == 0:
        return {"mean": None, "p50": None, "p90": None, "count": 0}
    return {
        "mean": float(arr.mean()),
        "p50": float(np.percentile(arr, 50)),
        "p90": float(np.percentile(arr, 90)),
        "count": int(arr.size),
    }


@dataclass(frozen=True)
class RunSpec:
    """Everything that identifies a run (the key) plus descriptive labels."""

    suite: str
    method: str
    config: dict[str, Any]
    model_id: str
    max_steps: int
    seed: int
    preset: str | None = None  # label only: the config is what counts
    simulator: dict[str, str] = field(default_factory=dict)  # package -> version (robosuite, mujoco, ...)

    @property
    def config_json(self) -> str:
        return json.dumps(self.config, sort_keys=True)

    @property
    def simulator_json(self) -> str:
        return json.dumps(self.simulator, sort_keys=True)

    @property
    def key(self) -> str:
        """16 hex digits over suite, method, config, model, max_steps, seed and simulator versions.

        Without simulator versions (tests with a fake env) the key is the one schema 1 used.
        """
        ident: dict[str, Any] = {
            "suite": self.suite,
            "method": self.method,
            "config": self.config,
            "model_id": self.model_id,
            "max_steps": int(self.max_steps),
            "seed": int(self.seed),
        }
        if self.simulator:
            ident["simulator"] = self.simulator
        return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class EpisodeKey:
    task_id: int
    trial: int


class StoreError(ValueError):
    """The results database cannot be opened or written (message names the path)."""


class ResultStore:
    """The SQLite results file. One instance per process; safe across processes."""

    def __init__(self, path: str | Path, timeout_s: float = 60.0, readonly: bool = False) -> None:
        self.path = Path(path).expanduser()
        self.readonly = readonly
        if self.path.is_dir():
            raise StoreError(f"--db {self.path} is a directory; expected a database file path")
        if readonly:
            self._open_readonly(timeout_s)
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise StoreError(f"cannot create the folder of --db {self.path}: {err.strerror or err}") from err
        try:
            self.conn = sqlite3.connect(str(self.path), timeout=timeout_s, isolation_level=None)
            self.conn.row_factory = sqlite3.Row
            self.conn.execute("PRAGMA journal_mode=WAL")
            self.conn.execute("PRAGMA synchronous=NORMAL")
            self.conn.executescript(_SCHEMA)  # CREATE ... IF NOT EXISTS: older tables stay as they are
            with self._tx():
                self.conn.execute(
                    "INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
                )
                self._migrate()
        except sqlite3.DatabaseError as err:
            raise StoreError(f"cannot write the results database --db {self.path}: {err}") from err
        self._check_version()

    def _migrate(self) -> None:
        """Upgrade an older file in place (inside the caller's transaction)."""
        row = self.conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        version = int(row["value"])
        for target in range(version + 1, SCHEMA_VERSION + 1):
            for sql in _MIGRATIONS.get(target, []):
                self.conn.execute(sql)
            self.conn.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(target),))

    def _open_readonly(self, timeout_s: float) -> None:
        if not self.path.is_file():
            raise FileNotFoundError(f"results database not found: {self.path}")
        try:
            self.conn = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True, timeout=timeout_s)
            self.conn.row_factory = sqlite3.Row
            self._check_version()
        except sqlite3.DatabaseError as err:
            raise StoreError(f"{self.path} is not a team-vla results database: {err}") from err

    def _check_version(self) -> None:
        """Writable files have the current schema (after the upgrade); read-only ones may be older."""
        version = self.conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        found = int(version["value"]) if version is not None else None
        readable = range(1, SCHEMA_VERSION + 1) if self.readonly else range(SCHEMA_VERSION, SCHEMA_VERSION + 1)
        if found not in readable:
            raise StoreError(
                f"--db {self.path} has schema version {found}, "
                f"this team-vla reads versions 1..{SCHEMA_VERSION} and writes version {SCHEMA_VERSION}"
            )

    # ------------------------------------------------------------------ plumbing
    def _tx(self) -> "_Transaction":
        return _Transaction(self.conn)

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> "ResultStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ runs
    def ensure_run(self, run: RunSpec, version: str) -> str:
        """Register ``run`` (idempotent) and return its key."""
        with self._tx():
            self.conn.execute(
                "INSERT OR IGNORE INTO runs(run_key, suite, method, preset, config_json, model_id, max_steps, "
                "seed, team_vla_version, created_at, simulator_json) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                (
                    run.key,
                    run.suite,
                    run.method,
                    run.preset,
                    run.config_json,
                    run.model_id,
                    int(run.max_steps),
                    int(run.seed),
                    version,
                    now_utc(),
                    run.simulator_json,
                ),
            )
        return run.key

    def finished(self, run_key: str) -> set[EpisodeKey]:
        rows = self.conn.execute(
            "SELECT task_id, trial FROM episodes WHERE run_key=? AND status='finished'", (run_key,)
        ).fetchall()
        return {EpisodeKey(r["task_id"], r["trial"]) for r in rows}

    # ------------------------------------------------------------------ episodes
    def mark_started(
        self,
        run: RunSpec,
        *,
        task_id: int,
        task_name: str,
        instruction: str,
        trial: int,
        seed: int,
        version: str,
        device: str | None = None,
        dtype: str | None = None,
        host: str | None = None,
        pid: int | None = None,
    ) -> bool:
        """Record that an episode starts. False if it is already finished (then skip it).

        A ``started`` row left by an interrupted attempt is taken over (``attempts`` + 1).
        ``host`` / ``pid``: the process that runs the episode (default: this one; a Ray
        driver names the worker it sends the episode to).
        """
        host = socket.gethostname() if host is None else host
        pid = os.getpid() if pid is None else int(pid)
        with self._tx():
            row = self.conn.execute(
                "SELECT status FROM episodes WHERE run_key=? AND task_id=? AND trial=?", (run.key, task_id, trial)
            ).fetchone()
            if row is not None and row["status"] == "finished":
                return False
            if row is None:
                self.conn.execute(
                    "INSERT INTO episodes(run_key, suite, task_id, task_name, instruction, trial, seed, status, "
                    "max_steps, method, config_json, model_id, team_vla_version, device, dtype, host, pid, "
                    "started_at) VALUES (?,?,?,?,?,?,?,'started',?,?,?,?,?,?,?,?,?,?)",
                    (
                        run.key,
                        run.suite,
                        task_id,
                        task_name,
                        instruction,
                        trial,
                        seed,
                        int(run.max_steps),
                        run.method,
                        run.config_json,
                        run.model_id,
                        version,
                        device,
                        dtype,
                        host,
                        pid,
                        now_utc(),
                    ),
                )
            else:
                self.conn.execute(
                    "UPDATE episodes SET attempts=attempts+1, seed=?, started_at=?, pid=?, host=?, device=?, dtype=? "
                    "WHERE run_key=? AND task_id=? AND trial=? AND status='started'",
                    (seed, now_utc(), pid, host, device, dtype, run.key, task_id, trial),
                )
        return True

    def mark_finished(
        self,
        run_key: str,
        *,
        task_id: int,
        trial: int,
        success: bool,
        steps: int,
        latencies_ms: list[float],
        kept_stage1: list[float],
        kept_stage2: list[float],
        timings_ms: dict[str, float] | None = None,
        wall_s: float | None = None,
        video_path: str | None = None,
        error: BaseException | None = None,
        layer_lengths: Sequence[Sequence[Sequence[int]]] | None = None,
        visual_in: Sequence[float] | None = None,
    ) -> bool:
        """Store an episode's outcome; False if another process already finished it.

        ``error``: the exception the episode raised; it is stored (type and message) and the
        episode counts as a failure whatever ``success`` says. An error that stands for
        another process's exception names the original type in its ``error_type`` attribute.
        ``layer_lengths``: each query's (tokens entering each backbone layer, keys attended,
        tokens each MLP ran on), stored as their per-layer means, with the mean of ``visual_in``
        (each query's visual tokens before any method) (what ``team-vla report`` prices FLOPs from).
        """
        lat = latency_stats(latencies_ms)
        error_type = None if error is None else str(getattr(error, "error_type", None) or type(error).__name__)
        error_message = None if error is None else (str(error) or repr(error))[:2000]
        if error is not None:
            success = False
        with self._tx():
            cur = self.conn.execute(
                "UPDATE episodes SET status='finished', success=?, steps=?, num_queries=?, latency_mean_ms=?, "
                "latency_p50_ms=?, latency_p90_ms=?, latencies_ms=?, kept_stage1_mean=?, kept_stage2_mean=?, "
                "timings_ms=?, wall_s=?, video_path=?, finished_at=?, error_type=?, error_message=?, layer_lengths_json=? "
                "WHERE run_key=? AND task_id=? AND trial=? AND status='started'",
                (
                    int(bool(success)),
                    int(steps),
                    lat["count"],
                    lat["mean"],
                    lat["p50"],
                    lat["p90"],
                    json.dumps([round(float(x), 3) for x in latencies_ms]),
                    float(np.mean(kept_stage1)) if kept_stage1 else None,
                    float(np.mean(kept_stage2)) if kept_stage2 else None,
                    json.dumps(timings_ms or {}, sort_keys=True),
                    wall_s,
                    video_path,
                    now_utc(),
                    error_type,
                    error_message,
                    mean_layer_lengths_json(layer_lengths, visual_in),
                    run_key,
                    task_id,
                    trial,
                ),
            )
            return cur.rowcount == 1

    # ------------------------------------------------------------------ reading
    def runs(self) -> list[sqlite3.Row]:
        return self.conn.execute("SELECT * FROM runs ORDER BY created_at, run_key").fetchall()

    def episodes(self, run_key: str | None = None, status: str | None = None) -> list[sqlite3.Row]:
        sql = "SELECT * FROM episodes"
        clauses, args = [], []
        if run_key is not None:
            clauses.append("run_key=?")
            args.append(run_key)
        if status is not None:
            clauses.append("status=?")
            args.append(status)
        if clauses:
            sql += " WHERE " + " AND ".join(clauses)
        return self.conn.execute(sql + " ORDER BY run_key, task_id, trial", args).fetchall()


class MergedResults:
    """Several results files read as one (``team-vla report --db A --db B``), read-only.

    Shard runs of one run key written to separate files (a file per machine or cluster:
    SQLite must not be shared over a network file system) are summed here. An episode key
    (run, task, trial) finished in two files is an error, never a double count; a
    ``started`` row is dropped where another file has that episode finished (the attempt
    that was cut short was rerun elsewhere). Runs present in several files are one run
    (the key is their identity); the earliest registration's labels are kept.
    """

    def __init__(self, paths: Iterable[str | Path], timeout_s: float = 60.0) -> None:
        self.paths = [Path(p).expanduser() for p in paths]
        if not self.paths:
            raise ValueError("give at least one results database (--db)")
        seen: dict[Path, Path] = {}
        for p in self.paths:
            real = p.resolve()
            if real in seen:
                raise ValueError(f"--db {p} is given twice (as {seen[real]} too)")
            seen[real] = p
        self.path = ", ".join(str(p) for p in self.paths)
        self.stores: list[ResultStore] = []
        try:
            for p in self.paths:
                self.stores.append(ResultStore(p, timeout_s=timeout_s, readonly=True))
            self._runs, self._episodes = self._merge()
        except BaseException:
            self.close()
            raise

    def _merge(self) -> tuple[list[sqlite3.Row], list[sqlite3.Row]]:
        runs: dict[str, sqlite3.Row] = {}
        for store in self.stores:
            for r in store.runs():
                key = r["run_key"]
                if key not in runs or (r["created_at"], key) < (runs[key]["created_at"], key):
                    runs[key] = r
        finished: dict[tuple[str, int, int], tuple[sqlite3.Row, Path]] = {}
        started: dict[tuple[str, int, int], sqlite3.Row] = {}
        for store in self.stores:
            for r in store.episodes():
                key = (r["run_key"], int(r["task_id"]), int(r["trial"]))
                if r["status"] != "finished":
                    started.setdefault(key, r)
                    continue
                if key in finished:
                    raise StoreError(
                        f"run {key[0]} task {key[1]} trial {key[2]} is finished in both {finished[key][1]} and "
                        f"{store.path}: these files overlap (the same shard run twice?); merge disjoint shards only"
                    )
                finished[key] = (r, store.path)
        rows = [r for r, _ in finished.values()] + [r for k, r in started.items() if k not in finished]
        rows.sort(key=lambda r: (r["run_key"], int(r["task_id"]), int(r["trial"])))
        ordered_runs = sorted(runs.values(), key=lambda r: (r["created_at"], r["run_key"]))
        return ordered_runs, rows

    def runs(self) -> list[sqlite3.Row]:
        return list(self._runs)

    def episodes(self, run_key: str | None = None, status: str | None = None) -> list[sqlite3.Row]:
        return [
            r
            for r in self._episodes
            if (run_key is None or r["run_key"] == run_key) and (status is None or r["status"] == status)
        ]

    def close(self) -> None:
        for store in self.stores:
            store.close()

    def __enter__(self) -> "MergedResults":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Transaction:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (rollback on error): one writer at a time."""

    def __init__(self, conn: sqlite3.Connection) -> None:
        self.conn = conn

    def __enter__(self) -> sqlite3.Connection:
        self.conn.execute("BEGIN IMMEDIATE")
        return self.conn

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is None:
            self.conn.execute("COMMIT")
        else:
            self.conn.execute("ROLLBACK")
