"""``--towers NAME[:KEY=VALUE...]``: a tower method (docs/towers.md) on the command line."""

from __future__ import annotations

from typing import Any

from team_vla.cli.common import CliError, parse_option_value


def parse_towers(text: str) -> tuple[str, dict[str, Any]]:
    """``"tome:r=14:prop_attn=false"`` -> ``("tome", {"r": 14, "prop_attn": False})``; values as
    ``--option`` reads them (``r=10,-1`` is ToMe's ``(r, inflection)``); checked against the
    tower registry (a ValueError naming the method or option)."""
    from team_vla.compress.towers import make_tower_method

    name, *items = [part.strip() for part in text.split(":")]
    if not name:
        raise CliError(f"--towers {text!r}: expected NAME[:KEY=VALUE...], e.g. tome:r=14")
    options: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise CliError(f"--towers {text!r}: {item!r} is not KEY=VALUE")
        options[key.strip()] = parse_option_value(value)
    make_tower_method((name, options))
    return name, options
