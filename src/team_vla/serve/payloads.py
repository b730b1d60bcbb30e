"""The wire payloads ``team-vla serve`` speaks, by the name a family's registry entry gives
(``Family.wire``): the seam where a family's own protocol plugs in.

A payload is the pair that turns a request body into a forward and back: a preparer
(``(model, image_mode, max_prompt_tokens)``: parses and checks a body off the event loop,
describes the inputs for ``GET /info``, encodes the answer) and an engine
(``(policy, sessions, serve options)``: runs a batch of prepared requests, each with its
episode's method state). Another protocol (openpi's websocket, issue 31) is one more
entry here, named by the families that speak it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable


@dataclass(frozen=True)
class Payload:
    """One wire format: what it is, and how to make its preparer and engine for a model."""

    name: str
    summary: str
    preparer: Callable[..., Any]
    engine: Callable[..., Any]
    #: ``(PolicyClient, env frames, instruction, raw state, episode) -> (K, action_dim)``: one
    #: query the way this payload's own client sends it (the episode's first: ``reset``)
    ask: Callable[..., Any]


def _prismatic_preparer(model: Any, image_mode: str, max_prompt_tokens: int) -> Any:
    from team_vla.serve.prepare import Preparer

    return Preparer(model, image_mode, max_prompt_tokens)


def _prismatic_engine(policy: Any, sessions: Any, opts: Any) -> Any:
    from team_vla.serve.engine import Engine

    return Engine(policy.model, policy.unnorm_key, sessions)


def _pi0_preparer(model: Any, image_mode: str, max_prompt_tokens: int) -> Any:
    from team_vla.serve.pi0_serving import Pi0Preparer

    return Pi0Preparer(model, image_mode, max_prompt_tokens)


def _pi0_engine(policy: Any, sessions: Any, opts: Any) -> Any:
    from team_vla.serve.pi0_engine import Pi0Engine

    return Pi0Engine(policy.model, sessions, seed=opts.seed)  # the openpi protocol's engine: seeded noise per episode


def _ask_chunk(client: Any, frames: Any, instruction: str, state: Any, episode: str) -> Any:
    return client.act(list(frames)[:2], instruction, state, episode, reset=True, image_mode="raw")


def _ask_action(client: Any, frames: Any, instruction: str, state: Any, episode: str) -> Any:
    return client.act_openvla(list(frames)[0], instruction, episode, reset=True, image_mode="raw")


PAYLOADS: dict[str, Payload] = {
    "oft": Payload("oft", "OpenVLA-OFT's deploy.py: full_image, wrist_image, state, instruction -> the action chunk",
                   _prismatic_preparer, _prismatic_engine, _ask_chunk),
    "openvla": Payload("openvla", "the original OpenVLA's deploy.py: image, instruction, unnorm_key -> one action",
                       _prismatic_preparer, _prismatic_engine, _ask_action),
    "pi0": Payload("pi0", "our JSON: full_image, wrist_image, state, instruction -> the 5 actions executed per query",
                   _pi0_preparer, _pi0_engine, _ask_chunk),
}


def payload(name: str) -> Payload:
    """The payload ``name``, or a ValueError naming those served."""
    if name not in PAYLOADS:
        raise ValueError(f"team-vla serve has no {name!r} payload (it serves {', '.join(PAYLOADS)})")
    return PAYLOADS[name]
