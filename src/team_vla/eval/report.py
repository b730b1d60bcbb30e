"""``team-vla report``: success rates, latency and kept tokens per task and per suite.

Only ``finished`` episodes count; an episode that raised is a finished failure, counted in
the ``errors`` column with its error listed. Latency percentiles of a task or a suite are
computed over all its queries (not averaged from per-episode percentiles); kept tokens are
the mean over queries too. Each run shows the simulator versions it ran on.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

from team_vla.eval.store import LAYER_SERIES, MergedResults, ResultStore, latency_stats


@dataclass
class Aggregate:
    """Counts and per-query statistics of a set of episodes."""

    episodes: int = 0
    successes: int = 0
    errors: int = 0  # episodes that raised (counted as failures)
    steps_mean: float | None = None
    latency_ms: dict[str, float | int | None] = field(default_factory=dict)
    kept_stage1: float | None = None
    kept_stage2: float | None = None

    @property
    def success_rate(self) -> float | None:
        return self.successes / self.episodes if self.episodes else None


def _column(row: Any, name: str) -> Any:
    """``row[name]``, or None for a column that an older results file does not have."""
    return row[name] if name in row.keys() else None


def aggregate(rows: list[Any]) -> Aggregate:
    """Counts and per-query statistics of finished episode rows (kept tokens weighted by queries)."""
    lat: list[float] = []
    s1_sum = s2_sum = 0.0
    s1_n = s2_n = 0
    steps: list[int] = []
    for r in rows:
        q = json.loads(r["latencies_ms"] or "[]")
        lat.extend(q)
        steps.append(int(r["steps"]))
        n = int(r["num_queries"] or 0)
        if r["kept_stage1_mean"] is not None and n:
            s1_sum += float(r["kept_stage1_mean"]) * n
            s1_n += n
        if r["kept_stage2_mean"] is not None and n:
            s2_sum += float(r["kept_stage2_mean"]) * n
            s2_n += n
    return Aggregate(
        episodes=len(rows),
        successes=sum(int(r["success"]) for r in rows),
        errors=sum(_column(r, "error_type") is not None for r in rows),
        steps_mean=sum(steps) / len(steps) if steps else None,
        latency_ms=latency_stats(lat),
        kept_stage1=s1_sum / s1_n if s1_n else None,
        kept_stage2=s2_sum / s2_n if s2_n else None,
    )


def open_results(paths: Sequence[str | Path]) -> ResultStore | MergedResults:
    """One results file read-only, or several read as one (shard runs of the same run key
    written to separate files; an episode finished in two files is a :class:`StoreError`)."""
    if len(paths) == 1:
        return ResultStore(paths[0], readonly=True)
    return MergedResults(paths)


def summarize(store: ResultStore | MergedResults) -> dict[str, Any]:
    """A JSON-ready summary: one entry per run, with per-task and whole-suite aggregates."""
    out: list[dict[str, Any]] = []
    for run in store.runs():
        finished = store.episodes(run["run_key"], status="finished")
        unfinished = store.episodes(run["run_key"], status="started")
        tasks: dict[int, list[Any]] = {}
        for r in finished:
            tasks.setdefault(int(r["task_id"]), []).append(r)
        error_list = [
            {"task_id": int(r["task_id"]), "trial": int(r["trial"]), "type": r["error_type"], "message": r["error_message"]}
            for r in finished
            if _column(r, "error_type") is not None
        ]
        task_entries = []
        for task_id in sorted(tasks):
            agg = aggregate(tasks[task_id])
            task_entries.append(
                {"task_id": task_id, "task_name": tasks[task_id][0]["task_name"], **_agg_dict(agg)}
            )
        out.append(
            {
                "run_key": run["run_key"],
                "suite": run["suite"],
                "method": run["method"],
                "preset": run["preset"],
                "config": json.loads(run["config_json"]),
                "model_id": run["model_id"],
                "max_steps": run["max_steps"],
                "seed": run["seed"],
                "team_vla_version": run["team_vla_version"],
                "simulator": json.loads(_column(run, "simulator_json") or "{}"),
                "unfinished_episodes": len(unfinished),
                "errors": error_list,
                "suite_total": _agg_dict(aggregate(finished)),
                "tasks": task_entries,
            }
        )
        out[-1]["layer_lengths"] = mean_layer_lengths(finished)
        out[-1]["flops_percent_7b"] = _flops_7b(out[-1], finished)
    paths = getattr(store, "paths", [store.path])  # several when merged
    return {"database": str(store.path), "databases": [str(p) for p in paths], "runs": out}


def _flops_7b(run: dict[str, Any], finished: list[Any]) -> float | None:
    """FLOPs % of the full model that the run's kept tokens would cost at the real 7B shape."""
    from team_vla.flops.projection import run_flops_percent

    total = run["suite_total"]
    return run_flops_percent(run["method"], run["config"], run["model_id"], total["kept_stage1"],
                             total["kept_stage2"], [r["instruction"] for r in finished], run["layer_lengths"])


def mean_layer_lengths(rows: list[Any]) -> dict[str, Any] | None:
    """Per-layer (tokens, keys, MLP tokens) means over every query of the run, or None unless
    every episode stored them (episodes written before schema 3, or through a policy that
    traces none, have none: a mean over some of the queries would not match the kept counts)."""
    sums: dict[str, list[float]] | None = None
    queries = 0
    visual_sum: float | None = 0.0  # None once an episode did not report it
    for r in rows:
        raw = _column(r, "layer_lengths_json")
        if not raw:
            if int(r["num_queries"] or 0) == 0:
                continue  # an episode that never queried (it raised first) measured nothing
            return None
        entry = json.loads(raw)
        n = int(entry["queries"])
        if sums is None:
            sums = {name: [0.0] * len(entry["seq"]) for name in LAYER_SERIES}
        if any(len(entry.get(name) or ()) != len(sums[name]) for name in LAYER_SERIES):
            return None  # episodes of different depths under one run key: nothing to average
        for name in LAYER_SERIES:
            sums[name] = [a + n * float(b) for a, b in zip(sums[name], entry[name])]
        visual = entry.get("visual_in")
        visual_sum = None if visual is None or visual_sum is None else visual_sum + n * float(visual)
        queries += n
    if sums is None or queries == 0:
        return None
    return {"queries": queries, **{name: [x / queries for x in sums[name]] for name in LAYER_SERIES},
            "visual_in": None if visual_sum is None else visual_sum / queries}


def _agg_dict(agg: Aggregate) -> dict[str, Any]:
    d = asdict(agg)
    d["success_rate"] = agg.success_rate
    return d


# ---------------------------------------------------------------------- text table
def _fmt(x: float | int | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _method_label(run: dict[str, Any]) -> str:
    """The method, with the preset it ran (a method with presets: TEAM)."""
    return f"{run['method']} ({run['preset']})" if run.get("preset") else run["method"]


_COMPARISON_HEADER = (
    "suite", "method", "model", "max_steps", "episodes", "errors", "SR %", "lat mean ms", "p50", "p90", "tok s1",
    "tok s2", "FLOPs %",
)
_HEADER = ("task", "name", "episodes", "success", "errors", "SR %", "lat mean", "p50", "p90 ms", "tok s1", "tok s2")


def _metric_cells(agg: dict[str, Any]) -> tuple[str, ...]:
    """Success rate, latency mean/p50/p90 and kept tokens, as table cells."""
    lat = agg["latency_ms"]
    sr = agg["success_rate"]
    return (
        _fmt(None if sr is None else 100 * sr, ".1f"),
        _fmt(lat.get("mean"), ".1f"),
        _fmt(lat.get("p50"), ".1f"),
        _fmt(lat.get("p90"), ".1f"),
        _fmt(agg["kept_stage1"], ".1f"),
        _fmt(agg["kept_stage2"], ".1f"),
    )


def _row(label: str, name: str, agg: dict[str, Any]) -> tuple[str, ...]:
    return (label, name, str(agg["episodes"]), str(agg["successes"]), str(agg["errors"]), *_metric_cells(agg))


def _table(rows: list[tuple[str, ...]], right: set[int]) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for n, r in enumerate(rows):
        cells = [c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))]
        lines.append("  ".join(cells).rstrip())
        if n == 0:
            lines.append("  ".join("-" * w for w in widths))
    return lines


def _flops_text(run: dict[str, Any]) -> str:
    from team_vla.flops.projection import pi0_family_of, uses_measured_lengths

    value = run.get("flops_percent_7b")
    family = pi0_family_of(run["model_id"])
    if family is not None:
        shape = "pi0.5 (pi05_libero)" if family == "pi05" else "pi0 (pi0_libero)"
        if value is None:
            return f"- (no per-layer lengths at the {shape} depth of 18 layers were stored)"
        return (f"{value:.1f} % of the full {shape}, 3.5 B: SigLIP per valid view, the prefix and the expert's "
                "10 steps over the kept keys, from each layer's measured token counts")
    if value is not None:
        measured = uses_measured_lengths(run["model_id"], run.get("layer_lengths"))
        source = "from each layer's measured token counts" if measured else "from the kept counts"
        return f"{value:.1f} % of the full model (vision towers included; {source})"
    return "- (not an OpenVLA-OFT run, no kept tokens, or a method whose schedule two counts do not fix)"


def _runs(values: Sequence[int]) -> str:
    """[261, 241, 241] -> '261x1 241x2'."""
    out: list[list[int]] = []
    for v in values:
        if out and out[-1][0] == v:
            out[-1][1] += 1
        else:
            out.append([v, 1])
    return " ".join(f"{v}x{n}" for v, n in out)


def _towers_text(model_id: str) -> str | None:
    """The run's tower method (docs/towers.md) at the real shape: tokens per block, FLOPs."""
    from team_vla.flops.projection import tower_summary

    summary = tower_summary(model_id)
    if summary is None:
        return None
    per_tower = "; ".join(f"{name} attention {_runs(v['attn'])}, MLP {_runs(v['mlp'])}"
                          for name, v in summary["lengths"].items())
    return (f"towers: {summary['method']} {json.dumps(summary['options'])}: tokens per block of one image at the real "
            f"shape: {per_tower}; the towers cost {summary['vision_flops_merged'] / 1e9:.0f} of their stock "
            f"{summary['vision_flops_stock'] / 1e9:.0f} GFLOPs a query (2 views; the FLOPs % above prices the "
            "stock towers)")


def format_report(summary: dict[str, Any], name_width: int = 48) -> str:
    """Human-readable tables: one per run, then a one-line-per-run comparison."""
    from team_vla.flops.projection import pi0_family_of

    if not summary["runs"]:
        return f"no runs in {summary['database']}"
    lines: list[str] = []
    right = set(range(2, len(_HEADER)))
    for run in summary["runs"]:
        lines.append(
            f"run {run['run_key']}  {run['suite']}  method={_method_label(run)}  model={run['model_id']}  "
            f"max_steps={run['max_steps']}  seed={run['seed']}"
        )
        sim = run["simulator"]
        lines.append(
            "simulator: " + (", ".join(f"{k} {v}" for k, v in sorted(sim.items())) if sim else "(not recorded)")
        )
        rows = [_HEADER]
        for t in run["tasks"]:
            name = t["task_name"]
            if len(name) > name_width:
                name = name[: name_width - 3] + "..."
            rows.append(_row(str(t["task_id"]), name, t))
        rows.append(_row("all", run["suite"], run["suite_total"]))
        lines.extend(_table(rows, right))
        shape = "pi0" if pi0_family_of(run["model_id"]) else "7B"
        lines.append(f"FLOPs at the real {shape} shape for these kept tokens: {_flops_text(run)}")
        towers = _towers_text(run["model_id"])
        if towers:
            lines.append(towers)
        if run["unfinished_episodes"]:
            lines.append(f"({run['unfinished_episodes']} episode(s) started but not finished: rerun to complete)")
        for err in run["errors"]:
            lines.append(
                f"error: task {err['task_id']} trial {err['trial']}: {err['type']}: {err['message']} (counted as a failure)"
            )
        lines.append("")
    if len(summary["runs"]) > 1:
        lines.append("comparison")
        rows = [_COMPARISON_HEADER]
        for run in summary["runs"]:
            agg = run["suite_total"]
            rows.append(
                (run["suite"], _method_label(run), run["model_id"], str(run["max_steps"]), str(agg["episodes"]),
                 str(agg["errors"]))
                + _metric_cells(agg)
                + (_fmt(run.get("flops_percent_7b"), ".1f"),)
            )
        lines.extend(_table(rows, set(range(3, len(_COMPARISON_HEADER)))))
    return "\n".join(lines).rstrip() + "\n"
