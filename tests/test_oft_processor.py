"""OFTProcessor: the exact prompt, BOS, instruction mask, padding, pixel values and errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers

from team_vla.models.prismatic import image as im
from team_vla.models.prismatic.processor import (
    EMPTY_PIECE_ID,
    PROMPT_PREFIX,
    PROMPT_SUFFIX,
    OFTProcessor,
    build_prompt,
)

SENTENCES = [
    "pick up the black bowl between the plate and the ramekin and place it on the plate",
    "open the top drawer and put the bowl inside",
    "put both the alphabet soup and the tomato sauce in the basket",
    "In: What action should the robot take to turn on the stove?\nOut:",
    "the quick brown fox jumps over the lazy dog",
] * 5
TASK = "Pick up the Black bowl next to the cookie box"




# ---------------------------------------------------------------------------- tokenizer files
def _llama_style_tokenizer() -> Tokenizer:
    """Byte-fallback BPE with Llama-2's tokenizer.json layout (Prepend + Replace normaliser)."""
    tok = Tokenizer(models.BPE(unk_token="<unk>", byte_fallback=True, fuse_unk=True))
    tok.normalizer = normalizers.Sequence([normalizers.Prepend("\u2581"), normalizers.Replace(" ", "\u2581")])
    tok.decoder = decoders.Sequence(
        [decoders.Replace("\u2581", " "), decoders.ByteFallback(), decoders.Fuse(), decoders.Strip(" ", 1, 0)]
    )
    specials = ["<unk>", "<s>", "</s>"] + [f"<0x{i:02X}>" for i in range(256)]
    tok.train_from_iterator(SENTENCES, trainers.BpeTrainer(vocab_size=330, special_tokens=specials, show_progress=False))
    return tok


def _metaspace_tokenizer() -> Tokenizer:
    """Unigram with a Metaspace pre-tokeniser (the newer SentencePiece-style tokenizer.json)."""
    tok = Tokenizer(models.Unigram())
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="\u2581", prepend_scheme="always")
    tok.decoder = decoders.Metaspace(replacement="\u2581", prepend_scheme="always")
    trainer = trainers.UnigramTrainer(
        vocab_size=150, special_tokens=["<unk>", "<s>", "</s>"], unk_token="<unk>", show_progress=False
    )
    tok.train_from_iterator(SENTENCES, trainer)
    return tok


@pytest.fixture(params=["llama_style", "metaspace"])
def tokenizer_folder(request, tmp_path) -> tuple[Path, Tokenizer]:
    tok = _llama_style_tokenizer() if request.param == "llama_style" else _metaspace_tokenizer()
    assert tok.token_to_id("<s>") == 1
    tok.save(str(tmp_path / "tokenizer.json"))
    return tmp_path, tok


# ---------------------------------------------------------------------------- prompt
def test_build_prompt_is_the_official_string():
    text, (a, b) = build_prompt("Put the BOWL on the plate")
    assert text == "In: What action should the robot take to put the bowl on the plate?\nOut:"
    assert text[a:b] == "put the bowl on the plate"
    assert text[:a] == PROMPT_PREFIX and text[b:] == PROMPT_SUFFIX


def test_tokenizer_json_prompt_bos_and_instruction_mask(tokenizer_folder):
    folder, tok = tokenizer_folder
    proc = OFTProcessor.from_pretrained(folder)
    tp = proc.tokenize(TASK)
    assert tp.text == f"In: What action should the robot take to {TASK.lower()}?\nOut:"
    enc = tok.encode(tp.text, add_special_tokens=False)
    # BOS, then exactly the tokenizer's ids of the prompt, then the appended empty piece.
    assert tp.input_ids == [1, *enc.ids, EMPTY_PIECE_ID]
    mask = tp.instruction_mask
    assert len(mask) == len(tp.input_ids)
    assert mask[0] is False and mask[-1] is False
    inner = mask[1:-1]
    true_idx = [i for i, m in enumerate(inner) if m]
    assert tok.decode([enc.ids[i] for i in true_idx], skip_special_tokens=False).strip() == TASK.lower()
    # The task tokens form one contiguous run; everything before/after is the template.
    assert true_idx == list(range(true_idx[0], true_idx[-1] + 1))
    assert tok.decode(enc.ids[: true_idx[0]], skip_special_tokens=False).strip() == PROMPT_PREFIX.strip()
    assert tok.decode(enc.ids[true_idx[-1] + 1 :], skip_special_tokens=False) == PROMPT_SUFFIX


def test_tokenizer_json_batch_is_right_padded(tokenizer_folder):
    folder, _ = tokenizer_folder
    proc = OFTProcessor.from_pretrained(folder)
    out = proc.encode_text(["open the drawer", TASK])
    short, long_ = proc.tokenize("open the drawer"), proc.tokenize(TASK)
    n, t = len(short.input_ids), len(long_.input_ids)
    assert out["input_ids"].shape == (2, t) and out["input_ids"].dtype == torch.long
    assert out["attention_mask"].dtype == torch.long and out["instruction_mask"].dtype == torch.bool
    assert out["input_ids"][0, :n].tolist() == short.input_ids
    assert out["input_ids"][1].tolist() == long_.input_ids
    assert torch.all(out["input_ids"][0, n:] == 32000)
    assert out["attention_mask"][0].tolist() == [1] * n + [0] * (t - n)
    assert out["attention_mask"][1].tolist() == [1] * t
    assert out["instruction_mask"][0].tolist() == short.instruction_mask + [False] * (t - n)
    assert out["input_ids"][0, n - 1] == EMPTY_PIECE_ID  # before the pads, not after them


def test_append_empty_piece_can_be_turned_off(tokenizer_folder):
    folder, tok = tokenizer_folder
    proc = OFTProcessor.from_pretrained(folder, append_empty_piece=False)
    tp = proc.tokenize(TASK)
    assert tp.input_ids == [1, *tok.encode(tp.text, add_special_tokens=False).ids]


def test_pad_id_comes_from_config_json(tokenizer_folder):
    folder, _ = tokenizer_folder
    (folder / "config.json").write_text(json.dumps({"text_config": {"pad_token_id": 7}}))
    proc = OFTProcessor.from_pretrained(folder)
    assert proc.pad_token_id == 7
    assert OFTProcessor.from_pretrained(folder, pad_token_id=32000).pad_token_id == 32000


def test_sentencepiece_model_fallback(tmp_path):
    import sentencepiece as spm

    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(SENTENCES),
        model_prefix=str(tmp_path / "tokenizer"),
        vocab_size=320,
        model_type="bpe",
        byte_fallback=True,
        character_coverage=1.0,
        unk_id=0,
        bos_id=1,
        eos_id=2,
        pad_id=-1,
        normalization_rule_name="identity",
        remove_extra_whitespaces=False,
        minloglevel=2,
    )
    assert not (tmp_path / "tokenizer.json").exists()
    proc = OFTProcessor.from_pretrained(tmp_path)
    sp = spm.SentencePieceProcessor(model_file=str(tmp_path / "tokenizer.model"))
    task = "Put the bowl on the stove, then é"  # 'é' is not in the vocab: byte fallback
    tp = proc.tokenize(task)
    ids = sp.encode(tp.text)
    assert tp.input_ids == [1, *ids, EMPTY_PIECE_ID]
    inner = tp.instruction_mask[1:-1]
    true_idx = [i for i, m in enumerate(inner) if m]
    assert true_idx == list(range(true_idx[0], true_idx[-1] + 1))
    assert sp.decode([ids[i] for i in true_idx]) == task.lower()
    assert any(sp.is_byte(ids[i]) for i in true_idx)  # the byte pieces of 'é' (and ',') count
    assert sp.decode(ids[: true_idx[0]]) == PROMPT_PREFIX.strip()
    assert sp.decode(ids[true_idx[-1] + 1 :]) == PROMPT_SUFFIX


def test_missing_tokenizer_files_raise_file_not_found(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError) as err:
        OFTProcessor.from_pretrained(tmp_path)
    msg = str(err.value)
    assert str(tmp_path) in msg and "tokenizer.json" in msg and "tokenizer.model" in msg
    with pytest.raises(FileNotFoundError, match="does not exist"):
        OFTProcessor.from_pretrained(tmp_path / "nope")


def test_corrupt_tokenizer_json_names_the_file(tmp_path):
    (tmp_path / "tokenizer.json").write_text("{not json")
    with pytest.raises(ValueError, match="tokenizer.json"):
        OFTProcessor.from_pretrained(tmp_path)


# ---------------------------------------------------------------------------- synthetic
def test_synthetic_ids_range_determinism_and_mask():
    proc = OFTProcessor.synthetic()
    tp = proc.tokenize("Pick up the black bowl, then stop")
    assert tp.input_ids[0] == 1 and tp.input_ids[-1] == EMPTY_PIECE_ID
    body = tp.input_ids[1:-1]
    assert all(3 <= i < 32064 and i not in (EMPTY_PIECE_ID, 32000) for i in body)
    assert OFTProcessor.synthetic().tokenize("pick UP the black bowl, then stop").input_ids == tp.input_ids
    # words and punctuation of the task: pick up the black bowl , then stop -> 8 tokens
    assert sum(tp.instruction_mask) == 8
    small = OFTProcessor.synthetic(vocab_size=64, pad_token_id=63, append_empty_piece=False)
    ids = small.tokenize("a much longer instruction with many different words in it").input_ids
    assert ids[0] == 1 and all(3 <= i < 63 for i in ids[1:])


def test_synthetic_rejects_bad_sizes():
    with pytest.raises(ValueError, match="vocab_size"):
        OFTProcessor.synthetic(vocab_size=4)
    with pytest.raises(ValueError, match="pad_token_id"):
        OFTProcessor.synthetic(vocab_size=1000)  # default pad id 32000 does not fit
    with pytest.raises(ValueError, match="append_empty_piece=False"):
        OFTProcessor.synthetic(vocab_size=1000, pad_token_id=0)  # no id 29871


# ---------------------------------------------------------------------------- full call
@pytest.fixture(scope="module")
def frames(tf_frames: dict) -> dict[str, np.ndarray]:
    return tf_frames


def test_call_matches_tf_pipeline_and_view_order(frames):
    proc = OFTProcessor.synthetic()
    raw_agent = frames["libero_goal_agentview_input"][::-1, ::-1]  # env frames are upside down
    raw_wrist = frames["libero_goal_wrist_input"][::-1, ::-1]
    out = proc([[raw_agent, raw_wrist]], ["open the top drawer"])
    pv = out["pixel_values"]
    assert pv.shape == (1, 12, 224, 224) and pv.dtype == torch.float32
    std = torch.tensor(im.DINOV2_STD).view(3, 1, 1)
    mean = torch.tensor(im.DINOV2_MEAN).view(3, 1, 1)
    for view, key in ((0, "libero_goal_agentview_cropped"), (1, "libero_goal_wrist_cropped")):
        dino = pv[0, 6 * view : 6 * view + 3]
        siglip = pv[0, 6 * view + 3 : 6 * view + 6]
        pixels = (dino * std + mean) * 255.0
        ref = torch.from_numpy(frames[key]).permute(2, 0, 1).float()
        assert (pixels - ref).abs().max() <= 1.0 + 1e-3
        assert ((siglip * 0.5 + 0.5) * 255.0 - ref).abs().max() <= 1.0 + 1e-3


def test_call_single_sample_equals_batch_of_one_and_batch_rows():
    rng = np.random.default_rng(0)
    a = [rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(2)]
    b = [rng.integers(0, 256, (256, 256, 3), dtype=np.uint8) for _ in range(2)]
    proc = OFTProcessor.synthetic()
    single = proc(a, "Put the bowl on the plate")
    assert single["input_ids"].shape[0] == 1
    batch = proc([a, b], ["Put the bowl on the plate", "open the drawer"])
    assert batch["pixel_values"].shape == (2, 12, 224, 224)
    torch.testing.assert_close(batch["pixel_values"][:1], single["pixel_values"], rtol=0, atol=0)
    n = single["input_ids"].shape[1]
    assert torch.equal(batch["input_ids"][0, :n], single["input_ids"][0])
    assert batch["instruction_mask"].dtype == torch.bool


def test_call_errors():
    proc = OFTProcessor.synthetic(num_images=None)
    f = np.zeros((256, 256, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match="batch size mismatch"):
        proc([[f, f]], ["a", "b"])
    with pytest.raises(ValueError, match="non-empty"):
        proc([f, f], "   ")
    with pytest.raises(ValueError, match="non-empty"):
        proc([[f]], [""])
    with pytest.raises(ValueError, match=r"images\[0\]\[1\] must have dtype uint8"):
        proc([f, f.astype(np.float32)], "go")
    with pytest.raises(ValueError, match=r"images\[0\]\[0\] must have 3 \(RGB\) channels"):
        proc([np.zeros((256, 256, 4), np.uint8)], "go")
    with pytest.raises(ValueError, match=r"images\[0\]\[0\] must have shape"):
        proc([np.zeros((256, 256), np.uint8)], "go")
    with pytest.raises(ValueError, match="same views"):
        proc([[f, f], [f]], ["go", "go"])
    with pytest.raises(ValueError, match="list of frames"):
        proc([f, f], ["go", "go"])  # frames given where view lists are expected
    with pytest.raises(ValueError, match="instructions must be"):
        proc([[f]], 5)
    with pytest.raises(ValueError, match="instruction must be a str"):
        proc([[f]], [5])
    with pytest.raises(ValueError, match="num_images=2"):
        OFTProcessor.synthetic(num_images=2)([f], "go")
