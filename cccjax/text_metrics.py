"""Speaker metrics through pycocoevalcap: BLEU-1..4, CIDEr, METEOR, ROUGE-L (SPICE when possible).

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


def caption_metrics(references: Mapping[str, Sequence[str]],
                    hypotheses: Mapping[str, str]) -> dict[str, float | None]:
  """Corpus-level scores; references: id -> human instructions, hypotheses: id -> generated."""
  from pycocoevalcap.bleu.bleu import Bleu
  from pycocoevalcap.cider.cider import Cider
  from pycocoevalcap.rouge.rouge import Rouge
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
    out["rouge_l"] = float(Rouge().compute_score(gts, res)[0])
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
