"""Byte-level tokenizer of instructions: UTF-8 bytes + 1, 0 is padding (vocabulary 257)."""
from __future__ import annotations

import numpy as np

VOCAB_SIZE = 257


def tokenize(text: str, max_len: int) -> np.ndarray:
    """(max_len,) int32 byte ids; longer instructions are truncated."""
    if not isinstance(text, str):
        raise ValueError(f"instruction: expected a str, got {type(text).__name__}")
    ids = np.frombuffer(text.encode("utf-8"), dtype=np.uint8)[:max_len].astype(np.int32) + 1
    return np.pad(ids, (0, max_len - ids.size))


def tokenize_batch(texts, max_len: int) -> np.ndarray:
    """(N, max_len) int32."""
    return np.stack([tokenize(t, max_len) for t in texts])
