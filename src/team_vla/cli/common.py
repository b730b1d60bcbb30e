"""The bottom of the command line: its error type, exit codes and the argument checks every
subcommand shares.

It imports nothing of the command line above it, so the subcommand modules beside it
(``cli/bench_command.py``, ``cli/serve_command.py``, ...) import from here and the parser in
:mod:`team_vla.cli` imports them: every arrow points down. Nothing below ``cli/`` imports it.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from typing import Any, Sequence

PROG = "team-vla"
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
DEFAULT_DB = "team-vla-results.sqlite"
PRESETS = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
#: ``--compile`` modes (``team_vla.compile``'s ``mode``); the flag absent = eager
COMPILE_MODES = ("default", "max-autotune", "reduce-overhead")


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def log(msg: str) -> None:
    """A progress line on stderr (stdout carries the results)."""
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------- argument parsing
def parse_tasks(text: str, num_tasks: int) -> tuple[int, ...]:
    """``"all"``, ``"0,3"`` or ``"2-5"`` (mixable: ``"0,4-6"``) -> sorted unique task ids."""
    text = text.strip()
    if text == "all":
        return tuple(range(num_tasks))
    ids: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise CliError(f"--tasks {text!r}: expected 'all' or ids like '0,3' or '2-5', got {part!r}")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if lo > hi:
            raise CliError(f"--tasks {text!r}: range {part!r} runs backwards")
        ids.update(range(lo, hi + 1))
    bad = sorted(i for i in ids if not 0 <= i < num_tasks)
    if bad:
        raise CliError(f"--tasks: task id {bad[0]} is out of range; expected 0..{num_tasks - 1}")
    return tuple(sorted(ids))


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` with 0 <= i < n -> (i, n)."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if not m:
        raise CliError(f"--shard {text!r}: expected i/n with 0 <= i < n, e.g. 0/4")
    i, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not 0 <= i < n:
        raise CliError(f"--shard {text!r}: expected i/n with n >= 1 and 0 <= i < n (0-based), got i={i}, n={n}")
    return i, n


def parse_option_value(text: str) -> Any:
    """``196`` -> 196, ``0.5`` -> 0.5, ``true``/``false``/``none``, ``2,6,15`` -> (2, 6, 15),
    JSON (``[2, 6]``, ``"x"``), anything else stays a string."""
    low = text.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    if low in ("none", "null"):
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        if "," in text:
            return tuple(parse_option_value(p) for p in text.split(",") if p.strip())
        return text
    return tuple(value) if isinstance(value, list) else value


def parse_options(items: Sequence[str]) -> dict[str, Any]:
    """``["keep=196", "query=last"]`` -> ``{"keep": 196, "query": "last"}``."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise CliError(f"--option {item!r}: expected KEY=VALUE, e.g. --option keep=196")
        if key in out:
            raise CliError(f"--option {key!r} given twice")
        if key == "preset":
            raise CliError("--option preset=...: use --preset")
        out[key] = parse_option_value(value)
    return out


def check_method_args(args: argparse.Namespace) -> dict[str, Any]:
    """``--method``, ``--option`` and ``--preset`` (eval and serve): the parsed options, checked
    against the registry before anything heavy loads."""
    from team_vla.compress.api import make_options, registry

    methods = registry()
    if args.method not in methods:
        raise CliError(f"--method {args.method!r}: unknown method; expected one of {', '.join(methods)}")
    options = parse_options(args.option)
    try:
        make_options(args.method, **options)  # unknown or bad options fail here
    except ValueError as e:
        raise CliError(f"--option: {e}") from None
    if args.preset is not None:
        entry = methods[args.method]
        if entry.preset is None:
            with_presets = [name for name, e in methods.items() if e.preset is not None]
            raise CliError(f"--preset only applies to --method {' or '.join(with_presets)}")
        if args.preset not in entry.preset_names:
            raise CliError(f"--preset {args.preset!r}: expected one of {', '.join(entry.preset_names)}")
    return options


def add_compile_argument(parser: argparse.ArgumentParser, where: str) -> None:
    """``--compile [MODE]`` (eval, serve, bench): absent = eager, bare = ``default``; argparse
    refuses any other value, listing the allowed ones."""
    parser.add_argument(
        "--compile", nargs="?", const="default", default=None, choices=COMPILE_MODES, metavar="MODE",
        help=f"torch.compile the model ({', '.join(COMPILE_MODES)}; bare --compile = default; absent: eager) "
        f"{where}",
    )
    parser.add_argument(
        "--buckets", default=None, metavar="W,W,...",
        help="with --compile: the sequence widths the layer graphs compile at, increasing (e.g. 64,128,256,640; "
        "default: the model's default ladder); a wider sequence runs eagerly",
    )


def parse_buckets(args: argparse.Namespace) -> tuple[int, ...] | None:
    """``--buckets`` as a checked ladder (None: the default); it needs ``--compile``."""
    text = getattr(args, "buckets", None)
    if text is None:
        return None
    if getattr(args, "compile", None) is None:
        raise CliError("--buckets applies with --compile")
    from team_vla.compress.layout import check_buckets

    try:
        return check_buckets(tuple(int(p) for p in text.split(",")))
    except ValueError:
        raise CliError(f"--buckets {text!r}: expected increasing positive integers like 64,128,256,640") from None


def int_in(name: str, value: int, low: int, high: int | None = None) -> int:
    """``value`` of flag ``name`` if ``low <= value <= high`` (no upper bound: ``high=None``)."""
    if value < low or (high is not None and value > high):
        allowed = f"{low}..{high}" if high is not None else f">= {low}"
        raise CliError(f"{name} {value}: expected {allowed}")
    return value


def check_device(device: str, here: bool = True) -> None:
    """``here``: the model runs in this process (with --ray it runs on the workers' devices)."""
    if not re.fullmatch(r"cpu|cuda(:\d+)?|mps", device):
        raise CliError(f"--device {device!r}: expected cpu, cuda, cuda:N or mps")
    if here and device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise CliError(f"--device {device}: CUDA is not available on this machine")
        index = int(device.split(":")[1]) if ":" in device else 0
        if index >= torch.cuda.device_count():
            raise CliError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) (0-based)")
