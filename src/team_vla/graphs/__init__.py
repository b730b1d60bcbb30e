"""The compiled forward (issue 18 step 3): ``team_vla.compile``, warm-up, compile counters.

Not named ``compile``: a submodule of that name would shadow the function
``team_vla.compile``. See docs/compile.md.
"""

from team_vla.graphs.api import compile, decompile, default_ladder, eager_forward
from team_vla.graphs.counters import compile_counters
from team_vla.graphs.graphs import MODES, ModelGraphs

__all__ = ["compile", "decompile", "eager_forward", "default_ladder", "compile_counters", "MODES", "ModelGraphs"]
