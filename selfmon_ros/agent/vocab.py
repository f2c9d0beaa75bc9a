"""Instruction vocabulary, built from a training split and saved inside checkpoints.

Tokenisation is R2R's (:func:`graph_sim.tokens.tokenize`):
``"Walk past the sofa, then stop."`` -> ``walk past the sofa , then stop .``.

Ids: ``<pad>`` = 0 (so zero-padding a batch pads it), ``<unk>`` = 1, ``<eos>`` = 2, then
the training words by descending count (ties alphabetical, so a split always builds the
same vocabulary). An encoded instruction is at most ``max_words`` ids and always ends
with ``<eos>``; longer instructions keep their first ``max_words - 1`` tokens.
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

from graph_sim.formats import FormatError
from graph_sim.tokens import tokenize

PAD, UNK, EOS = "<pad>", "<unk>", "<eos>"
SPECIALS = (PAD, UNK, EOS)
PAD_ID, UNK_ID, EOS_ID = 0, 1, 2
DEFAULT_MAX_WORDS = 80  # the paper's instruction length limit


class Vocabulary:
    """Word <-> id mapping with the three specials first."""

    def __init__(self, words: Sequence[str], max_words: int = DEFAULT_MAX_WORDS) -> None:
        words = list(words)
        if tuple(words[: len(SPECIALS)]) != SPECIALS:
            words = list(SPECIALS) + [w for w in words if w not in SPECIALS]
        if len(set(words)) != len(words):
            raise ValueError("vocabulary words must be unique")
        if max_words < 1:
            raise ValueError(f"max_words must be >= 1, got {max_words}")
        self.words = words
        self.max_words = max_words
        self.index = {w: i for i, w in enumerate(words)}

    @classmethod
    def build(cls, texts: Iterable[str], min_count: int = 1, max_words: int = DEFAULT_MAX_WORDS) -> Vocabulary:
        """Every token seen at least ``min_count`` times in ``texts`` (a training split)."""
        counts = Counter(tok for text in texts for tok in tokenize(text))
        kept = sorted(
            (w for w, n in counts.items() if n >= min_count and w not in SPECIALS), key=lambda w: (-counts[w], w)
        )
        return cls(list(SPECIALS) + kept, max_words=max_words)

    def __len__(self) -> int:
        return len(self.words)

    def __contains__(self, word: str) -> bool:
        return word in self.index

    def encode(self, text: str, max_words: int | None = None) -> tuple[list[int], bool]:
        """Token ids ending in ``<eos>``, at most ``max_words`` long; and whether it was cut."""
        limit = self.max_words if max_words is None else max_words
        if limit < 1:
            raise ValueError(f"max_words must be >= 1, got {limit}")
        tokens = tokenize(text)
        truncated = len(tokens) > limit - 1
        ids = [self.index.get(tok, UNK_ID) for tok in tokens[: limit - 1]]
        ids.append(EOS_ID)
        return ids, truncated

    def decode(self, ids: Iterable[int]) -> list[str]:
        """Tokens up to (not including) the first ``<eos>`` or ``<pad>``."""
        return [self.words[i] for i in itertools.takewhile(lambda i: i not in (EOS_ID, PAD_ID), map(int, ids))]

    def to_dict(self) -> dict[str, Any]:
        return {"words": list(self.words), "max_words": self.max_words}

    @classmethod
    def from_dict(cls, data: Any, source: str = "<vocabulary>") -> Vocabulary:
        """Inverse of :meth:`to_dict`; errors name ``source`` and the field."""
        if not isinstance(data, dict):
            raise FormatError(source, None, "vocabulary", f"expected a mapping, got {type(data).__name__}")
        words = data.get("words")
        if not isinstance(words, list) or not all(isinstance(w, str) for w in words):
            raise FormatError(source, None, "words", "expected a list of strings")
        if tuple(words[: len(SPECIALS)]) != SPECIALS:
            raise FormatError(source, None, "words", f"must start with the specials {list(SPECIALS)}")
        if len(set(words)) != len(words):
            raise FormatError(source, None, "words", "contains duplicate words")
        max_words = data.get("max_words", DEFAULT_MAX_WORDS)
        if not isinstance(max_words, int) or isinstance(max_words, bool) or max_words < 1:
            raise FormatError(source, None, "max_words", f"expected a positive integer, got {max_words!r}")
        return cls(words, max_words=max_words)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Vocabulary) and self.words == other.words and self.max_words == other.max_words

    def __repr__(self) -> str:
        return f"Vocabulary({len(self)} words, max_words={self.max_words})"
