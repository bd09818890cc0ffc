"""Resolve a natural-language phrase ("black bowl", "top drawer of the cabinet") to a scene entity.

Sub-goals name things the way an instruction does; scenes name them the way the simulator does
("akita black bowl 1", "wooden cabinet", a region "wooden_cabinet_1_top_region"). The matcher
ranks candidates by, in order:

1. recall: the share of the phrase's content words found in the candidate's label or one of
   its aliases (the phrase is the specification, so a candidate that explains all of it wins:
   "top drawer of the cabinet" prefers "wooden cabinet top drawer" to "wooden cabinet");
2. preferred: the candidate is named by the task's own goal (LIBERO's BDDL), which settles the
   ambiguity between copies ("black bowl" -> the "akita black bowl 1" that the goal moves) and
   between an object and its region ("microwave" -> the microwave's heating region);
3. exact: the phrase's content words equal the label or an alias ("white mug" -> the porcelain
   mug, whose alias it is, rather than the "white yellow mug");
4. precision: the share of the candidate's words the phrase uses ("plate" prefers "plate" to
   "plate right region");
5. only among candidates still tied, cosine similarity of sentence embeddings (if an encoder is
   given), then scene order.

Content words are lower-cased, with stop words dropped and plurals folded ("pots" -> "pot").
When no candidate shares a word with the phrase, the sentence encoder alone may still match
("cup" -> "red coffee mug") if the similarity reaches ``min_similarity``; otherwise the phrase
is unmatched, and the caller falls back.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

STOPWORDS = frozenset(
    "a an the of to on onto in into inside at its it their and both with from up over by this that".split()
)

Encode = Callable[[list[str]], np.ndarray]  # texts -> (n, d) unit-norm embeddings


def _fold(word: str) -> str:
    if word.endswith(("xes", "ches", "shes")):
        return word[:-2]
    if len(word) > 3 and word.endswith("s") and not word.endswith("ss"):
        return word[:-1]
    return word


def content_words(text: str) -> frozenset[str]:
    return frozenset(_fold(w) for w in re.findall(r"[a-z0-9]+", text.lower()) if w not in STOPWORDS)


@dataclass(frozen=True)
class Candidate:
    key: str  # what a match resolves to (a simulator name)
    texts: tuple[str, ...]  # the label first, then aliases
    preferred: bool = False


@dataclass(frozen=True)
class Match:
    key: str | None  # None: unmatched
    how: str  # "exact", "words", "words + goal", "words + encoder", "encoder", "unmatched"
    score: float  # recall of the phrase's words, or the cosine similarity for encoder matches


def _word_rank(phrase: frozenset[str], candidate: Candidate) -> tuple[float, bool, bool, float]:
    """(recall, preferred, exact, precision): compared in that order."""
    best = (0.0, False, 0.0)
    for text in candidate.texts:
        words = content_words(text)
        if words:
            overlap = len(phrase & words)
            best = max(best, (overlap / len(phrase), phrase == words, overlap / len(words)))
    recall, exact, precision = best
    return recall, candidate.preferred, exact, precision


class PhraseMatcher:
    def __init__(self, encode: Encode | None = None, min_similarity: float = 0.55) -> None:
        self.encode = encode
        self.min_similarity = min_similarity

    def match(self, phrase: str, candidates: Sequence[Candidate]) -> Match:
        words = content_words(phrase)
        if not words or not candidates:
            return Match(None, "unmatched", 0.0)
        ranks = [_word_rank(words, c) for c in candidates]
        top = max(ranks)
        recall, preferred, exact = top[:3]
        if recall == 0.0:
            return self._by_encoder(phrase, candidates)
        tied = [c for c, r in zip(candidates, ranks) if r == top]
        how = "exact" if exact else "words"
        if preferred and any(r[0] == recall and not r[1] for r in ranks):
            how += " + goal"  # the task's goal, not the words, decided
        if len(tied) > 1 and self.encode is not None:
            similarity = self._similarities(phrase, tied)
            return Match(tied[int(np.argmax(similarity))].key, how + " + encoder", recall)
        return Match(tied[0].key, how, recall)

    def _similarities(self, phrase: str, candidates: Sequence[Candidate]) -> np.ndarray:
        vectors = self.encode([phrase] + [c.texts[0] for c in candidates])
        return vectors[1:] @ vectors[0]

    def _by_encoder(self, phrase: str, candidates: Sequence[Candidate]) -> Match:
        if self.encode is None:
            return Match(None, "unmatched", 0.0)
        similarity = self._similarities(phrase, candidates)
        best = int(np.argmax(similarity))
        if similarity[best] < self.min_similarity:
            return Match(None, "unmatched", float(similarity[best]))
        return Match(candidates[best].key, "encoder", float(similarity[best]))
