"""``team-vla viz``: what TEAM (and any other method) keeps of one query's visual tokens.

Writes ``team.png`` (the paper's Figures 3 and 4: anchors, density F, expanded mask,
context, kept set after stage 1, sources after the merge, one row per view), one
``kept_<method>.png`` per ``--method`` (its kept set at each pruning point) and ``viz.json``
(every count, mask and kept set of the figures as token ids, and where each panel lies in
each PNG). Cheap checks run before LIBERO or a model is loaded.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_PRESET = "libero_spatial"
RANDOM_CAPTION = (
    "random weights (--random-model tiny): which patches become anchors and merge sources is arbitrary; "
    "the steps, the patch grid and the counts are the real ones"
)
RANDOM_METHOD_CAPTION = "random weights (--random-model tiny): which patches are kept is arbitrary"


def register(sub: Any) -> None:
    """Add the ``viz`` subcommand to the CLI's subparsers."""
    p = sub.add_parser(
        "viz",
        help="figures of the tokens TEAM (and other methods) keep for one frame pair",
        description="Render one query's frames with TEAM's stage-1 masks and merge sources as patch-grid overlays "
        "(PNG), and the kept set of other methods per pruning point.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--frame", metavar="PNG", help="the agent-view picture (upright, any size)")
    src.add_argument("--suite", help="a LIBERO suite: render --task's first initial state under the protocol")
    p.add_argument("--wrist", metavar="PNG", default=None, help="with --frame: the wrist-view picture")
    p.add_argument("--task", type=int, default=None, help="with --suite: the task id (0-based)")
    p.add_argument("--instruction", default=None, help="the task text (default with --suite: the task's own)")
    model = p.add_mutually_exclusive_group(required=True)
    from team_vla.cli.model_args import add_family_argument, random_model_help

    model.add_argument("--checkpoint", metavar="DIR", help="folder of a LIBERO checkpoint (--model: its family)")
    model.add_argument("--random-model", metavar="NAME", help=random_model_help())
    add_family_argument(p)
    p.add_argument("--tokenizer", metavar="FILE", default=None,
                   help="pi0: PaliGemma tokenizer.model if the folder has none")
    p.add_argument(
        "--method", nargs="+", action="extend", default=[], metavar="NAME",
        help="other methods to show per pruning point, e.g. --method fastv sparsevlm",
    )
    p.add_argument("--preset", default=None, help=f"TEAM preset (default: the suite's own, else {DEFAULT_PRESET})")
    p.add_argument(
        "--option", action="append", default=[], metavar="[METHOD.]KEY=VALUE",
        help="an option: TEAM's by default (--option tau=2), another method's with its name (--option fastv.keep=128)",
    )
    p.add_argument("--towers", default=None, metavar="SPEC",
                   help="a tower method (docs/towers.md), e.g. tome:r=10,-1: every figure is of the model with it, and "
                   "towers.png shows each tower's merged groups on the frames")
    p.add_argument("--seed", type=int, default=None, help="the run's base seed for the LIBERO episode (default 7)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--dtype", default=None, help="bfloat16 (checkpoint default), float32 (random default), float16")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the PNGs and viz.json")
    p.set_defaults(func=cmd_viz)


# ---------------------------------------------------------------------- checks
def _split_options(items: list[str], methods: list[str]) -> dict[str, dict[str, Any]]:
    from team_vla.cli.common import CliError, parse_options

    grouped: dict[str, list[str]] = {"team": []}
    for item in items:
        key = item.partition("=")[0]
        method, dot, _ = key.partition(".")
        if dot:
            if method not in methods and method != "team":
                raise CliError(f"--option {item!r}: method {method!r} is not drawn; add --method {method}")
            grouped.setdefault(method, []).append(item[len(method) + 1 :])
        else:
            grouped["team"].append(item)
    return {m: parse_options(v) for m, v in grouped.items()}


def validate(args: argparse.Namespace) -> dict[str, Any]:
    """Everything cheap, before LIBERO or a model loads; returns the per-method options."""
    from team_vla.cli.common import PRESETS, CliError, check_device
    from team_vla.compress.api import make_options, registry
    from team_vla.eval.protocol import SUITES

    if args.suite is not None:
        if args.suite not in SUITES:
            raise CliError(f"--suite {args.suite!r}: unknown suite; expected one of {', '.join(SUITES)}")
        n = SUITES[args.suite].num_tasks
        if args.task is None:
            raise CliError(f"--suite needs --task N (0..{n - 1})")
        if not 0 <= args.task < n:
            raise CliError(f"--task {args.task}: expected 0..{n - 1} for {args.suite}")
        if args.wrist is not None:
            raise CliError("--wrist goes with --frame; with --suite both views come from the simulator")
    else:
        if args.task is not None:
            raise CliError("--task goes with --suite")
        if args.instruction is None or not args.instruction.strip():
            raise CliError("--frame needs --instruction TEXT (the task the policy is given)")
        for option, path in (("--frame", args.frame), ("--wrist", args.wrist)):
            if path is not None and not Path(path).expanduser().is_file():
                raise CliError(f"{option} {path}: file not found")
    from team_vla.cli.model_args import family_of

    entry = family_of(args)
    if args.wrist is not None and len(entry.views) < 2:
        raise CliError(f"--wrist: the {entry.title} model reads the {', '.join(entry.views)} only")
    if args.checkpoint is not None and not Path(args.checkpoint).expanduser().is_dir():
        raise CliError(f"--checkpoint {args.checkpoint}: folder not found")
    if args.dtype is not None and args.dtype not in ("bfloat16", "float32", "float16"):
        raise CliError(f"--dtype {args.dtype!r}: expected bfloat16, float32 or float16")
    if args.seed is not None and not 0 <= args.seed < 2**31:
        raise CliError(f"--seed {args.seed}: expected 0..{2**31 - 1}")
    preset = args.preset or (args.suite if args.suite in PRESETS else DEFAULT_PRESET)
    if preset not in PRESETS:
        raise CliError(f"--preset {preset!r}: expected one of {', '.join(PRESETS)}")
    args.preset = preset
    known = registry()
    methods: list[str] = []
    for name in args.method:
        if name not in known or name == "none":
            raise CliError(f"--method {name!r}: expected one of {', '.join(m for m in known if m != 'none')}")
        if name not in methods:
            methods.append(name)
    args.method = methods
    options = _split_options(args.option, methods)
    for name, opts in options.items():
        try:
            make_options(name, **({"preset": preset} if name == "team" else {}), **opts)
        except ValueError as e:
            raise CliError(f"--option ({name}): {e}") from None
    if args.towers:
        from team_vla.cli.towers_arg import parse_towers

        try:
            args.towers_spec = parse_towers(args.towers)
        except ValueError as e:
            raise CliError(f"--towers: {e}") from None
        if args.towers_spec[0] != "tome":
            raise CliError(f"--towers {args.towers}: viz draws ToMe's groups at the tower output; "
                           f"{args.towers_spec[0]} unmerges inside every block (no groups reach the output)")
    check_device(args.device)
    out = Path(args.out).expanduser()
    if out.exists() and not out.is_dir():
        raise CliError(f"--out {out}: exists and is not a folder")
    return options


# ---------------------------------------------------------------------- the run
def _policy(args: argparse.Namespace) -> tuple[Any, str]:
    """The spec's model without a method (wrapped in its family's policy) and its label."""
    from team_vla.cli.model_args import policy_spec
    from team_vla.families import build_policy

    spec = policy_spec(args, args.suite or DEFAULT_PRESET, method="none").replace(preset=None)
    policy = build_policy(spec)
    if args.checkpoint is not None:
        return policy, f"checkpoint {Path(args.checkpoint).expanduser().resolve().name}"
    return policy, f"random {args.random_model} {spec.entry.title} (seed 0)"


def _scene(args: argparse.Namespace) -> Any:
    from team_vla.viz.scene import load_png, scene_from_libero, scene_from_pngs

    if args.suite is not None:
        scene = scene_from_libero(args.suite, args.task, seed=args.seed)
        if args.instruction is not None:
            scene = dataclasses.replace(scene, instruction=args.instruction)
        return scene
    frames = [load_png(args.frame, "--frame")]
    if args.wrist is not None:
        frames.append(load_png(args.wrist, "--wrist"))
    source = Path(args.frame).name + (f" + {Path(args.wrist).name}" if args.wrist else "")
    return scene_from_pngs(frames, args.instruction, source)


def _ids(mask: np.ndarray | None) -> list[list[int]] | None:
    """(V, p, p) bool -> per view, the row-major patch ids that are True."""
    if mask is None:
        return None
    return [np.flatnonzero(m).tolist() for m in mask]


def _value(v: Any) -> str:
    """An option value, short: floats as %g, tuples without spaces."""
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (tuple, list)):
        return "(" + ",".join(_value(x) for x in v) + ")"
    return str(v)


def _towers(model: Any, frames: list[np.ndarray], views: list[str], scene: Any, model_label: str,
            args: argparse.Namespace, out: Path) -> tuple[Any, dict[str, Any]]:
    """towers.png (each tower's merged groups, the query's last forward) and its viz.json part."""
    from team_vla.viz.figures import towers_figure

    method = model.tower_method
    n = len(frames)
    groups = {name: g[:n].cpu().numpy() for name, g in method.groups.items()}  # the views of sample 0
    prefixes = {name: int(t.num_prefix_tokens) for name, t in model.vision_backbone.towers().items()}
    header = [f"tower method {args.towers}: merged groups per tower (one colour per group of >= 2 patches) | "
              f"\"{scene.instruction}\"",
              "random weights (--random-model tiny): which patches merge is arbitrary" if args.random_model else model_label,
              "each group's patches carry one feature at the tower's output (docs/towers.md)"]
    rendered = towers_figure(frames, groups, prefixes, header, views, out / "towers.png")
    return rendered, {
        "spec": [args.towers_spec[0], args.towers_spec[1]],
        "lengths": method.stats.as_dict(),
        "groups": {name: [g[v, prefixes[name]:].tolist() for v in range(n)] for name, g in groups.items()},
    }


def policy_family(args: argparse.Namespace) -> Any:
    from team_vla.cli.model_args import family_of

    return family_of(args)


def cmd_viz(args: argparse.Namespace) -> int:
    from team_vla.compress.api import backbone_depth, make_compressor, make_options
    from team_vla.compress.wrappers.kept_trace import trace_kept
    from team_vla.compress.team_trace import trace_team
    from team_vla.eval.policy import fit_to_depth
    from team_vla.viz.figures import method_figure, team_figure
    from team_vla.viz.scene import displayed_frames, query

    options = validate(args)
    scene = _scene(args)  # LIBERO problems surface before the model loads
    policy, model_label = _policy(args)
    model, family = policy.model, policy_family(args)
    if getattr(args, "towers_spec", None) is not None:
        import team_vla

        team_vla.compress_towers(model, args.towers_spec)  # kept by every trace below (compress keeps the towers)
        model_label += f" + towers {args.towers}"
    unnorm_key = getattr(policy, "unnorm_key", None)  # the suite's (default libero_spatial): OpenVLA un-normalises
    forward = query(model, scene, unnorm_key, family.name)
    depth = backbone_depth(model)
    config = fit_to_depth(family.team_preset(model, args.preset, options["team"]), depth)
    trace = trace_team(model, config, forward)
    frames = displayed_frames(scene, model, family.name)
    views = list(family.views)
    out = Path(args.out).expanduser()
    out.mkdir(parents=True, exist_ok=True)
    caption = RANDOM_CAPTION if args.random_model else model_label

    total = trace.kept.size
    kept1 = int(trace.kept.sum())
    after = kept1 if trace.merge is None else len(trace.merge.sources)
    c = config
    header = [
        f"TEAM: {kept1} of {total} visual tokens after stage 1, {after} after the merge | \"{scene.instruction}\"",
        caption,
        f"{scene.source} | {model_label} | preset {args.preset}: u={c.context_ratio:g}, M={c.merge_budget}, "
        f"k={c.kernel_size}, tau={c.tau:g}, merge before layer {c.merge_layer} of {depth}",
    ]
    team_png = team_figure(frames, trace, header, views, out / "team.png")
    files = {"team": team_png}
    merge = trace.merge
    summary: dict[str, Any] = {
        "source": scene.source,
        "instruction": scene.instruction,
        "model": model_label,
        "random_weights": args.random_model is not None,
        "views": views,
        "grid": trace.grid,
        "team": {
            "preset": args.preset,
            "config": dataclasses.asdict(config),
            "anchors": _ids(trace.anchors),
            "density": None if trace.density is None else [d.reshape(-1).tolist() for d in trace.density],
            "expanded": _ids(trace.expanded),
            "context": _ids(trace.context),
            "kept_stage1": _ids(trace.kept),
            "counts": {
                "anchors": None if trace.anchors is None else trace.anchors.sum(axis=(1, 2)).tolist(),
                "expanded": None if trace.expanded is None else trace.expanded.sum(axis=(1, 2)).tolist(),
                "context": trace.context.sum(axis=(1, 2)).tolist(),
                "kept_stage1": trace.kept.sum(axis=(1, 2)).tolist(),
                "after_merge": after,
            },
            "merge": None
            if merge is None
            else {
                "layer": merge.layer,
                "mode": merge.mode,
                "sources": merge.sources.tolist(),
                "targets": merge.targets.tolist(),
                "target_to_source": merge.assignment.tolist(),
                "received": [round(float(x), 6) for x in merge.received],
            },
        },
        "methods": {},
    }
    for name in args.method:
        opts = make_options(name, **({"preset": args.preset} if name == "team" else {}), **options.get(name, {}))
        opts = fit_to_depth(opts, depth) if opts is not None else None
        visual_in, points = trace_kept(model, make_compressor(opts if opts is not None else name), forward)
        label = ", ".join(f"{k}={_value(v)}" for k, v in dataclasses.asdict(opts).items()) if opts is not None else ""
        final = points[-1].count if points else visual_in.count
        m_header = [
            f"{name}: {visual_in.count} visual tokens in, {final} after its last pruning point | \"{scene.instruction}\"",
            RANDOM_METHOD_CAPTION if args.random_model else model_label,
            f"{scene.source} | {model_label} | {label}",
        ]
        files[f"kept_{name}"] = method_figure(frames, visual_in, points, m_header, views, out / f"kept_{name}.png")
        summary["methods"][name] = {
            "options": dataclasses.asdict(opts) if opts is not None else {},
            "points": [
                {"layer": pt.layer, "kept": _ids(pt.kept), "unplaced": pt.unplaced.tolist(), "count": pt.count}
                for pt in points
            ],
        }
    if getattr(args, "towers_spec", None) is not None:
        files["towers"], summary["towers"] = _towers(model, frames, views, scene, model_label, args, out)
    summary["files"] = {
        k: {
            "path": r.path.name,
            "size": list(r.size),
            "panels": [{"view": v, "column": col, "box": list(b)} for (v, col), b in sorted(r.boxes.items())],
        }
        for k, r in files.items()
    }
    (out / "viz.json").write_text(json.dumps(summary, indent=1))
    for k, r in files.items():
        print(f"{r.path}  ({r.size[0]} x {r.size[1]})")
    print(out / "viz.json")
    return 0
