"""A pi0 / pi0.5 model behind the batcher (:class:`~team_vla.serve.engine.Batcher`): the
engine interface of :class:`~team_vla.serve.engine.Engine` for the pi0 family.

pi0 samples its chunk by flow matching from Gaussian noise. Each episode owns a noise
generator, seeded with the server's ``seed`` when the episode starts (or restarts), and
each of its queries draws its (1, H, action_dim) noise from it, so that an episode's answers
are what a local ``predict_action(..., generator=torch.Generator().manual_seed(seed))``
loop gives, whichever batches the queries shared: the batch's noise is the rows' draws
stacked. A batch of one is bit for bit the local call; a larger one runs the same noise
through another batch width, whose float32 rounding a random-weight flow amplifies (up to
0.3 over 10 steps, ``tests/test_pi0_model.py``).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from typing import Any, Sequence

import numpy as np
import torch

from team_vla.compress.base import Compressor
from team_vla.eval.policy import kept_tokens, layer_lengths, visual_tokens_in
from team_vla.serve.engine import Answer, EpisodeExpired, Sessions, observe_chunks
from team_vla.serve.prepare import Prepared
from team_vla.compress.wrappers.rows import RowwiseCompressor
from team_vla.serve.wire import RequestError

PI0_KEY = "pi0"  # one statistics set: the checkpoint's own (no unnorm_key choice)


class Pi0Engine:
    """Runs batches of prepared pi0 requests (frames already the model's 224 x 224 inputs)."""

    def __init__(self, model: Any, sessions: Sessions | None = None, seed: int = 0) -> None:
        self.model = model
        self.sessions = sessions if sessions is not None else Sessions(model.compressor)
        self.seed = seed
        self.default_unnorm_key = PI0_KEY
        self.unnorm_keys = [PI0_KEY]
        self._noise: OrderedDict[Any, torch.Generator] = OrderedDict()

    def resolve_key(self, key: str | None) -> str:
        if key not in (None, PI0_KEY):
            raise RequestError("unnorm_key", "a pi0 checkpoint carries one set of statistics: no unnorm_key to choose")
        return PI0_KEY

    def _generator(self, episode: Any, reset: bool) -> torch.Generator:
        """The episode's noise generator: a new one seeded with ``seed`` where the request
        starts an episode (or has no id); :class:`EpisodeExpired` where it continues one
        whose generator is gone (more than ``max_sessions`` episodes since)."""
        if episode is None:
            return torch.Generator().manual_seed(self.seed)
        if reset:
            self._noise[episode] = torch.Generator().manual_seed(self.seed)
        elif episode not in self._noise:
            raise EpisodeExpired(str(episode), "the server holds no noise state for this episode")
        self._noise.move_to_end(episode)
        while len(self._noise) > self.sessions.max_sessions:
            self._noise.popitem(last=False)
        return self._noise[episode]

    def run(self, items: Sequence[Prepared], compressors: Sequence[Compressor]) -> list[Answer]:
        """One batched ``predict_action`` of the items (each row its episode's compressor and noise)."""
        requests = [p.request for p in items]
        cfg = self.model.config
        noise = torch.cat([torch.randn((1, cfg.action_horizon, cfg.action_dim), dtype=torch.float32,
                                       generator=self._generator(r.episode, r.reset)) for r in requests])
        shared = self.sessions.stateless or len(requests) == 1
        self.model.compressor = compressors[0] if shared else RowwiseCompressor(compressors)
        t0 = time.perf_counter()
        single = len(requests) == 1
        frames = list(requests[0].images) if single else [list(r.images) for r in requests]
        texts: Any = requests[0].instruction if single else [r.instruction for r in requests]
        states = requests[0].state if single else np.stack([r.state for r in requests])
        actions = self.model.predict_action(frames, texts, states, rotate=False, noise=noise)
        actions = np.asarray(actions).reshape(len(requests), -1, actions.shape[-1])
        forward_ms = (time.perf_counter() - t0) * 1e3
        execute = observe_chunks(compressors, actions, shared)
        answers = []
        for i in range(len(requests)):
            stats = self.model.last_stats if shared else compressors[i].stats
            row = i if shared else 0
            s1, s2 = kept_tokens(stats, row)
            timings = dict(getattr(self.model.last_stats, "timings_ms", {}) or {})
            answers.append(Answer(np.asarray(actions[i], dtype=np.float64), len(requests), forward_ms, s1, s2, timings,
                                  layer_lengths(stats, row), visual_tokens_in(stats, row), execute[i]))
        return answers

    def layout(self) -> dict[str, int]:
        """What ``/info`` says of the JSON payload's inputs and answers (``serve.pi0_serving``)."""
        from team_vla.eval.pi0_policy import REPLAN_STEPS

        return {"num_images": 2, "proprio_dim": 8, "chunk": REPLAN_STEPS, "action_dim": 7}

    def observe(self, prepared: Prepared) -> None:
        raise RequestError("observe", "the openpi protocol has no per-step frames")
