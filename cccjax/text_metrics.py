"""Speaker metrics through pycocoevalcap: BLEU-1..4, CIDEr, METEOR, ROUGE-L (SPICE when possible).
ROUGE-L keeps pycocoevalcap's formula with a bit-parallel LCS (`lcs_length`), the same scores.

Sentences are tokenised with the reference tokenizer and space-joined (as the CCC group's later
code does), without the PTB tokenizer. METEOR needs a Java runtime; SPICE needs Stanford CoreNLP
model files that are downloaded on first use, so it is reported as unavailable when they are
missing, never estimated.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import io
import os
import shutil
import warnings
from typing import Mapping, Sequence

from cccjax.data.vocab import split_sentence

KEYS = ("bleu1", "bleu2", "bleu3", "bleu4", "cider", "meteor", "rouge_l", "spice")


@functools.lru_cache(maxsize=1 << 16)  # a split's references are scored for every speaker
def _prep(text: str) -> str:
  return " ".join(split_sentence(text)) or "<empty>"


def spice_available() -> bool:
  import pycocoevalcap.spice as spice_pkg
  lib = os.path.join(os.path.dirname(spice_pkg.__file__), "lib")
  return shutil.which("java") is not None and os.path.exists(
      os.path.join(lib, "stanford-corenlp-3.6.0.jar"))


@functools.lru_cache(maxsize=1)
def _meteor():
  """One METEOR server per process: each start loads its Java paraphrase tables (about 10 s,
  in the background: the first score waits for them). It keeps nothing between EVAL requests,
  so sharing it changes no score."""
  from pycocoevalcap.meteor.meteor import Meteor
  with contextlib.redirect_stdout(io.StringIO()):
    meteor = Meteor()
  atexit.register(_stop_meteor, meteor)
  return meteor


def start_meteor() -> None:
  """Starts the METEOR server now, when a Java runtime exists: its tables then load while the
  caller compiles and trains, not when the first score is asked for (a run calls this first)."""
  if shutil.which("java"):
    _meteor()


def _stop_meteor(meteor) -> None:
  meteor.meteor_p.stdin.close()
  meteor.meteor_p.kill()
  meteor.meteor_p.wait()


def lcs_length(a: Sequence[str], b: Sequence[str]) -> int:
  """Length of the longest common subsequence of two token lists, bit-parallel (Allison-Dix /
  Crochemore et al.): one big-integer update per token of `b` instead of a Python loop over
  len(a) x len(b) cells. Equal to pycocoevalcap's `my_lcs` (tests/test_text_metrics.py)."""
  match: dict[str, int] = {}
  for i, t in enumerate(a):
    match[t] = match.get(t, 0) | (1 << i)
  full = (1 << len(a)) - 1
  v = full  # zero bits: positions of `a` matched so far
  for t in b:
    u = v & match.get(t, 0)
    v = ((v + u) | (v - u)) & full
  return len(a) - v.bit_count()


@functools.lru_cache(maxsize=1)  # stateless (beta only): one instance, one class
def _rouge():
  from pycocoevalcap.rouge.rouge import Rouge

  class FastRouge(Rouge):
    """pycocoevalcap's ROUGE-L (beta 1.2, best precision and recall over the references), with
    `lcs_length` for its quadratic pure-Python LCS: 10 s of a real-split evaluation before."""

    def calc_score(self, candidate, refs):
      assert len(candidate) == 1 and len(refs) > 0
      token_c = candidate[0].split(" ")
      token_r = [r.split(" ") for r in refs]
      lcs = [lcs_length(t, token_c) for t in token_r]
      prec = max(n / float(len(token_c)) for n in lcs)
      rec = max(n / float(len(t)) for n, t in zip(lcs, token_r))
      if prec != 0 and rec != 0:
        return ((1 + self.beta ** 2) * prec * rec) / float(rec + self.beta ** 2 * prec)
      return 0.0

  return FastRouge()


def caption_metrics(references: Mapping[str, Sequence[str]],
                    hypotheses: Mapping[str, str]) -> dict[str, float | None]:
  """Corpus-level scores; references: id -> human instructions, hypotheses: id -> generated."""
  from pycocoevalcap.bleu.bleu import Bleu
  from pycocoevalcap.cider.cider import Cider
  ids = sorted(hypotheses)
  missing = [i for i in ids if i not in references]
  if missing:
    raise KeyError(f"hypotheses without references: {missing[:5]}")
  gts = {i: [_prep(r)[:500] for r in references[i]] for i in ids}  # 500 chars as the CCC group
  res = {i: [_prep(hypotheses[i])] for i in ids}
  out: dict[str, float | None] = {}
  with contextlib.redirect_stdout(io.StringIO()):  # the scorers print their internals
    bleu, _ = Bleu(4).compute_score(gts, res)
    out.update({f"bleu{n + 1}": float(b) for n, b in enumerate(bleu)})
    out["cider"] = float(Cider().compute_score(gts, res)[0])
    out["rouge_l"] = float(_rouge().compute_score(gts, res)[0])
    if shutil.which("java"):
      out["meteor"] = float(_meteor().compute_score(gts, res)[0])
    else:
      warnings.warn("METEOR skipped: no Java runtime found (install a JRE, e.g. default-jre-headless)")
      out["meteor"] = None
  if spice_available():
    from pycocoevalcap.spice.spice import Spice
    out["spice"] = float(Spice().compute_score(gts, res)[0])
  else:
    out["spice"] = None  # its CoreNLP models are a download on first use, not available here
  return out
