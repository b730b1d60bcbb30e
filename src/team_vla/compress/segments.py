"""The segment plan of a compiled forward: which runs of layers can be one graph.

A method's hooks act at some layers (``Compressor.hook_layers``): its ``before_layer`` may
change the state before a layer, a layer whose attention probabilities, keys/values or MLP
input the method reads or rewrites runs its hook in the middle, and a removed layer is
the identity. Between two such layers the loop only runs decoder layers on plain tensors,
so that run can be one ``torch.compile(fullgraph=True)`` graph (``team_vla.graphs``); the
hook layers themselves run eagerly, one by one, as without compilation.

TEAM at merge layer L: ``before_layer`` acts at L only, so layers 0..L-1 and L..N-1 are two
runs, stage 1 (before layer 0) and stage 2 (before L) run eagerly in between.
"""

from __future__ import annotations

from dataclasses import dataclass

from team_vla.compress.base import Compressor


@dataclass(frozen=True)
class LayerPlan:
    """Runs ``[start, end)`` of consecutive layers with no hook inside (each one graph),
    the layers stepped eagerly (a hook acts inside them) and the removed layers."""

    runs: tuple[tuple[int, int], ...]
    eager: tuple[int, ...]
    skipped: tuple[int, ...]

    def run_from(self, layer: int) -> int | None:
        """The end of the run that starts at ``layer``, None if none starts there."""
        for start, end in self.runs:
            if start == layer:
                return end
        return None


def plan_layers(compressor: Compressor, num_layers: int) -> LayerPlan:
    """The plan of ``compressor`` over ``num_layers`` layers (pure: reads its layer sets only).

    A method that does not say where its ``before_layer`` acts (``before_layers`` None) gets
    a run per layer: every layer still compiles, ``before_layer`` runs before each."""
    inside = compressor.attention_layers | compressor.kv_layers | compressor.mlp_layers
    skipped = compressor.skip_layers
    before = compressor.before_layers
    runs: list[tuple[int, int]] = []
    start: int | None = None
    for i in range(num_layers + 1):
        breaks = i == num_layers or i in inside or i in skipped or before is None or i in before
        if breaks and start is not None:
            runs.append((start, i))
            start = None
        if i < num_layers and i not in inside and i not in skipped and start is None:
            start = i
    return LayerPlan(
        tuple(runs), tuple(i for i in range(num_layers) if i in inside and i not in skipped), tuple(sorted(skipped))
    )
