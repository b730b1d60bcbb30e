"""Roles of the prompt tokens when ``forward_tokens`` gets no ``instruction_mask``: the
official template is recognised by its real Llama-2 ids, so only the task text votes for
anchors and guides the merge; any other prompt is refused by methods that need roles."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from team_vla import TeamConfig, compressed
from team_vla.compress.layout import Role
from team_vla.models.openvla_oft import OFTConfig, OpenVLAOFT
from team_vla.models.prismatic.config import TEMPLATE_PREFIX, TEMPLATE_SUFFIX
from team_vla.models.prismatic.processor import OFTProcessor
from team_vla.models.prismatic.sequence import default_prompt_roles

EXTRA_INSTRUCTIONS = [
    "put both the alphabet soup and the tomato sauce in the basket",
    "turn on the stove and put the moka pot on it",
    "open the top drawer and put the bowl inside",
]


@pytest.fixture(scope="module")
def real_processor(llama2_tokenizer_dir: Path) -> OFTProcessor:
    return OFTProcessor.from_pretrained(llama2_tokenizer_dir)


@pytest.fixture(scope="module")
def official_examples(llama2_tokenizer_dir: Path) -> dict:
    return json.loads((llama2_tokenizer_dir / "official_prompt_ids_examples.json").read_text())


@pytest.fixture(scope="module")
def tiny() -> OpenVLAOFT:
    cfg = OFTConfig.tiny()
    return OpenVLAOFT.random(cfg.with_(text=replace(cfg.text, num_hidden_layers=4)), seed=0)


def test_template_ids_are_the_real_tokenizers(official_examples: dict) -> None:
    for example in official_examples.values():
        ids = example["input_ids"]
        assert tuple(ids[1 : 1 + len(TEMPLATE_PREFIX)]) == TEMPLATE_PREFIX
        assert tuple(ids[-len(TEMPLATE_SUFFIX) :]) == TEMPLATE_SUFFIX


def test_default_roles_equal_the_processors_instruction_mask(real_processor: OFTProcessor, official_examples: dict) -> None:
    instructions = [e["instruction"] for e in official_examples.values()] + EXTRA_INSTRUCTIONS
    for text in instructions:
        prompt = real_processor.tokenize(text)
        roles, known = default_prompt_roles(prompt.input_ids[1:])
        assert known, text
        assert [r == Role.INSTRUCTION for r in roles] == prompt.instruction_mask[1:], text
    for example in official_examples.values():  # the official ids themselves
        assert real_processor.tokenize(example["instruction"]).input_ids == example["input_ids"]


def test_unmasked_official_prompt_marks_only_the_task_text(tiny: OpenVLAOFT, official_examples: dict) -> None:
    ids = torch.tensor([official_examples["libero_spatial/0"]["input_ids"]])
    n_task = len(ids[0]) - 1 - len(TEMPLATE_PREFIX) - len(TEMPLATE_SUFFIX)
    pv = torch.randn(1, 12, 224, 224, generator=torch.Generator().manual_seed(0))
    pr = torch.zeros(1, 8)
    inst = torch.zeros_like(ids, dtype=torch.bool)
    inst[0, 1 + len(TEMPLATE_PREFIX) : -len(TEMPLATE_SUFFIX)] = True
    with compressed(tiny, TeamConfig(merge_layer=2)):
        plain = tiny.forward_tokens(ids, pv, pr)
        kept_plain = tiny.last_stats.kept_patches
        given = tiny.forward_tokens(ids, pv, pr, instruction_mask=inst)
        kept_given = tiny.last_stats.kept_patches
    assert tiny.forward_tokens(ids, pv, pr).layout.count(Role.INSTRUCTION).tolist() == [n_task]
    assert kept_plain == kept_given
    torch.testing.assert_close(plain.normalized_actions, given.normalized_actions, rtol=0, atol=0)


def test_unknown_template_without_mask_is_refused_by_team(tiny: OpenVLAOFT) -> None:
    ids = torch.tensor([[1, 450, 3414, 338, 263, 1243, 29871]])  # not the official template
    pv, pr = torch.zeros(1, 12, 224, 224), torch.zeros(1, 8)
    with compressed(tiny, TeamConfig(merge_layer=2)):
        with pytest.raises(ValueError, match="instruction_mask"):
            tiny.forward_tokens(ids, pv, pr)
        inst = torch.tensor([[False, True, True, True, True, True, False]])
        assert tiny.forward_tokens(ids, pv, pr, instruction_mask=inst).layout.count(Role.INSTRUCTION).tolist() == [5]
    with compressed(tiny, TeamConfig(merge_layer=2, anchor_tokens="prompt")):
        tiny.forward_tokens(ids, pv, pr)  # every prompt word votes: roles are not needed
    with compressed(tiny, TeamConfig.keep_all()):
        tiny.forward_tokens(ids, pv, pr)  # keeps everything: nothing reads the roles
    tiny.forward_tokens(ids, pv, pr)  # no method attached


def test_peer_methods_that_read_the_instruction_refuse_a_guessed_prompt() -> None:
    """FastV / EfficientVLA / SparseVLM scoring with instruction rows need real roles too."""
    cfg = OFTConfig.tiny()
    deep = OpenVLAOFT.random(cfg.with_(text=replace(cfg.text, num_hidden_layers=6)), seed=0)
    ids = torch.tensor([[1, 450, 3414, 338, 263, 1243, 29871]])
    pv, pr = torch.zeros(1, 12, 224, 224), torch.zeros(1, 8)
    with compressed(deep, "fastv", query="instruction", score_layer=2):
        with pytest.raises(ValueError, match="instruction_mask"):
            deep.forward_tokens(ids, pv, pr)
    with compressed(deep, "fastv", score_layer=2):  # default query rows do not separate the two
        deep.forward_tokens(ids, pv, pr)
