"""Prompt tokenizers: GPT-NeoX-20B BPE (the paper's, from a tokenizer.json) or built-in UTF-8 bytes.

The model's config records which tokenizer it was trained with. Token ids of one tokenizer are meaningless
to an embedding trained with the other, so a fall-back from GPT-NeoX to bytes is logged as a warning.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Protocol

log = logging.getLogger(__name__)

TOKENIZER_ENV = "MAMBATRACK_TOKENIZER_JSON"
BYTE_VOCAB = 256


class Tokenizer(Protocol):
    name: str

    def encode(self, text: str) -> list[int]: ...


class ByteTokenizer:
    """UTF-8 bytes as ids 0..255: needs no file, covers every language, vocab of 256."""

    name = "byte"

    def encode(self, text: str) -> list[int]:
        return list(text.encode("utf-8"))


class GPTNeoXTokenizer:
    """GPT-NeoX-20B BPE via the `tokenizers` library, without special tokens ("Hello world" -> [12092, 1533])."""

    name = "gpt-neox-20b"

    def __init__(self, path: str | Path) -> None:
        from tokenizers import Tokenizer as HFTokenizer  # optional dependency (extra "tokenizer")

        self.path = Path(path)
        self._tok = HFTokenizer.from_file(str(self.path))

    def encode(self, text: str) -> list[int]:
        return self._tok.encode(text, add_special_tokens=False).ids


def _tokenizer_file(configured: str) -> Path | None:
    for candidate in (configured, os.environ.get(TOKENIZER_ENV, "")):
        if candidate:
            path = Path(candidate).expanduser()
            if path.is_file():
                return path
            log.warning("tokenizer.json not found at %s", path)
    return None


def make_tokenizer(kind: str, path: str = "", vocab_size: int | None = None) -> Tokenizer:
    """The tokenizer a model was configured with; logs one line saying which one is in use.

    `kind`: "gpt-neox-20b" (file from `path`, else $MAMBATRACK_TOKENIZER_JSON) or "byte".
    """
    if kind == "gpt-neox-20b":
        file = _tokenizer_file(path)
        reason = f"no tokenizer.json (set tokenizer_path or ${TOKENIZER_ENV})"
        if file is not None:
            try:
                tok = GPTNeoXTokenizer(file)
                log.info("tokenizer: GPT-NeoX-20B BPE from %s", file)
                return tok
            except ImportError:
                reason = "the 'tokenizers' package is not installed (pip install tokenizers)"
        log.warning("tokenizer: model was trained with GPT-NeoX-20B but %s; falling back to byte-level ids, "
                    "so language prompts will NOT mean what they meant in training", reason)
        return ByteTokenizer()
    if kind == "byte":
        if vocab_size is not None and vocab_size < BYTE_VOCAB:
            raise ValueError(f"byte tokenizer needs lm_vocab >= {BYTE_VOCAB}, got {vocab_size}")
        log.info("tokenizer: built-in byte-level (UTF-8 bytes, vocab %d)", BYTE_VOCAB)
        return ByteTokenizer()
    raise ValueError(f"unknown tokenizer {kind!r}: use 'gpt-neox-20b' or 'byte'")
