"""FLOPs models of every family, priced at given token counts (no timing here).

:mod:`~team_vla.flops.stages` (per-stage counts, ``FlopCounterMode`` counting) at the
bottom; :mod:`~team_vla.flops.oft` (OpenVLA-OFT, and ``trace_flops`` of any forward's
recorded per-layer lengths), :mod:`~team_vla.flops.openvla` (prefill and decode),
:mod:`~team_vla.flops.pi0` (pi0 / pi0.5) on it; :mod:`~team_vla.flops.projection` (a
run's kept tokens as FLOPs % of the full-size model, what ``report`` and ``ablate`` show)
on top. ``bench`` and ``eval.report`` import it.
"""
