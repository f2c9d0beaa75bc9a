"""R2R's tokenizer: how instructions become tokens, for the agent's vocabulary and statistics."""

from __future__ import annotations

import re
import string

_TOKEN_SPLIT = re.compile(r"(\W+)")


def tokenize(text: str) -> list[str]:
    """Split like R2R's tokenizer, so vocabulary statistics are comparable with R2R.

    Lowercases, splits on runs of non-word characters keeping them, drops whitespace, and
    breaks punctuation-only runs into single characters (except runs of full stops).
    """
    tokens: list[str] = []
    for piece in _TOKEN_SPLIT.split(text.strip()):
        word = piece.strip().lower()
        if not word:
            continue
        if all(c in string.punctuation for c in word) and not all(c == "." for c in word):
            tokens.extend(word)
        else:
            tokens.append(word)
    return tokens


def word_count(text: str) -> int:
    """Words as R2R statistics count them: whitespace-separated pieces."""
    return len(text.split())
