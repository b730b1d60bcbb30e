"""The pi0 prompt: PaliGemma's SentencePiece ``tokenizer.model`` and openpi's formatting.

openpi (``models/tokenizer.py``) cleans the task text (strip; ``_`` and ``\\n`` become spaces;
case kept), encodes it with BOS, appends ``encode("\\n")``, right-pads with 0 to
``max_token_len`` (48 for pi0, 200 for pi0.5) and truncates longer prompts. The official
file is ``gs://big_vision/paligemma_tokenizer.model`` (4,264,023 bytes, sha256 ``8986bb4f...``)
or the gated HF ``google/paligemma-3b-pt-224``: it cannot be downloaded here, so a checkpoint
folder must hold ``tokenizer.model`` or the caller passes the file (``--tokenizer FILE``).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

__all__ = ["Pi0Tokenizer", "clean_prompt", "format_prompt", "PROMPT_STYLES", "PALIGEMMA_TOKENIZER_SHA256"]

#: ``openpi``: BOS + encode(cleaned text) + encode("\\n") (openpi pi0 / pi05_libero);
#: ``lerobot_pi0``: BOS + encode(text + "\\n"), uncleaned, one call (LeRobot ``Pi0NewLineProcessor``);
#: ``state``: BOS + encode("Task: {cleaned}, State: {bins};\\nAction: ") (pi0.5 with the state in the prompt).
PROMPT_STYLES = ("openpi", "lerobot_pi0", "state")

PALIGEMMA_TOKENIZER_SHA256 = "8986bb4f423f07f8c7f70d0dbe3526fb2316056c17bae71b1ea975e77a168fc6"


def clean_prompt(text: str) -> str:
    if not isinstance(text, str):
        raise ValueError(f"instruction must be a str, got {type(text).__name__}")
    return text.strip().replace("_", " ").replace("\n", " ")


def format_prompt(text: str, style: str, bins: list[int] | None = None) -> tuple[str, tuple[int, int]]:
    """The string one encode call gets for ``lerobot_pi0`` / ``state`` prompts, and the
    character span of the task text in it (its tokens get the ``INSTRUCTION`` role)."""
    if not isinstance(text, str):
        raise ValueError(f"instruction must be a str, got {type(text).__name__}")
    if style == "lerobot_pi0":
        return (text if text.endswith("\n") else text + "\n"), (0, len(text.rstrip("\n")))
    if style == "state":
        if bins is None:
            raise ValueError("the state prompt needs the discretised state (bins)")
        cleaned = clean_prompt(text)
        head = "Task: "
        state = " ".join(str(int(b)) for b in bins)
        return f"{head}{cleaned}, State: {state};\nAction: ", (len(head), len(head) + len(cleaned))
    raise ValueError(f"prompt style must be one of {PROMPT_STYLES[1:]} here, got {style!r}")


def _check_style(style: str, n: int, bins: list[list[int]] | None) -> None:
    if style not in PROMPT_STYLES:
        raise ValueError(f"prompt style must be one of {PROMPT_STYLES}, got {style!r}")
    if style == "state" and (bins is None or len(bins) != n):
        raise ValueError(f"the state prompt needs one row of state bins per instruction ({n})")


class Pi0Tokenizer:
    """SentencePiece prompt encoder with openpi's pi0 format and the instruction roles."""

    def __init__(self, path: str | Path, max_token_len: int) -> None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"tokenizer file {path} not found: pi0 needs PaliGemma's SentencePiece tokenizer.model "
                f"(sha256 {PALIGEMMA_TOKENIZER_SHA256[:12]}...) in the checkpoint folder or via --tokenizer FILE"
            )
        try:
            import sentencepiece
        except ImportError as e:  # pragma: no cover - declared dependency
            raise ImportError("reading tokenizer.model needs the 'sentencepiece' package") from e
        try:
            self._sp = sentencepiece.SentencePieceProcessor(model_file=str(path))
        except (RuntimeError, OSError) as e:
            raise ValueError(f"{path} is not a SentencePiece model: {e}") from e
        self.path = path
        self.max_token_len = max_token_len
        self.newline = self._sp.encode("\n")

    @property
    def vocab_size(self) -> int:
        return int(self._sp.vocab_size())

    def _encode_one(self, prompt: str, span: tuple[int, int]) -> tuple[list[int], list[bool]]:
        """BOS + one encode call; a piece is task text if its bytes overlap the span's."""
        lo, hi = (len(prompt[: i].encode("utf-8")) for i in span)
        pieces = self._sp.encode(prompt, out_type="proto").pieces
        return [self._sp.bos_id()] + [p.id for p in pieces], [False] + [p.begin < hi and p.end > lo for p in pieces]

    def encode(
        self, instructions: list[str], style: str = "openpi", bins: list[list[int]] | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``(tokens, token_masks, instruction_mask)``, each (B, max_token_len), right-padded with 0.

        ``style``: one of :data:`PROMPT_STYLES`; ``bins``: the discretised state per sample
        (``state`` style). ``instruction_mask`` is True on the task-text ids (not BOS, not the
        closing ``"\\n"``, not the template words).
        """
        n = len(instructions)
        _check_style(style, n, bins)
        tokens = torch.zeros(n, self.max_token_len, dtype=torch.long)
        masks = torch.zeros(n, self.max_token_len, dtype=torch.bool)
        instr = torch.zeros(n, self.max_token_len, dtype=torch.bool)
        for b, text in enumerate(instructions):
            if style == "openpi":
                body = self._sp.encode(clean_prompt(text))
                ids = [self._sp.bos_id()] + body + list(self.newline)
                is_text = [False] + [True] * len(body) + [False] * len(self.newline)
            else:
                ids, is_text = self._encode_one(*format_prompt(text, style, bins[b] if bins is not None else None))
            ids, is_text = ids[: self.max_token_len], is_text[: self.max_token_len]
            tokens[b, : len(ids)] = torch.tensor(ids)
            masks[b, : len(ids)] = True
            instr[b, : len(ids)] = torch.tensor(is_text)
        return tokens, masks, instr


class SyntheticTokenizer:
    """A file-free stand-in for random-weight test models: words hashed into the vocabulary.

    Same interface and format as :class:`Pi0Tokenizer` (BOS 2, task ids, closing ``"\\n"``
    id 108), so the eval pipeline runs end to end without PaliGemma's tokenizer file.
    """

    def __init__(self, vocab_size: int, max_token_len: int) -> None:
        if vocab_size <= 109:
            raise ValueError(f"vocab_size must be > 109 for the synthetic tokenizer, got {vocab_size}")
        self._vocab, self.max_token_len, self.newline = vocab_size, max_token_len, [108]
        self.path = None

    @property
    def vocab_size(self) -> int:
        return self._vocab

    def _word(self, w: str) -> int:
        import zlib

        return 109 + zlib.crc32(w.encode()) % (self._vocab - 109)

    def encode(
        self, instructions: list[str], style: str = "openpi", bins: list[list[int]] | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        n = len(instructions)
        _check_style(style, n, bins)
        tokens = torch.zeros(n, self.max_token_len, dtype=torch.long)
        masks = torch.zeros_like(tokens, dtype=torch.bool)
        instr = torch.zeros_like(masks)
        for b, text in enumerate(instructions):
            words = (clean_prompt(text) if style != "lerobot_pi0" else text).split()
            body = [self._word(w) for w in words]
            if style == "state":
                head = [self._word("Task:")]
                tail = [self._word(str(int(v))) for v in bins[b]] + self.newline + [self._word("Action:")]  # type: ignore[index]
                ids, is_text = [2] + head + body + tail, [False] * (1 + len(head)) + [True] * len(body) + [False] * len(tail)
            else:
                ids, is_text = [2] + body + self.newline, [False] + [True] * len(body) + [False]
            ids, is_text = ids[: self.max_token_len], is_text[: self.max_token_len]
            tokens[b, : len(ids)] = torch.tensor(ids)
            masks[b, : len(ids)] = True
            instr[b, : len(ids)] = torch.tensor(is_text)
        return tokens, masks, instr
