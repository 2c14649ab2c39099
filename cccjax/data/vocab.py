"""Vocabulary and the reference-compatible tokenizer (REFERENCE C4).

Token ids: the vocab file's lines (<PAD>=0, <UNK>=1, <EOS>=2, words...), then <BOS> appended at
index len(file). An encoded instruction is [BOS] + words + [EOS], at most `max_len` long.
"""

from __future__ import annotations

import dataclasses
import os
import re
import string
from typing import Sequence

import numpy as np

from cccjax.constants import EOS, MAX_INSTR_LEN, PAD, UNK

_SPLIT = re.compile(r"(\W+)")
_PUNCT = set(string.punctuation)
BOS_TOKEN = "<BOS>"
SPECIALS = ("<PAD>", "<UNK>", "<EOS>")


def split_sentence(sentence: str) -> list[str]:
  """Regex split on non-word runs, lower-case; punctuation runs become single characters
  (runs of '.' stay whole), whitespace disappears."""
  toks = []
  for word in _SPLIT.split(sentence.strip()):
    word = word.strip().lower()
    if not word:
      continue
    # set.issuperset and str.strip run in C: R2R's 21,000 instructions tokenise in half
    # the time per-character generators took.
    if word.strip(".") and _PUNCT.issuperset(word):
      toks.extend(word)
    else:
      toks.append(word)
  return toks


@dataclasses.dataclass(frozen=True)
class Vocab:
  words: tuple[str, ...]  # index -> word, <BOS> last

  def __post_init__(self):
    object.__setattr__(self, "_index", {w: i for i, w in enumerate(self.words)})

  @property
  def bos(self) -> int:
    return len(self.words) - 1

  def __len__(self) -> int:
    return len(self.words)

  def index(self, word: str) -> int:
    return self._index.get(word, UNK)

  def encode(self, sentence: str, max_len: int = MAX_INSTR_LEN) -> tuple[np.ndarray, bool]:
    """Returns (ids padded to max_len, truncated?). Cut sentences end in EOS at max_len-1."""
    ids = [self.bos] + [self.index(w) for w in split_sentence(sentence)] + [EOS]
    truncated = len(ids) > max_len
    if truncated:
      ids = ids[:max_len]
      ids[-1] = EOS
    out = np.full((max_len,), PAD, np.int32)
    out[:len(ids)] = ids
    return out, truncated

  def decode(self, ids: Sequence[int]) -> str:
    """Words up to the first EOS, skipping BOS and PAD."""
    words = []
    for i in ids:
      i = int(i)
      if i == EOS:
        break
      if i in (PAD, self.bos):
        continue
      words.append(self.words[i])
    return " ".join(words)


def load_vocab(path: str) -> Vocab:
  if not os.path.exists(path):
    raise FileNotFoundError(f"{path}: vocabulary file missing")
  with open(path, encoding="utf-8") as f:
    words = [line.rstrip("\n") for line in f]
  words = [w for w in words if w]
  if tuple(words[:3]) != SPECIALS:
    raise ValueError(f"{path}: the first three lines must be {SPECIALS}, got {tuple(words[:3])}")
  if len(set(words)) != len(words):
    raise ValueError(f"{path}: duplicate words")
  return Vocab(tuple(words) + (BOS_TOKEN,))
