"""The model flags every subcommand shares, parsed into one :class:`~team_vla.families.PolicySpec`.

``--model`` names a family and ``--random-model`` one of the registry's random models (the
same names on every subcommand; the name alone picks its family); a family's optional
flags (``--unnorm-key``, ``--tokenizer``, ``--pi0-option``) are refused where its entry does
not take them. Nothing below ``cli/`` sees the argparse namespace: it gets the spec.
"""

from __future__ import annotations

import argparse
from typing import Any, Mapping

from team_vla.cli.common import CliError, parse_buckets

#: the spec field behind each family-specific flag
_FLAG_FIELDS = {"--unnorm-key": "unnorm_key", "--tokenizer": "tokenizer", "--pi0-option": "conventions"}


def random_model_help(prefix: str = "random weights, no files needed") -> str:
    """``--random-model``'s help: every registered family's names."""
    from team_vla.families import available

    names = ", ".join(f"'{m}' ({f.title})" for f in available().values() for m in f.random_models)
    return f"{prefix}: {names}"


def add_family_argument(parser: argparse.ArgumentParser) -> None:
    """``--model FAMILY`` (default: the random model's family, else oft for a checkpoint)."""
    from team_vla.families import available

    parser.add_argument(
        "--model", default=None, metavar="FAMILY",
        help=f"model family: {', '.join(f'{n} ({f.title})' for n, f in available().items())}; default: the "
        "--random-model's own family, else oft for a --checkpoint",
    )


def family_of(args: argparse.Namespace) -> Any:
    """The family the flags name (a :class:`~team_vla.families.Family`), or a CliError."""
    from team_vla.families import available, family_of_random_model, get, random_model_names

    model, random_model = getattr(args, "model", None), getattr(args, "random_model", None)
    entry = None
    if model is not None:
        if model not in available():
            raise CliError(f"--model {model!r}: expected one of {', '.join(available())}")
        entry = get(model)
    if random_model is not None:
        try:
            owner = family_of_random_model(random_model)
        except ValueError:
            names = ", ".join(random_model_names())
            raise CliError(f"--random-model {random_model!r}: expected one of {names}") from None
        if entry is not None and owner.name != entry.name:
            raise CliError(f"--model {entry.name} with --random-model {random_model!r}: expected "
                           f"{', '.join(entry.random_models)}")
        return owner
    return entry if entry is not None else get("oft")


def conventions(items: list[str] | None) -> dict[str, Any]:
    """``--pi0-option key=value`` items -> the checkpoint convention overrides."""
    from team_vla.models.pi0.conventions import parse_option

    out: dict[str, Any] = {}
    for item in items or []:
        try:
            key, value = parse_option(item)
        except ValueError as e:
            raise CliError(str(e)) from None
        if key in out and out[key] != value:
            raise CliError(f"--pi0-option {key} given twice with different values ({out[key]} and {value})")
        out[key] = value
    return out


def _refuse_flags(args: argparse.Namespace, entry: Any, given: Mapping[str, Any]) -> None:
    from team_vla.families import available

    for flag, name in _FLAG_FIELDS.items():
        if given.get(name) in (None, {}) or name in entry.takes:
            continue
        owners = [f for f in available().values() if name in f.takes]
        random = " / ".join(m for f in owners for m in f.random_models)
        raise CliError(f"{flag} applies to {', '.join(f.title for f in owners)} (--model "
                       f"{' / '.join(f.name for f in owners)}, or --random-model {random}), not to {entry.title}")


def add_towers_argument(parser: argparse.ArgumentParser) -> None:
    """``--towers NAME[:KEY=VALUE...]``: the tower stage (docs/towers.md)."""
    parser.add_argument("--towers", default=None, metavar="SPEC",
                        help="a tower method merging tokens inside the vision towers, composed with --method "
                        "(docs/towers.md): NAME or NAME:KEY=VALUE[:KEY=VALUE...], e.g. tome:r=10,-1")


def _towers(args: argparse.Namespace) -> Any:
    text = getattr(args, "towers", None)
    if not text:
        return None
    from team_vla.cli.towers_arg import parse_towers

    try:
        return parse_towers(text)
    except ValueError as e:
        raise CliError(f"--towers: {e}") from None


def policy_spec(args: argparse.Namespace, suite: str, options: Mapping[str, Any] | None = None,
                method: str | None = None) -> Any:
    """The :class:`~team_vla.families.PolicySpec` the model flags describe (``options``: the
    checked ``--option`` values; ``method``: instead of ``args.method``)."""
    from team_vla.families import PolicySpec

    entry = family_of(args)
    given = {
        "unnorm_key": getattr(args, "unnorm_key", None),
        "tokenizer": getattr(args, "tokenizer", None),
        "conventions": conventions(getattr(args, "pi0_option", None)),
    }
    _refuse_flags(args, entry, given)
    try:
        return PolicySpec(
            checkpoint=getattr(args, "checkpoint", None), random_model=getattr(args, "random_model", None),
            family=entry.name, suite=suite, method=method or args.method, preset=getattr(args, "preset", None),
            options=dict(options or {}), dtype=getattr(args, "dtype", None), device=getattr(args, "device", "cpu"),
            compile=getattr(args, "compile", None), buckets=parse_buckets(args), model_seed=0,
            towers=_towers(args),
            **{k: v for k, v in given.items() if v not in (None, {})},
        )
    except ValueError as e:
        raise CliError(str(e)) from None
