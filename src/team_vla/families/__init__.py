"""The model families, one registry entry each, and the one way to build a policy of any.

``team_vla.families.available()`` lists them (``oft``, ``openvla``, ``pi0``, ``pi05``, ``smolvla``);
``get(name)`` is one :class:`Family`; ``build_policy(PolicySpec(...))`` makes a policy of
any of them. Every surface (``eval``, ``serve``, ``bench``, ``viz``, ``ablate``) reads what
is particular to a family from its entry, so each family works on each surface.

Adding a family
---------------
1. Its model in ``team_vla/models/<family>/``: a ``torch.nn.Module`` on the shared layer
   loop (``team_vla.compress``: it calls ``self.compressor``, records ``last_stats``) with
   ``predict_action``, ``num_backbone_layers``, a ``norm_stats`` and ``config``, and a tiny
   config built in code (random weights, nothing downloaded).
2. One module ``team_vla/families/<family>.py`` that calls :func:`register` with a
   :class:`Family` giving (the attribute docs of :class:`Family` say each in full):

   - ``name``, ``title``, ``models`` (its folder), ``views`` (camera views, model order);
   - ``random_models``: its ``--random-model`` names, the tiny one first (unique across
     families: the name alone picks the family on every subcommand);
   - ``load(folder, spec, dtype)`` and ``random(spec, dtype)``: a model ready to query;
   - ``model_tag(model)``: what its model ids carry beside the folder's (run keys);
   - ``make_policy(model, unnorm_key, info)``: its policy (pre-processing, protocol,
     post-processing: a ``reset()`` / ``query(inputs, instruction)`` object, see
     :class:`team_vla.eval.policy.Policy`);
   - ``team_preset(model, preset, options)``: TEAM's preset on its layout;
   - ``unnorm_key(model, suite)``: its default action statistics (None: one set only);
   - ``forward_flops(model, lengths, views)``: its FLOPs model at the model's own shape;
   - ``prompt_room(model)``: prompt tokens its positions leave;
   - ``wire``: the payload ``team-vla serve`` speaks for it (a key of
     ``team_vla.serve.payloads``; a new protocol is one payload there);
   - optionally ``dtypes`` / defaults, ``takes`` (the optional spec fields it reads) and
     ``studies`` (the ablations that apply; None: all).
3. Its module name added to the import line below (registration order = listing order).

Nothing else changes: the README's families x surfaces table
(:func:`team_vla.cli.families_table.surface_table`) and the tests over every surface
(``tests/test_families_surfaces.py``) pick the new entry up from here.
"""

from __future__ import annotations

from team_vla.families import prismatic, pi0, smolvla  # noqa: F401, I001  (registration order = listing order)
from team_vla.families.build import build_policy
from team_vla.families.registry import Family, family_of_random_model, lookup, random_model_names, register, registered
from team_vla.families.spec import PolicySpec

__all__ = [
    "Family",
    "PolicySpec",
    "available",
    "build_policy",
    "family_of_random_model",
    "get",
    "random_model_names",
    "register",
]


def available() -> dict[str, Family]:
    """Every registered family by name (``--model`` names), in registration order."""
    return registered()


def get(name: str) -> Family:
    """The family ``name``; a ValueError names the registered ones."""
    return lookup(name)
