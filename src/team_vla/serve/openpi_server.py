"""``team-vla serve --model pi0|pi05`` (``--protocol openpi``, that family's default): load the
pi0 policy, build the engine, batcher and websocket app, run them like the JSON server."""

from __future__ import annotations

import json
import sys
from typing import Any

import torch

from team_vla.serve.openpi_wire import LIBERO_KEYS, describe_inputs, parse_observation
from team_vla.serve.prepare import Prepared
from team_vla.serve.server import ServeOptions, run_app

PROTOCOL = "openpi"


class Pi0Preparer:
    """One client frame -> a :class:`Prepared` pi0 request (decode, checks, image preparation);
    thread-safe, run on the worker pool."""

    def __init__(self, image_size: int, max_bytes: int, image_mode: str = "prepared") -> None:
        self.image_size, self.max_bytes, self.image_mode = image_size, max_bytes, image_mode

    def __call__(self, frame: bytes) -> Prepared:
        request = parse_observation(frame, image_size=self.image_size, max_bytes=self.max_bytes,
                                    default_mode=self.image_mode)
        return Prepared(request, torch.empty(0), 0, request.image_mode or self.image_mode)


def openpi_metadata(policy: Any, opts: ServeOptions) -> dict[str, Any]:
    """The frame a connection gets first: what is served and what it takes (msgpack values only)."""
    import team_vla
    from team_vla.eval.pi0_policy import REPLAN_STEPS

    cfg = policy.model.config
    size = int(cfg.vision.image_size)
    return {
        "server": f"team-vla {team_vla.__version__}",
        "protocol": PROTOCOL,
        "model": policy.info.model_id,
        "family": "pi05" if cfg.is_pi05 else "pi0",
        "method": policy.info.method,
        "method_config": json.loads(json.dumps(policy.info.config or {})),  # plain values: the run key's config
        "preset": policy.info.preset,
        "device": policy.info.device,
        "compile": policy.info.compile or "eager",
        "dtype": policy.info.dtype,
        "action_horizon": int(cfg.action_horizon),
        "action_dim": 7,
        "replan_steps": REPLAN_STEPS,
        "image_size": size,
        "image_mode": opts.image_mode,
        "observation_keys": list(LIBERO_KEYS),
        "takes": describe_inputs(size),
        "extensions": {"reset": "true starts this connection's episode over", "image_mode": "'prepared' or 'raw'"},
        "max_batch": opts.max_batch,
        "max_frame_bytes": opts.max_body,
        "idle_timeout_s": opts.idle_timeout_s,
        "auth": opts.token is not None,
        "noise_seed": opts.seed,
    }


def serve_openpi(spec: Any, opts: ServeOptions, log: Any = None) -> int:
    """Load the pi0 policy ``spec`` describes, then serve the openpi protocol until SIGTERM/SIGINT."""
    from team_vla.families import build_policy
    from team_vla.serve.engine import Batcher, Sessions
    from team_vla.serve.pi0_engine import Pi0Engine
    from team_vla.serve.websocket import create_openpi_app

    say = log or (lambda m: print(m, file=sys.stderr, flush=True))
    policy = build_policy(spec, say)
    sessions = Sessions(policy.model.compressor, opts.max_episodes, opts.state_bytes, opts.state_ttl_s)
    engine = Pi0Engine(policy.model, sessions, seed=opts.seed)
    batcher = Batcher(engine, max_batch=opts.max_batch, max_wait_s=opts.max_wait_ms / 1e3,  # type: ignore[arg-type]
                      max_queue=opts.max_queue, timeout_s=opts.request_timeout_s)
    metadata = openpi_metadata(policy, opts)
    preparer = Pi0Preparer(metadata["image_size"], opts.max_body, opts.image_mode)
    app = create_openpi_app(batcher, metadata, preparer, token=opts.token, workers=opts.workers,
                            idle_timeout_s=opts.idle_timeout_s, drain_s=opts.drain_s)
    banner = (f"team-vla serve: {policy.info.model_id}, method {policy.info.method}, {policy.info.dtype} on "
              f"{policy.info.device}, openpi websocket protocol, max batch {opts.max_batch}, max wait "
              f"{opts.max_wait_ms:g} ms, image mode {opts.image_mode}{', Api-Key required' if opts.token else ''}"
              + (f", compiled ({spec.compile})" if spec.compile else ", eager"))
    ws = {"ws": "websockets-sansio", "ws_max_size": opts.max_body, "ws_per_message_deflate": False,
          "ws_ping_interval": 20.0, "ws_ping_timeout": 20.0}
    return run_app(app, opts, banner, say, scheme="ws", ws_options=ws)
