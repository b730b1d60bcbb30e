"""OpenVLA-OFT processor: the exact LIBERO prompt, its tokens, and the pixel values.

Turns raw LIBERO camera frames and task strings into what the model's low-level entry reads:
``input_ids``/``attention_mask`` (right-padded with the pad id), ``instruction_mask`` (which
tokens are the task text, for compression methods that score visual tokens against the
instruction) and ``pixel_values`` (two towers x V views, see :mod:`.image`).

Token conventions (documented once, relied upon by the model):

* every row starts with BOS (id 1) and, by default, ends with the empty SentencePiece
  token 29871 that the official ``predict_action`` appends when it is missing; with
  ``append_empty_piece=True`` (the default) the model's "append if missing" is a no-op, and
  padded rows stay well-formed (the 29871 sits before the pads, not after them);
* ``instruction_mask`` is True on the tokens whose characters overlap the task text. BOS,
  the template ("In: What action should the robot take to", "?\\nOut:") and the appended
  29871 are False. It is computed from character offsets, so SentencePiece merges across
  the template/task boundary (e.g. "▁pick" including the separating space) are handled: a
  token holding any task character counts as instruction.

Tokenizers are read from local files only (no hub access): ``tokenizer.json`` through
``tokenizers``, else ``tokenizer.model`` through ``sentencepiece``.
"""

from __future__ import annotations

import bisect
import json
import re
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np
import torch

from team_vla.models.prismatic.image import (
    IMAGE_SIZE,
    TOWER_NORMS,
    TowerNorm,
    check_frame,
    libero_pipeline,
    normalize_for_towers,
    official_server_frame,
    processor_frame,
)
from team_vla.models.prismatic.preprocessor_config import FILE_NAME as PREPROCESSOR_CONFIG
from team_vla.models.prismatic.preprocessor_config import read_tower_norms

__all__ = [
    "PROMPT_PREFIX",
    "PROMPT_SUFFIX",
    "BOS_TOKEN_ID",
    "PAD_TOKEN_ID",
    "EMPTY_PIECE_ID",
    "build_prompt",
    "OFTProcessor",
]

PROMPT_PREFIX = "In: What action should the robot take to "
PROMPT_SUFFIX = "?\nOut:"
BOS_TOKEN_ID = 1
EOS_TOKEN_ID = 2
PAD_TOKEN_ID = 32000
EMPTY_PIECE_ID = 29871  # SentencePiece "▁" alone: the official prompt's last token
TOKENIZER_FILES = ("tokenizer.json", "tokenizer.model")
#: what :meth:`OFTProcessor.encode_images` can take its frames to be
IMAGE_PIPELINES = ("libero", "prepared", "processor")


def build_prompt(instruction: str) -> tuple[str, tuple[int, int]]:
    """The official LIBERO prompt for ``instruction`` and the character span of the task in it."""
    if not isinstance(instruction, str):
        raise ValueError(f"instruction must be a str, got {type(instruction).__name__}")
    if not instruction.strip():
        raise ValueError(f"instruction must be a non-empty task description, got {instruction!r}")
    task = instruction.lower()
    start = len(PROMPT_PREFIX)
    return f"{PROMPT_PREFIX}{task}{PROMPT_SUFFIX}", (start, start + len(task))


# ---------------------------------------------------------------------------- text encoders
class TextEncoder(Protocol):
    """Turns text into token ids plus per-token character offsets, without special tokens."""

    bos_id: int

    def encode(self, text: str) -> tuple[list[int], list[tuple[int, int]]]: ...


class _TokenizersEncoder:
    """A ``tokenizers.Tokenizer`` (``tokenizer.json``, the format released checkpoints ship)."""

    def __init__(self, tokenizer: Any) -> None:
        self._tok = tokenizer
        self._tok.no_truncation()
        self._tok.no_padding()
        bos = self._tok.token_to_id("<s>")
        self.bos_id = BOS_TOKEN_ID if bos is None else int(bos)

    def encode(self, text: str) -> tuple[list[int], list[tuple[int, int]]]:
        enc = self._tok.encode(text, add_special_tokens=False)
        return list(enc.ids), [tuple(o) for o in enc.offsets]


class _SentencePieceEncoder:
    """A SentencePiece ``tokenizer.model``; offsets are recovered by aligning piece bytes.

    SentencePiece only gives offsets through protobuf, so we rebuild them: with an identity
    normaliser (Llama's), the pieces' surface bytes ("▁" -> space, ``<0xNN>`` -> one byte)
    concatenate to the text, plus one leading space for the dummy prefix.
    """

    def __init__(self, path: Path) -> None:
        try:
            import sentencepiece
        except ImportError as err:  # pragma: no cover - depends on the environment
            raise ImportError(
                f"reading {path} needs the 'sentencepiece' package (pip install sentencepiece); "
                "a tokenizer.json next to it is read without it"
            ) from err
        self._path = path
        self._sp = sentencepiece.SentencePieceProcessor(model_file=str(path))
        bos = self._sp.bos_id()
        self.bos_id = BOS_TOKEN_ID if bos < 0 else int(bos)

    def _surface(self, token_id: int) -> bytes:
        piece = self._sp.id_to_piece(token_id)
        if self._sp.is_byte(token_id):
            return bytes([int(piece[3:-1], 16)])
        return piece.replace("\u2581", " ").encode("utf-8")

    def encode(self, text: str) -> tuple[list[int], list[tuple[int, int]]]:
        ids = [int(i) for i in self._sp.encode(text)]
        surfaces = [self._surface(i) for i in ids]
        raw = text.encode("utf-8")
        joined = b"".join(surfaces)
        shift = len(joined) - len(raw)
        if shift not in (0, 1) or joined[shift:] != raw:
            raise ValueError(
                f"{self._path}: cannot align token pieces with the text {text!r} (the model's "
                "normaliser changes the text); use the checkpoint's tokenizer.json instead"
            )
        char_starts = []
        pos = 0
        for ch in text:
            char_starts.append(pos)
            pos += len(ch.encode("utf-8"))
        char_starts.append(pos)
        offsets: list[tuple[int, int]] = []
        cursor = -shift
        for s in surfaces:
            b0, b1 = max(cursor, 0), max(cursor + len(s), 0)
            c0 = bisect.bisect_right(char_starts, b0) - 1
            c1 = bisect.bisect_left(char_starts, b1)
            offsets.append((min(c0, len(text)), min(c1, len(text))) if b1 > b0 else (c0, c0))
            cursor += len(s)
        return ids, offsets


class _HashEncoder:
    """Deterministic synthetic tokenizer for random-weight models: words hashed to ids.

    Words, punctuation and newlines (each with its leading spaces, like SentencePiece's "▁")
    map to ``3 + crc32(token) % (vocab_size - 3)``, stepping past reserved ids (BOS/EOS/unk,
    the pad id and 29871), so prompts look like real ones to the model (BOS first, 29871
    last, nothing reserved in between).
    """

    _TOKEN = re.compile(r"\s*\w+|\s*[^\w\s]|\s+")

    def __init__(self, vocab_size: int, reserved: set[int]) -> None:
        self.bos_id = BOS_TOKEN_ID
        self._vocab_size = vocab_size
        self._reserved = {i for i in reserved if 0 <= i < vocab_size} | {0, 1, 2}

    def _id(self, token: str) -> int:
        span = self._vocab_size - 3
        idx = zlib.crc32(token.encode("utf-8")) % span
        while idx + 3 in self._reserved:
            idx = (idx + 1) % span
        return idx + 3

    def encode(self, text: str) -> tuple[list[int], list[tuple[int, int]]]:
        ids, offsets = [], []
        for m in self._TOKEN.finditer(text):
            ids.append(self._id(m.group()))
            offsets.append((m.start(), m.end()))
        return ids, offsets


# ---------------------------------------------------------------------------- processor
@dataclass(frozen=True)
class TokenizedPrompt:
    """One prompt's ids (BOS first) and its per-token instruction flags."""

    text: str
    input_ids: list[int]
    instruction_mask: list[bool]


def _check_int(value: Any, name: str, low: int, high: int | None = None) -> int:
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
    if not ok or value < low or (high is not None and value >= high):
        bound = f"in [{low}, {high})" if high is not None else f">= {low}"
        raise ValueError(f"{name} must be an int {bound}, got {value!r}")
    return int(value)


class OFTProcessor:
    """Prompt, tokens and pixel values for OpenVLA-OFT on LIBERO.

    Args:
        encoder: the text encoder (use :meth:`from_pretrained` or :meth:`synthetic`).
        pad_token_id: id used to right-pad ``input_ids`` (the checkpoint's, 32000).
        append_empty_piece: append 29871 to every prompt, as the official model does.
        image_size: side of the images the towers read.
        center_crop: apply the 90 %-area centre crop (the official LIBERO eval does).
        num_images: if set, the number of views every sample must have.
        tower_norms: (mean, std) per tower, DINOv2 then SigLIP (from the checkpoint's
            ``preprocessor_config.json`` when it has one).
    """

    def __init__(
        self,
        encoder: TextEncoder,
        pad_token_id: int = PAD_TOKEN_ID,
        append_empty_piece: bool = True,
        image_size: int = IMAGE_SIZE,
        center_crop: bool = True,
        num_images: int | None = None,
        tower_norms: tuple[TowerNorm, ...] = TOWER_NORMS,
    ) -> None:
        self.encoder = encoder
        self.tower_norms = tuple(tower_norms)
        self.pad_token_id = _check_int(pad_token_id, "pad_token_id", 0)
        self.bos_token_id = int(encoder.bos_id)
        self.append_empty_piece = bool(append_empty_piece)
        self.image_size = _check_int(image_size, "image_size", 1)
        self.center_crop = bool(center_crop)
        self.num_images = None if num_images is None else _check_int(num_images, "num_images", 1)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_pretrained(cls, folder: str | Path, pad_token_id: int | None = None, **kwargs: Any) -> "OFTProcessor":
        """Load the tokenizer of a local checkpoint folder (never the network).

        Reads ``tokenizer.json`` (preferred) or ``tokenizer.model``. ``pad_token_id`` defaults
        to the folder's ``config.json`` value, else 32000. The image normalisation comes from
        ``preprocessor_config.json`` when present (a ValueError names any setting that
        disagrees with the towers). Other keyword arguments go to the constructor.
        """
        folder = Path(folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"checkpoint folder {str(folder)!r} does not exist or is not a folder")
        json_path, model_path = (folder / name for name in TOKENIZER_FILES)
        if json_path.is_file():
            import tokenizers

            try:
                encoder: TextEncoder = _TokenizersEncoder(tokenizers.Tokenizer.from_file(str(json_path)))
            except Exception as err:
                raise ValueError(f"{json_path} is not a valid tokenizers file: {err}") from err
        elif model_path.is_file():
            try:
                encoder = _SentencePieceEncoder(model_path)
            except (ImportError, ValueError):
                raise
            except Exception as err:
                raise ValueError(f"{model_path} is not a valid SentencePiece model: {err}") from err
        else:
            raise FileNotFoundError(
                f"no tokenizer in {str(folder)!r}: looked for {', '.join(TOKENIZER_FILES)} "
                "(copy them from the released checkpoint)"
            )
        if pad_token_id is None:
            pad_token_id = cls._pad_id_from_config(folder / "config.json")
        settings = folder / PREPROCESSOR_CONFIG
        if settings.is_file() and "tower_norms" not in kwargs:
            kwargs["tower_norms"] = read_tower_norms(settings, kwargs.get("image_size", IMAGE_SIZE))
        return cls(encoder, pad_token_id=pad_token_id, **kwargs)

    @staticmethod
    def _pad_id_from_config(path: Path) -> int:
        """The checkpoint's ``pad_token_id`` (top level or in ``text_config``), else 32000."""
        if not path.is_file():
            return PAD_TOKEN_ID
        try:
            config = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"{path} is not valid JSON: {err}") from err
        value = config.get("pad_token_id", (config.get("text_config") or {}).get("pad_token_id"))
        return PAD_TOKEN_ID if value is None else int(value)

    @classmethod
    def synthetic(cls, vocab_size: int = 32064, pad_token_id: int = PAD_TOKEN_ID, **kwargs: Any) -> "OFTProcessor":
        """A processor with a deterministic, file-free tokenizer (tests, random-weight models).

        Ids fall in [3, vocab_size) and avoid 0, 1, 2, 29871 and the pad id. A vocabulary
        smaller than 29872 needs ``append_empty_piece=False``.
        """
        vocab_size = _check_int(vocab_size, "vocab_size", 16)
        pad_token_id = _check_int(pad_token_id, "pad_token_id", 0, vocab_size)
        if kwargs.get("append_empty_piece", True) and vocab_size <= EMPTY_PIECE_ID:
            raise ValueError(
                f"vocab_size={vocab_size} has no id {EMPTY_PIECE_ID} for the appended empty piece: "
                f"use vocab_size > {EMPTY_PIECE_ID} or append_empty_piece=False"
            )
        encoder = _HashEncoder(vocab_size, reserved={EMPTY_PIECE_ID, pad_token_id})
        return cls(encoder, pad_token_id=pad_token_id, **kwargs)

    # ------------------------------------------------------------------ text
    def tokenize(self, instruction: str) -> TokenizedPrompt:
        """Token ids of one prompt (BOS first) and which of them are the task text."""
        text, (task_start, task_end) = build_prompt(instruction)
        ids, offsets = self.encoder.encode(text)
        mask = [s < task_end and e > task_start and e > s for s, e in offsets]
        ids = [self.bos_token_id, *ids]
        mask = [False, *mask]
        if self.append_empty_piece and ids[-1] != EMPTY_PIECE_ID:
            ids.append(EMPTY_PIECE_ID)
            mask.append(False)
        return TokenizedPrompt(text=text, input_ids=ids, instruction_mask=mask)

    def encode_text(self, instructions: Sequence[str]) -> dict[str, torch.Tensor]:
        """Right-padded ``input_ids`` (B, T) long, ``attention_mask`` (B, T) long, ``instruction_mask`` (B, T) bool."""
        if isinstance(instructions, str) or not isinstance(instructions, Sequence) or len(instructions) == 0:
            raise ValueError(f"instructions must be a non-empty list of str, got {instructions!r}")
        prompts = []
        for i, ins in enumerate(instructions):
            try:
                prompts.append(self.tokenize(ins))
            except ValueError as err:
                raise ValueError(f"instructions[{i}]: {err}") from err
        length = max(len(p.input_ids) for p in prompts)
        batch = len(prompts)
        input_ids = torch.full((batch, length), self.pad_token_id, dtype=torch.long)
        attention_mask = torch.zeros((batch, length), dtype=torch.long)
        instruction_mask = torch.zeros((batch, length), dtype=torch.bool)
        for row, p in enumerate(prompts):
            n = len(p.input_ids)
            input_ids[row, :n] = torch.tensor(p.input_ids, dtype=torch.long)
            attention_mask[row, :n] = 1
            instruction_mask[row, :n] = torch.tensor(p.instruction_mask, dtype=torch.bool)
        return {"input_ids": input_ids, "attention_mask": attention_mask, "instruction_mask": instruction_mask}

    # ------------------------------------------------------------------ images
    def encode_images(self, images: Sequence[Sequence[np.ndarray]], pipeline: str = "libero") -> torch.Tensor:
        """(B, 6 * V, S, S) float32 pixel values from camera frames (batch of view lists).

        ``pipeline`` says what the frames are and so which steps run before
        :func:`.image.normalize_for_towers` (views keep their order: agent view, then wrist):

        * ``"libero"``: raw env frames; the whole LIBERO pipeline (:func:`.image.libero_pipeline`,
          rotation included), as the official evals;
        * ``"prepared"``: what the official OpenVLA-OFT client sends (already rotated and resized
          to S x S): only that server's steps (:func:`.image.official_server_frame`);
        * ``"processor"``: any RGB frame, through the HF processor alone
          (:func:`.image.processor_frame`), as the official OpenVLA ``deploy.py`` server.
        """
        if pipeline not in IMAGE_PIPELINES:
            raise ValueError(f"pipeline must be one of {list(IMAGE_PIPELINES)}, got {pipeline!r}")
        if not isinstance(images, (list, tuple)) or len(images) == 0:
            raise ValueError(f"images must be a non-empty list (batch) of lists of frames, got {type(images).__name__}")
        per_sample = []
        views = None
        for b, sample in enumerate(images):
            if isinstance(sample, np.ndarray) and sample.ndim == 4:
                sample = list(sample)
            if not isinstance(sample, (list, tuple)):
                raise ValueError(
                    f"images[{b}] must be a list of frames (one per view), got {type(sample).__name__}"
                    + (f" of shape {tuple(sample.shape)}" if hasattr(sample, "shape") else "")
                )
            if len(sample) == 0:
                raise ValueError(f"images[{b}] has no views; expected at least one frame")
            if views is None:
                views = len(sample)
            elif len(sample) != views:
                raise ValueError(f"images[{b}] has {len(sample)} views but images[0] has {views}; all samples need the same views")
            if self.num_images is not None and len(sample) != self.num_images:
                raise ValueError(f"images[{b}] has {len(sample)} views; this processor expects num_images={self.num_images}")
            chans = []
            for v, frame in enumerate(sample):
                frame = check_frame(frame, name=f"images[{b}][{v}]")
                if pipeline == "prepared":
                    processed = official_server_frame(frame, self.image_size, self.center_crop, name=f"images[{b}][{v}]")
                elif pipeline == "processor":
                    processed = processor_frame(frame, self.image_size)
                else:
                    processed = libero_pipeline(frame, self.image_size, center_crop=self.center_crop)
                chans.append(normalize_for_towers(processed, size=self.image_size, norms=self.tower_norms))
            per_sample.append(torch.cat(chans, dim=0))
        return torch.stack(per_sample, dim=0)

    # ------------------------------------------------------------------ both
    def __call__(
        self, images: Sequence[Any], instructions: str | Sequence[str]
    ) -> dict[str, torch.Tensor]:
        """Model inputs for a batch (list of view lists + list of str) or one sample (views + str).

        Returns ``input_ids`` (B, T) long, ``attention_mask`` (B, T) long, ``instruction_mask``
        (B, T) bool and ``pixel_values`` (B, 6 * V, S, S) float32.
        """
        if isinstance(instructions, str):
            images = [images]
            instructions = [instructions]
        if not isinstance(instructions, (list, tuple)):
            raise ValueError(f"instructions must be a str or a list of str, got {type(instructions).__name__}")
        if not isinstance(images, (list, tuple)):
            raise ValueError(f"images must be a list (batch) of lists of frames, got {type(images).__name__}")
        if len(images) != len(instructions):
            raise ValueError(
                f"batch size mismatch: {len(images)} image samples but {len(instructions)} instructions"
            )
        out = self.encode_text(instructions)
        out["pixel_values"] = self.encode_images(images)
        return out
