"""The README's table of families x surfaces, rendered from the registry and the payloads
``serve`` speaks (a test checks the README holds exactly this table, so a new registration
shows there). It sits with the command line: it reads every surface's package."""

from __future__ import annotations

from team_vla.families import Family, available
from team_vla.serve.payloads import PAYLOADS

SURFACES = ("eval", "serve", "bench", "viz", "ablate")
#: what ``team-vla ablate`` runs where an entry names no studies
ALL_STUDIES = "components, layer, tau, budget"


def _cells(f: Family) -> tuple[str, ...]:
    sizes = ", ".join(f"`{m}`" for m in f.random_models)
    views = " + ".join(f.views)
    return (
        f"{f.title} (`--model {f.name}`)",
        sizes,
        "yes (LIBERO)",
        f"yes (`{f.wire}` JSON payload)" if f.wire in PAYLOADS else f"no (its `{f.wire}` JSON payload is not served yet)",
        "yes (latency, speed-up, FLOPs %)",
        f"yes ({views})",
        f"yes ({ALL_STUDIES if f.studies is None else ', '.join(f.studies)})",
    )


def surface_table() -> str:
    """Markdown: one row per registered family, one column per surface (each family's random
    models are its ``--random-model`` names, the same on every subcommand)."""
    header = ("family", "`--random-model`", *SURFACES)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cells(f)) + " |" for f in available().values()]
    return "\n".join(lines) + "\n"
