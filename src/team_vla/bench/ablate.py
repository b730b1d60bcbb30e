"""``team-vla ablate``: the paper's Tables 2, 3 and 4 as runnable studies.

A study is a list of rows, each a configuration the paper reports (``components``: Table
2, context sampling / most-similar token / expansion / merge budget; ``layer``: Table 3,
merge before layer 1/4/8/16, merging vs pruning; ``tau``: Table 4; ``budget``: the final
token count M on the suite's preset, the paper's "final token comparison"). Every row is
evaluated through ``team-vla eval``'s own code (policy, runner, results store): one run
key per row in the same SQLite file, so rerunning resumes and no row is computed twice.

Per row it reports the visual tokens kept after stage 1 and after the merge (means over
the run's own queries, from the store), the FLOPs % of the full model those counts cost at
the real 7B shape (:mod:`team_vla.flops.projection`), the success rate with its episode
count (from the store; a random-weight model's success says nothing about the method and
the table says so), and with ``--latency`` the speed-up measured at the 7B shape on this
machine (interleaved rounds against the full model in the same run; the labelled fallback
on a CPU without native bfloat16). The paper's own numbers are printed beside each row.

A random model runs at tiny width and the 7B's depth (32 layers, ``--layers`` to change),
so every paper layer index (merge before layer 1, 4, 8, 16) is the layer that runs.
"""

from __future__ import annotations

import dataclasses
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from team_vla.config import TeamConfig

STUDIES = ("components", "layer", "tau", "budget")
#: a random model's depth in an ablation: the 7B's, so the paper's layer indices are real
RANDOM_ABLATION_LAYERS = 32
_SUITE_COLUMN = {"libero_spatial": "spatial", "libero_object": "object", "libero_goal": "goal", "libero_10": "long"}


@dataclass(frozen=True)
class PaperValue:
    """The paper's figures for a row (A100 latency); None where it prints none."""

    success: float | None = None
    latency_ms: float | None = None
    kept: float | None = None  # visual tokens left (512 - "Pruned", or the "Patches" column)

    def text(self) -> str:
        parts = [
            "-" if self.success is None else f"{self.success:.1f} %",
            "-" if self.latency_ms is None else f"{self.latency_ms:g} ms",
            "-" if self.kept is None else f"{self.kept:g} tok",
        ]
        return " / ".join(parts)


@dataclass(frozen=True)
class Row:
    """One configuration of a study: ``config`` None is the full model (method none)."""

    key: str  # short id, also the plot label
    label: str  # the paper's row name
    config: TeamConfig | None
    paper: PaperValue = field(default_factory=PaperValue)
    preset: str | None = None  # the preset the config came from (a label)
    #: the row as the preset ``base`` plus these options: what another family's preset hook
    #: transfers to its layout (None: a configuration of OpenVLA-OFT's own layout only)
    overrides: dict[str, Any] | None = None
    base: str | None = None

    def config_for(self, family: Any, model: Any) -> TeamConfig | None:
        """The row's TEAM options on ``family``'s model (its preset hook; OpenVLA-OFT: ``config``)."""
        if self.config is None or self.base is None:
            return self.config
        return family.team_preset(model, self.base, dict(self.overrides or {}))

    @property
    def method(self) -> str:
        return "none" if self.config is None else "team"


def _full(paper: PaperValue | None = None) -> Row:
    return Row("full", "OpenVLA-OFT (no compression)", None, paper or PaperValue())


def check_study(study: str, family: Any) -> None:
    """A ValueError when ``study`` does not apply to ``family`` (its entry's ``studies``), saying why."""
    if family.studies is not None and study not in family.studies:
        raise ValueError(f"--study {study} does not apply to {family.title}: its rows are configurations of "
                         f"OpenVLA-OFT's own layout (two views, 32 layers) with no preset to transfer; "
                         f"{family.title} runs {', '.join(family.studies)}")


def select_rows(rows: list[Row], only: Sequence[str] | None) -> list[Row]:
    """The rows whose keys ``only`` names, in the study's order (None: all); a ValueError names the keys."""
    if only is None:
        return rows
    keys = [r.key for r in rows]
    unknown = [k for k in only if k not in keys]
    if unknown or not only:
        raise ValueError(f"--rows: {'unknown row ' + repr(unknown[0]) if unknown else 'no row'}; the study's rows are "
                         f"{', '.join(keys)}")
    return [r for r in rows if r.key in only]


def study_rows(study: str, suite: str) -> list[Row]:
    """The rows of ``study`` for ``suite`` (components and layer use the paper's LIBERO-10 values)."""
    if study not in STUDIES:
        raise ValueError(f"study must be one of {', '.join(STUDIES)}, got {study!r}")
    if study == "components":  # Table 2 (LIBERO-10): tau 1, merge before layer 16
        ctx = dict(use_anchors=False, merge_budget=None)
        base = dict(context_ratio=0.25, kernel_size=3, tau=1, merge_layer=16)
        rows = [_full(PaperValue(94.5, 109, 512))]
        for u, (sr, ms, pruned) in {0.1: (80.1, 67.4, 461), 0.25: (88.6, 71.3, 384), 0.3: (91.7, 71.9, 358),
                                    0.4: (92.1, 76.9, 307)}.items():
            rows.append(Row(f"u={u}", f"+ context sampling (u = {u})", TeamConfig(context_ratio=u, **ctx),
                            PaperValue(sr, ms, 512 - pruned)))
        rows.append(Row("most-similar", "+ most similar token (u = 0.25, no expansion)",
                        TeamConfig(**base, use_expansion=False, merge_budget=None), PaperValue(89.5, 71.9, 512 - 358)))
        for k, (sr, ms, pruned) in {3: (93.8, 76.8, 302), 5: (94.1, 82.5, 249)}.items():
            rows.append(Row(f"K={k}", f"+ token expanding (K = {k})",
                            TeamConfig(**{**base, "kernel_size": k}, merge_budget=None), PaperValue(sr, ms, 512 - pruned)))
        for m, (sr, ms, pruned) in {50: (88.3, 71.6, 462), 80: (93.8, 72.8, 432), 110: (92.8, 73.7, 402),
                                    130: (93.8, 74.1, 372)}.items():
            rows.append(Row(f"top-{m}", f"+ action-guided merging (top-{m})", TeamConfig(**base, merge_budget=m),
                            PaperValue(sr, ms, 512 - pruned)))
        return rows
    if study == "layer":  # Table 3: final top-80, merge or prune before layer 1/4/8/16
        paper = {1: ((72.6, 68.7), (74.2, 68.7)), 4: ((88.0, 70.2), (90.2, 70.2)), 8: ((90.4, 71.5), (92.2, 71.5)),
                 16: ((93.8, 72.8), (92.1, 72.8))}
        rows = [_full()]
        for mode_index, mode in enumerate(("merge", "prune")):
            for layer, values in paper.items():
                sr, ms = values[mode_index]
                extra = dict(merge_layer=layer, merge_mode=mode)
                cfg = TeamConfig.preset("libero_10", **extra)
                rows.append(Row(f"{mode}@{layer}", f"token {'merging' if mode == 'merge' else 'pruning'}, layer {layer}",
                                cfg, PaperValue(sr, ms, 80), overrides=extra, base="libero_10"))
        return rows
    if suite not in TeamConfig.preset_names():
        raise ValueError(f"--study {study} uses the suite's preset: suite must be one of "
                         f"{', '.join(TeamConfig.preset_names())}, got {suite!r}")
    if study == "tau":  # Table 4: the suite's preset at tau 0 / 1 / 2
        table = {
            "libero_spatial": ((98.4, 85.1, 336), (99.2, 69.6, 151), (96.6, 68.8, 92)),
            "libero_object": ((97.0, 88.5, 375), (96.6, 78.2, 245), (96.4, 77.2, 202)),
            "libero_goal": ((97.6, 85.4, 323), (96.8, 76.0, 187), (95.2, 70.0, 150)),
            "libero_10": ((95.6, 84.9, 335), (93.8, 77.2, 201), (90.0, 71.1, 160)),
        }[suite]
        rows = [_full()]
        for tau, (sr, ms, patches) in enumerate(table):
            rows.append(Row(f"tau={tau}", f"tau = {tau} ({_SUITE_COLUMN[suite]}, u = "
                            f"{TeamConfig.preset(suite).context_ratio:g})", TeamConfig.preset(suite, tau=tau),
                            PaperValue(sr, ms, patches), preset=suite, overrides={"tau": tau}, base=suite))
        return rows
    # budget: the suite's preset with the final token count M swept (Table 2's last rows for LIBERO-10)
    paper_m = {50: (88.3, 71.6, 50), 80: (93.8, 72.8, 80), 110: (92.8, 73.7, 110), 130: (93.8, 74.1, 140)}
    rows = [_full(), Row("no-merge", "stage 1 only (no merge)", TeamConfig.preset(suite, merge_budget=None),
                         preset=suite, overrides={"merge_budget": None}, base=suite)]
    for m in paper_m:
        paper = PaperValue(*paper_m[m]) if suite == "libero_10" else PaperValue()
        rows.append(Row(f"M={m}", f"merge to top-{m}", TeamConfig.preset(suite, merge_budget=m), paper, preset=suite,
                        overrides={"merge_budget": m}, base=suite))
    return rows


# ---------------------------------------------------------------------- running the rows
@dataclass
class RowResult:
    row: Row
    run_key: str
    ran: int = 0
    skipped: int = 0
    episodes: int = 0
    successes: int = 0
    errors: int = 0
    kept_stage1: float | None = None
    kept_stage2: float | None = None
    flops_percent_7b: float | None = None
    latency: dict[str, Any] | None = None  # with --latency: the 7B measurement

    @property
    def success_text(self) -> str:
        if not self.episodes:
            return "no episodes"
        return f"{self.successes}/{self.episodes} ({100 * self.successes / self.episodes:.0f} %)"


def _row_policy(base: Any, row: Row, depth: int, family: Any) -> Any:
    """The base policy's model with ``row``'s method attached (the family's transfer of the
    row's preset), identified as that row, in the family's policy."""
    import team_vla
    from team_vla.eval.policy import fit_to_depth

    config = row.config_for(family, base.model)
    if config is None:
        team_vla.compress(base.model, None)
        info = dataclasses.replace(base.info, method="none", preset=None, config={})
    else:
        cfg = fit_to_depth(config, depth)
        team_vla.compress(base.model, cfg)
        info = dataclasses.replace(base.info, method="team", preset=row.preset, config=dataclasses.asdict(cfg))
    policy = family.make_policy(base.model, getattr(base, "unnorm_key", None), info)
    policy.warmup = None
    return policy


@dataclass
class Ablation:
    study: str
    suite: str
    model_id: str
    depth: int
    max_steps: int
    trials: int
    tasks: tuple[int, ...]
    results: list[RowResult]
    latency_model: str | None = None
    latency_note: str | None = None
    files: dict[str, str] = field(default_factory=dict)


def run_ablation(
    study: str,
    plan: Any,
    store: Any,
    spec: Any,
    *,
    version: str = "",
    progress: bool = False,
    log: Callable[[str], None] | None = None,
    env_factory: Callable[[Any], Any] | None = None,
    tasks: Sequence[Any] | None = None,
    simulator: dict[str, str] | None = None,
    only: Sequence[str] | None = None,
) -> Ablation:
    """Evaluate every row of ``study`` (an :class:`~team_vla.eval.runner.EvalPlan` each) into
    ``store`` on ``spec``'s model (a :class:`~team_vla.families.PolicySpec`; its method is
    the rows'). A random model of a family that takes ``layers`` gets the 7B's 32 unless the
    spec names a depth. ``only``: the keys of the rows to run (None: every row)."""
    from team_vla.compress.api import backbone_depth
    from team_vla.eval.libero_env import make_env, simulator_versions
    from team_vla.eval.report import mean_layer_lengths, aggregate
    from team_vla.eval.runner import run_eval, run_spec_for
    from team_vla.families import build_policy
    from team_vla.flops.projection import flops_percent_7b, run_flops_percent

    family = spec.entry
    check_study(study, family)
    rows = select_rows(study_rows(study, plan.suite), only)
    if spec.random_model is not None and spec.layers is None and "layers" in family.takes:
        spec = spec.replace(layers=RANDOM_ABLATION_LAYERS)
    base = build_policy(spec.replace(suite=plan.suite, method="none", preset=None, options={}))
    depth = backbone_depth(base.model)
    sim = simulator_versions() if simulator is None else simulator
    policies = [_row_policy(base, row, depth, family) for row in rows]
    keys = [run_spec_for(plan, p.info, sim).key for p in policies]
    clash = [(a.key, b.key) for i, a in enumerate(rows) for j, b in enumerate(rows) if i < j and keys[i] == keys[j]]
    if clash:
        raise ValueError(f"rows {clash[0][0]!r} and {clash[0][1]!r} are the same configuration on a {depth}-layer "
                         "backbone (one run key per row needs distinct configurations): use a deeper model (--layers)")
    results: list[RowResult] = []
    for row, policy in zip(rows, policies, strict=True):
        if log is not None:
            log(f"== row {row.key}: {row.label}")
        _row_policy(base, row, depth, family)  # attach this row's method to the shared model
        outcome = run_eval(plan, policy, store, version=version, progress=progress, env_factory=env_factory or make_env,
                           tasks=tasks, log=log, simulator=sim)
        result = RowResult(row, outcome.run_key, ran=outcome.ran, skipped=outcome.skipped)
        finished = [r for r in store.episodes(outcome.run_key, status="finished")
                    if r["task_id"] in plan.tasks and r["trial"] < plan.trials]
        agg = aggregate(finished)
        result.episodes, result.successes, result.errors = agg.episodes, agg.successes, agg.errors
        result.kept_stage1, result.kept_stage2 = agg.kept_stage1, agg.kept_stage2
        instructions = [r["instruction"] for r in finished]
        if family.name == "oft":  # the 7B schedule rebuilt from the two kept counts, as before
            result.flops_percent_7b = flops_percent_7b(policy.info.method, policy.info.config, result.kept_stage1,
                                                       result.kept_stage2, depth, instructions)
        else:  # another family's own full shape, from the run's measured per-layer lengths
            result.flops_percent_7b = run_flops_percent(policy.info.method, policy.info.config, policy.info.model_id,
                                                        result.kept_stage1, result.kept_stage2, instructions,
                                                        mean_layer_lengths(finished))
        results.append(result)
    return Ablation(study, plan.suite, base.info.model_id, depth, plan.step_cap, plan.trials, plan.tasks, results)


def measure_latency(ablation: Ablation, *, config: str = "full", device: str = "cpu", dtype: str | None = None,
                    repeats: int = 3, warmup: int = 1, native_bf16: bool | None = None,
                    truncate_layers: int | None = None, log: Callable[[str], None] | None = None) -> None:
    """Time every row at the 7B shape (or the labelled fallback), interleaved with the full
    model in the same run; fills each row's ``latency``."""
    import torch

    from team_vla.bench import harness
    from team_vla.bench.hardware import plan_model

    mplan = plan_model(config, device, dtype, native_bf16=native_bf16, truncate_layers=truncate_layers)
    model = harness.build_model(mplan)
    depth = model.config.text.num_hidden_layers
    specs: dict[str, Any] = {"full": None}
    for res in ablation.results:
        if res.row.config is not None:
            specs[res.row.key] = res.row.config
    specs = harness.fit_specs(specs, depth)
    frames, proprio = harness.make_inputs(0)
    timer = harness.make_timer(torch.device(device))
    samples = harness.interleaved(
        model, specs, repeats, warmup, frames, proprio, timer,
        on_round=(lambda i, n: log(f"latency round {i}/{n} done")) if log else None,
    )
    full = samples["full"]
    for res in ablation.results:
        s = samples["full" if res.row.config is None else res.row.key]
        st = s.stats
        after1 = sum(st.visual_after_stage1[0]) if st.visual_after_stage1 else st.visual_in[0]
        after2 = st.visual_after_stage2[0] if st.visual_after_stage2 else after1
        res.latency = {
            "predict_action_ms_median": statistics.median(s.total),
            "predict_action_ms_samples": s.total,
            "speedup_predict_action": harness.paired_ratio(full.total, s.total),
            "speedup_backbone": harness.paired_ratio(full.backbone, s.backbone),
            "kept_stage1": after1,
            "kept_stage2": after2,
        }
    ablation.latency_model = mplan.label
    ablation.latency_note = (f"{mplan.label}, random weights (speed only): {mplan.reason}; {repeats} timed rounds "
                             f"after {warmup} warm-up, interleaved, timer {timer.kind}; speed-up = median over rounds "
                             "of full / row")


# ---------------------------------------------------------------------- output
HEADER = ("row", "configuration", "kept stage 1", "kept after merge", "FLOPs % @7B", "success (episodes)")


def _fmt(x: float | None, spec: str = ".1f") -> str | None:
    return None if x is None else format(x, spec)


def table_rows(ablation: Ablation) -> tuple[list[str], list[list[Any]]]:
    header = list(HEADER)
    with_latency = any(r.latency for r in ablation.results)
    if with_latency:
        header += ["speed-up @7B", "7B kept s1 / s2"]
    header += ["paper SR / latency / kept"]
    out = []
    for r in ablation.results:
        cells: list[Any] = [r.row.key, r.row.label, _fmt(r.kept_stage1), _fmt(r.kept_stage2),
                            _fmt(r.flops_percent_7b), r.success_text]
        if with_latency:
            lat = r.latency or {}
            cells += [f"{lat['speedup_predict_action']:.2f}x" if lat else None,
                      f"{lat['kept_stage1']} / {lat['kept_stage2']}" if lat else None]
        cells.append(r.row.paper.text())
        out.append(cells)
    return header, out


def success_note(ablation: Ablation) -> str:
    n = ablation.trials * len(ablation.tasks)
    what = (f"random-weight model ({ablation.model_id}): its success rate says nothing about the method"
            if ablation.model_id.startswith("random:") else f"model {ablation.model_id}")
    return (f"success: {what}; {n} episode(s) per row (tasks {','.join(map(str, ablation.tasks))}, "
            f"{ablation.trials} trial(s) each), capped at {ablation.max_steps} policy steps")


def write_outputs(ablation: Ablation, out: Path, command: str) -> dict[str, str]:
    from team_vla.bench.output import markdown_table, out_dir, scatter_plot, write_csv, write_json

    out = out_dir(out)
    stem = f"ablate_{ablation.study}_{ablation.suite}"
    header, rows = table_rows(ablation)
    notes = [
        f"command: `{command}`",
        f"model: {ablation.model_id} ({ablation.depth} layers); {success_note(ablation)}.",
        "kept tokens: visual tokens after stage 1 / after the merge, means over the run's own queries (from the store).",
        "FLOPs % @7B: what those kept counts cost on the real 7B OpenVLA-OFT (vision towers and TEAM's own matmuls "
        "included), from the per-layer trace at the 7B shape.",
    ]
    if ablation.latency_note:
        notes.append("speed-up @7B: `predict_action`, " + ablation.latency_note + "; the 7B random model keeps its own "
                     "tokens (its random anchors), listed as '7B kept s1 / s2'.")
    notes.append("paper: the paper's own figures for the row (A100 latency; '-' where it prints none).")
    md = [f"# ablation `{ablation.study}` on {ablation.suite}", "", markdown_table(header, rows)]
    md += [f"- {n}" for n in notes]
    files = {"markdown": str(out / f"{stem}.md"), "csv": str(out / f"{stem}.csv"), "json": str(out / f"{stem}.json"),
             "plot": str(out / f"{stem}.png")}
    Path(files["markdown"]).write_text("\n".join(md) + "\n")
    write_csv(Path(files["csv"]), header, rows)
    payload = {
        "study": ablation.study, "suite": ablation.suite, "model_id": ablation.model_id, "depth": ablation.depth,
        "max_steps": ablation.max_steps, "trials": ablation.trials, "tasks": list(ablation.tasks), "command": command,
        "success_note": success_note(ablation), "latency_model": ablation.latency_model,
        "latency_note": ablation.latency_note,
        "rows": [
            {"key": r.row.key, "label": r.row.label, "method": r.row.method, "run_key": r.run_key,
             "config": None if r.row.config is None else r.row.config.to_dict(), "episodes": r.episodes,
             "successes": r.successes, "errors": r.errors, "ran": r.ran, "skipped": r.skipped,
             "kept_stage1": r.kept_stage1, "kept_stage2": r.kept_stage2, "flops_percent_7b": r.flops_percent_7b,
             "latency": r.latency, "paper": dataclasses.asdict(r.row.paper)}
            for r in ablation.results
        ],
    }
    write_json(Path(files["json"]), payload)
    plotted = [r for r in ablation.results if r.kept_stage2 is not None]
    use_latency = all(r.latency for r in plotted) and bool(plotted)
    ys = [r.latency["speedup_predict_action"] if use_latency else r.flops_percent_7b for r in plotted]
    pts = [(r, y) for r, y in zip(plotted, ys, strict=True) if y is not None]
    scatter_plot(
        Path(files["plot"]), [r.kept_stage2 for r, _ in pts], [y for _, y in pts],
        [f"{r.row.key} (SR {r.successes}/{r.episodes})" for r, _ in pts],
        f"ablation {ablation.study} on {ablation.suite}: {ablation.model_id}\n"
        f"{ablation.trials * len(ablation.tasks)} episode(s) per row, capped at {ablation.max_steps} steps"
        + (" (random weights: SR is no result)" if ablation.model_id.startswith("random:") else ""),
        "visual tokens after the merge (mean over the run's queries)",
        "speed-up of predict_action @7B (x)" if use_latency else "FLOPs % of the full model @7B",
    )
    return files
