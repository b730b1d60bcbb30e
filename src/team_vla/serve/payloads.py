"""The wire payloads ``team-vla serve`` speaks, by the name a family's registry entry gives
(``Family.wire``): the seam where a family's own protocol plugs in."""

from __future__ import annotations

#: payload name -> what it is (``GET /info`` and the docs describe each in full)
PAYLOADS = {
    "oft": "OpenVLA-OFT's deploy.py: full_image, wrist_image, state, instruction -> the action chunk",
    "openvla": "the original OpenVLA's deploy.py: image, instruction, unnorm_key -> one action",
}
