"""The family registry and the one policy spec: every family is an entry, a spec names one,
and ``build_policy(spec)`` builds what the two builders before it built (same run keys)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest

from team_vla import families
from team_vla.eval.policy import PolicyInfo
from team_vla.eval.runner import EvalPlan, run_spec_for
from team_vla.families import PolicySpec, build_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")

#: PolicyInfo of each case as ``eval/policy.py::build_policy`` and ``eval/pi0_policy.py::build_pi0_policy``
#: built it before the registry (written by those functions at main e9c03f3, the commit before it)
BEFORE = Path(__file__).parent / "data" / "policy_infos_before_families.json"


def test_the_four_families_are_registered_with_their_own_random_models() -> None:
    got = families.available()
    assert list(got)[:4] == ["oft", "openvla", "pi0", "pi05"]
    names = [m for f in got.values() for m in f.random_models]
    assert len(names) == len(set(names)) and {"tiny", "openvla-tiny", "pi0-tiny", "pi05-tiny"} <= set(names)
    for name, entry in got.items():
        assert families.get(name) is entry and families.family_of_random_model(entry.tiny) is entry
    with pytest.raises(ValueError, match="model family must be one of oft, openvla, pi0, pi05"):
        families.get("pi1")


def _spec(case: dict[str, Any]) -> PolicySpec:
    spec = dict(case["spec"])
    spec["layers"] = spec.pop("random_layers", None)
    spec["conventions"] = spec.pop("pi0_options", {})
    return PolicySpec(family=case["family"], **spec)


def test_build_policy_builds_what_the_builders_before_it_built() -> None:
    """Same model id, method, preset, config, device and dtype: the same run key, so a
    results store written before the registry resumes."""
    cases = json.loads(BEFORE.read_text())
    assert {c["family"] for c in cases} == {"oft", "openvla", "pi0", "pi05"}
    plan, sim = EvalPlan("libero_goal", (0,), 1), {"libero": "x", "robosuite": "y", "mujoco": "z"}
    for case in cases:
        before = PolicyInfo(**case["info"])
        after = build_policy(_spec(case)).info
        assert json.loads(json.dumps(dataclasses.asdict(after))) == case["info"], case["spec"]  # JSON: tuples as lists
        assert run_spec_for(plan, after, sim).key == run_spec_for(plan, before, sim).key


@pytest.mark.parametrize(
    "spec, match",
    [
        (dict(random_model="tiny", family="pi0"), "random model 'tiny' is a 'oft' model, not 'pi0'"),
        (dict(random_model="pi0-tiny", layers=4), "layers does not apply to the pi0 family"),
        (dict(random_model="pi05-tiny", unnorm_key="libero_goal_no_noops"), "unnorm_key does not apply to the pi05"),
        (dict(random_model="tiny", dtype="float64"), "dtype for oft must be one of bfloat16, float32, float16"),
        (dict(checkpoint="x", random_model="tiny"), "exactly one of checkpoint"),
        (dict(random_model="tiny", layers=0), "random_layers must be an integer >= 1"),
        (dict(checkpoint="x", layers=4), "applies to a random model only"),
    ],
)
def test_a_bad_spec_is_refused_when_made(spec: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PolicySpec(**spec)


def test_a_spec_names_its_family_from_its_random_model_and_its_defaults() -> None:
    spec = PolicySpec(random_model="pi05-tiny", suite="libero_10")
    assert spec.family == "pi05" and spec.resolved_dtype == "float32" and spec.source == "pi05-tiny"
    assert PolicySpec(checkpoint="/some/folder").family == "oft"
    assert PolicySpec(checkpoint="/some/folder").resolved_dtype == "bfloat16"
    moved = spec.replace(random_model="openvla-tiny")
    assert moved.family == "openvla" and moved.suite == "libero_10"
