"""``team-vla bench``: the full model, each TEAM preset and each method, measured side by side.

The command line of :mod:`team_vla.bench.command` (the run, its tables and figure), of
``--model openvla`` (:mod:`team_vla.bench.openvla_bench`) and of ``--compile``
(:mod:`team_vla.bench.compiled`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from team_vla.bench.command import run_bench, write_bench


def register(sub: Any) -> None:
    p = sub.add_parser("bench", help="latency, speed-up, FLOPs %% and own cost of every method, side by side",
                       description=__doc__.splitlines()[0])
    p.add_argument("--methods", default=None, help="comma list from team,random,uniform,fastv,sparsevlm,efficientvla,tome "
                   "(default: all; 'team' = the paper budget and the four presets)")
    p.add_argument("--config", default="full", help="full (7B shape, default) or tiny")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda, cuda:N")
    p.add_argument("--dtype", default=None, help="bfloat16 (full default), float32 (tiny default), float16")
    p.add_argument("--repeats", type=int, default=5, help="timed rounds (default 5; with --compile the timed rounds "
                   "are the episode's --queries)")
    p.add_argument("--warmup", type=int, default=1, help="untimed rounds first (default 1)")
    p.add_argument("--fallback-layers", type=int, default=None, help="decoder layers of the no-bf16 CPU fallback (4)")
    p.add_argument("--truncate-layers", type=int, default=None,
                   help="time the 7B width with only N decoder layers (labelled [TRUNCATED]; saves time)")
    p.add_argument("--model", default="oft", help="a registered family: oft (default: the 7B-shaped table and Figure 5), "
                   "openvla (--config full: prefill and decode timed apart, float32 at the 7B width with "
                   "--fallback-layers layers, default 4), or any family's random model through its policy "
                   "(--config tiny; pi0 / pi05 also --config full: the 3.5 B shape): bench_<family>.md / .json")
    p.add_argument("--towers", default=None, metavar="SPEC",
                   help="also run every configuration with this tower method (docs/towers.md): NAME or "
                   "NAME:KEY=VALUE[:KEY=VALUE...], e.g. tome:r=14 or tome:r=10,-1 (ToMe's (r, inflection))")
    p.add_argument("--configs", default=None, metavar="NAMES",
                   help="comma list: only these configurations of --methods / --towers (the full model always runs)")
    p.add_argument("--out", required=True, help="folder for bench.md, bench.json and the Figure 5 PNG "
                   "(with --compile: compile_bench.md, compile_bench.json)")
    from team_vla.cli.common import add_compile_argument

    add_compile_argument(p, "and time it beside the eager model: the full model, TEAM (paper budget) and each "
                         "--methods peer, eager and compiled, over a real LIBERO episode's queries (recompiles "
                         "counted); --methods defaults to team")
    p.add_argument("--queries", type=int, default=None,
                   help="with --compile: timed queries of the LIBERO episode, 1..200 (default 20)")
    p.add_argument("--frames", default=None, metavar="NPZ",
                   help="with --compile: the episode's env-step frames (rendered from LIBERO and saved here if missing; "
                   "default OUT/libero_steps.npz)")
    p.add_argument("--no-ladder-warmup", action="store_true",
                   help="with --compile: leave out model.warmup (the cold pass over the episode compiles the "
                   "graphs it meets; saves minutes at the 7B width)")
    p.set_defaults(func=cmd_bench)


def command_line(args: argparse.Namespace) -> str:
    parts = ["team-vla", "bench", "--config", args.config, "--device", args.device]
    if getattr(args, "model", "oft") != "oft":
        parts[2:2] = ["--model", args.model]
    repeats = None if getattr(args, "compile", None) else args.repeats  # --compile times --queries instead
    for flag, value in (("--methods", args.methods), ("--towers", getattr(args, "towers", None)),
                        ("--configs", getattr(args, "configs", None)),
                        ("--dtype", args.dtype), ("--repeats", repeats),
                        ("--warmup", args.warmup), ("--fallback-layers", args.fallback_layers),
                        ("--truncate-layers", args.truncate_layers), ("--compile", getattr(args, "compile", None)),
                        ("--queries", getattr(args, "queries", None)), ("--frames", getattr(args, "frames", None)),
                        ("--buckets", getattr(args, "buckets", None))):
        if value is not None:
            parts += [flag, str(value)]
    if getattr(args, "no_ladder_warmup", False):
        parts.append("--no-ladder-warmup")
    return " ".join(parts + ["--out", str(args.out)])


def bench_openvla(args: argparse.Namespace, methods: list[str] | None) -> int:
    """``--model openvla``: :func:`team_vla.bench.openvla_bench.run_openvla_bench`, JSON out."""
    import json

    from team_vla.bench.openvla_bench import OPENVLA_METHODS, run_openvla_bench
    from team_vla.bench.output import out_dir
    from team_vla.cli.common import log

    if args.config != "full":
        raise ValueError("--model openvla times the 7B width (--config full)")
    # a GPU runs the whole 7B (32 layers, bfloat16); a CPU the labelled 4-layer float32 width
    on_gpu = str(args.device).startswith("cuda")
    default = "bfloat16" if on_gpu else "float32"
    dtype = {"float32": torch_dtype("float32"), None: torch_dtype(default), "bfloat16": torch_dtype("bfloat16")}
    if args.dtype not in dtype:
        raise ValueError(f"--dtype {args.dtype!r}: expected float32 or bfloat16 for --model openvla")
    out = out_dir(args.out)
    path = Path(out) / "bench_openvla.json"

    def progress(partial: dict[str, Any]) -> None:  # every round's samples, until the result replaces them
        path.write_text(json.dumps({"model": "openvla", "partial": True, **partial}, indent=2))

    result = run_openvla_bench(progress=progress, layers=args.fallback_layers or (None if on_gpu else 4), repeats=args.repeats, warmup=args.warmup,
                               methods=methods or OPENVLA_METHODS, dtype=dtype[args.dtype], device=args.device, log=log)
    result["command"] = command_line(args)
    path.write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    print(f"wrote {path}", file=sys.stderr)
    return 0


def bench_compiled(args: argparse.Namespace, methods: list[str] | None) -> int:
    """``--compile MODE``: :func:`team_vla.bench.compiled.run_compile_bench`, markdown + JSON out."""
    from team_vla.bench.compiled import DEFAULT_QUERIES, compile_specs, run_compile_bench, write_compile_bench
    from team_vla.bench.output import out_dir
    from team_vla.cli.common import int_in, log, parse_buckets

    queries = int_in("--queries", args.queries if args.queries is not None else DEFAULT_QUERIES, 1, 200)
    compile_specs(methods, 32)  # bad names fail before the model is built
    buckets = parse_buckets(args)
    out = out_dir(args.out)
    frames = Path(args.frames).expanduser() if args.frames is not None else out / "libero_steps.npz"
    if frames.is_dir():
        raise ValueError(f"--frames {frames}: a folder; expected an .npz file path")
    result = run_compile_bench(mode=args.compile, config=args.config, device=args.device, dtype=args.dtype,
                               methods=methods, queries=queries, warmup=args.warmup, frames=frames,
                               fallback_layers=args.fallback_layers, truncate_layers=args.truncate_layers,
                               ladder_warmup=not args.no_ladder_warmup, buckets=buckets, log=log)
    files = write_compile_bench(result, out, command_line(args))
    print(Path(files["markdown"]).read_text(), end="")
    print("wrote " + ", ".join(files.values()), file=sys.stderr)
    return 0


def bench_family(args: argparse.Namespace, methods: list[str] | None) -> int:
    """``--model FAMILY``: :func:`team_vla.bench.family_bench.run_family_bench` on the family's
    random model of that size, markdown + JSON out."""
    import json

    from team_vla.bench.family_bench import family_markdown, run_family_bench
    from team_vla.bench.output import out_dir
    from team_vla.cli.common import CliError, log
    from team_vla.families import PolicySpec, get

    entry = get(args.model)
    name = entry.tiny if args.config == "tiny" else f"{entry.name}-full"
    if name not in entry.random_models:
        raise CliError(f"--model {entry.name} --config {args.config}: its random models are "
                       f"{', '.join(entry.random_models)} (use --config tiny)")
    for flag, value in (("--fallback-layers", args.fallback_layers), ("--truncate-layers", args.truncate_layers)):
        if value is not None:
            raise CliError(f"{flag} applies to --model oft / openvla")
    try:
        spec = PolicySpec(random_model=name, dtype=args.dtype, device=args.device)
    except ValueError as e:
        raise CliError(str(e)) from None
    out = out_dir(args.out)
    result = run_family_bench(spec, methods, repeats=args.repeats, warmup=args.warmup, log=log)
    result["command"] = command_line(args)
    (out / f"bench_{entry.name}.json").write_text(json.dumps(result, indent=2))
    text = family_markdown(result, result["command"])
    (out / f"bench_{entry.name}.md").write_text(text)
    print(text, end="")
    print(f"wrote {out / f'bench_{entry.name}.md'}, {out / f'bench_{entry.name}.json'}", file=sys.stderr)
    return 0


def torch_dtype(name: str) -> Any:
    import torch

    return getattr(torch, name)


def cmd_bench(args: argparse.Namespace) -> int:
    """Bad input: a ValueError or CliError naming the flag (``team-vla: error: ...``, exit 2)."""
    import json

    from team_vla.bench.output import out_dir
    from team_vla.cli.common import check_device, int_in, log

    if args.config not in ("full", "tiny"):
        raise ValueError(f"--config {args.config!r}: expected full or tiny")
    if args.dtype is not None and args.dtype not in ("bfloat16", "float32", "float16"):
        raise ValueError(f"--dtype {args.dtype!r}: expected bfloat16, float32 or float16")
    int_in("--repeats", args.repeats, 1, 1000)
    int_in("--warmup", args.warmup, 0, 1000)
    if args.fallback_layers is not None:
        int_in("--fallback-layers", args.fallback_layers, 1, 32)
    if args.truncate_layers is not None:
        int_in("--truncate-layers", args.truncate_layers, 1, 32)
        if args.config != "full":
            raise ValueError("--truncate-layers applies to --config full")
    check_device(args.device)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()] if args.methods else None
    model = getattr(args, "model", "oft")
    from team_vla.families import available

    if model not in available():
        raise ValueError(f"--model {model!r}: expected one of {', '.join(available())}")
    compile_mode = getattr(args, "compile", None)
    if compile_mode is None:
        for flag, value in (("--queries", getattr(args, "queries", None)), ("--frames", getattr(args, "frames", None)),
                            ("--no-ladder-warmup", getattr(args, "no_ladder_warmup", False) or None),
                            ("--buckets", getattr(args, "buckets", None))):
            if value is not None:
                raise ValueError(f"{flag} applies with --compile")
    elif model != "oft":
        raise ValueError(f"--compile applies to --model oft (got --model {model})")
    for flag in ("towers", "configs"):
        if getattr(args, flag, None) and (model != "oft" or compile_mode is not None):
            raise ValueError(f"--{flag} applies to the eager --model oft bench (pi0: benchmarks/pi0_speedup.py --towers)")
    if model == "openvla" and args.config == "full":
        return bench_openvla(args, methods)
    if model != "oft":
        return bench_family(args, methods)
    if compile_mode is not None:
        return bench_compiled(args, methods)
    from team_vla.bench.harness import select_specs
    from team_vla.cli.towers_arg import parse_towers

    from team_vla.bench.harness import keep_configs

    towers = parse_towers(args.towers) if getattr(args, "towers", None) else None
    configs = [c.strip() for c in args.configs.split(",") if c.strip()] if getattr(args, "configs", None) else None
    keep_configs(select_specs(methods, towers), configs)  # bad names fail before the model is built
    out = out_dir(args.out)
    partial_json = Path(out) / "bench.json"

    def progress(partial: dict[str, Any]) -> None:  # every round's samples, until the final file replaces them
        tmp = partial_json.with_suffix(".tmp")
        tmp.write_text(json.dumps(partial, indent=1))
        tmp.replace(partial_json)

    result = run_bench(config=args.config, device=args.device, dtype=args.dtype, methods=methods, repeats=args.repeats,
                       warmup=args.warmup, fallback_layers=args.fallback_layers,
                       truncate_layers=args.truncate_layers, log=log, towers=towers, configs=configs,
                       progress=progress)
    files = write_bench(result, out, command_line(args))
    print(Path(files["markdown"]).read_text(), end="")
    print("wrote " + ", ".join(files.values()), file=sys.stderr)
    return 0
