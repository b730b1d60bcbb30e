"""``team-vla viz``: figures of the visual tokens a method keeps for one query.

``scene`` (the query: PNGs or a LIBERO task's first observation, and the model call),
``overlay`` (per-patch overlays as numpy images), ``figures`` (matplotlib, Agg canvas),
``command`` (the CLI). The traces drawn are ``team_vla.compress.team_trace`` and
``team_vla.compress.wrappers.kept_trace``. Importing this package imports no matplotlib.
"""
