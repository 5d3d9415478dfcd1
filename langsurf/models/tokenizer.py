"""CLIP's text tokenizer: byte-level BPE from a `tokenizer.json` (HF `tokenizers`) to fixed-length token ids."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tokenizers import Tokenizer

from langsurf.errors import LangsurfError


class ClipTokenizer:
    """Text -> [1, context_length] int64 ids: BOS, the BPE tokens (truncated to fit), EOS, then padding.

    The special tokens are added here rather than by the tokenizer's post-processor, so that any CLIP
    tokenizer.json (OpenAI's, open_clip's, a tiny test one) gives the layout the text graph expects.
    """

    def __init__(self, tokenizer: Tokenizer, bos_id: int, eos_id: int, pad_id: int, context_length: int) -> None:
        self._tokenizer = tokenizer
        self.bos_id, self.eos_id, self.pad_id = bos_id, eos_id, pad_id
        self.context_length = context_length

    @classmethod
    def from_file(cls, path: Path, bos_id: int, eos_id: int, pad_id: int, context_length: int) -> ClipTokenizer:
        if not path.is_file():
            raise LangsurfError(f"{path}: tokenizer missing; write the folder with `langsurf models export clip`")
        try:
            tokenizer = Tokenizer.from_file(str(path))
        except Exception as e:  # tokenizers raises a bare Exception on unreadable JSON
            raise LangsurfError(f"{path}: not a readable tokenizer.json ({e}); export the folder again") from e
        return cls(tokenizer, bos_id, eos_id, pad_id, context_length)

    def encode(self, text: str) -> np.ndarray:
        """text -> input_ids [1, context_length] int64. Raises LangsurfError for text without any token."""
        tokens = self._tokenizer.encode(text, add_special_tokens=False).ids
        if not tokens:
            raise LangsurfError(f"text {text!r} has no tokens the CLIP tokenizer can embed; give a word or a phrase")
        tokens = tokens[: self.context_length - 2]  # CLIP truncates long prompts; EOS stays last
        ids = np.full((1, self.context_length), self.pad_id, dtype=np.int64)
        ids[0, : len(tokens) + 2] = [self.bos_id, *tokens, self.eos_id]
        return ids
