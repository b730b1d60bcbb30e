"""The server's bounds and their defaults, in one place (no dependencies: the CLI checks
options against them before anything heavy is imported)."""

from __future__ import annotations

DEFAULT_MAX_BODY = 16 * 2**20  # bytes; two 256 x 256 frames encode to ~0.35 MB
DEFAULT_IMAGE_MODE = "prepared"  # the official server's semantics
DEFAULT_MAX_PROMPT_TOKENS = 256  # LIBERO's instructions make < 40 prompt tokens
DEFAULT_MAX_SESSIONS = 4096  # episodes whose method state is held
DEFAULT_STATE_BYTES = 4 * 2**30  # all episodes' method state together
DEFAULT_STATE_TTL_S = 600.0  # an episode idle this long is forgotten
DEFAULT_MAX_QUEUE = 64  # requests waiting for a forward
DEFAULT_REQUEST_TIMEOUT_S = 30.0  # a request not in a forward by then gets a 504
DEFAULT_WORKERS = 2  # threads preparing requests beside the forward
DEFAULT_BODY_TIMEOUT_S = 30.0  # a request body must arrive within this
DEFAULT_HEADER_TIMEOUT_S = 10.0  # a request head must arrive within this
DEFAULT_DRAIN_S = 30.0  # longest wait for in-flight requests after SIGTERM
