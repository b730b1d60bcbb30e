"""LIBERO evaluation under the OpenVLA-OFT protocol (``team-vla eval`` / ``team-vla report``).

Modules, each with one job: :mod:`.protocol` (constants and pure observation/action
functions), :mod:`.libero_env` (headless LIBERO access), :mod:`.policy` (the timed model
adapter), :mod:`.rollout` (one episode), :mod:`.store` (SQLite results, resumable),
:mod:`.runner` (episodes, shards, resume), :mod:`.report` (tables), :mod:`.video` (MP4s).
Importing this package loads neither LIBERO nor a model.
"""
