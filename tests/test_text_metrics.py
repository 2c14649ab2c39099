"""Speaker metrics: pycocoevalcap's BLEU against an independent corpus BLEU written here; the
bit-parallel ROUGE-L against pycocoevalcap's own."""

import collections
import math
import random

import pytest

from cccjax import text_metrics


def plain_bleu(refs, hyps, n_max=4):
  """Corpus BLEU (Papineni et al.): clipped n-gram precisions, geometric mean, brevity penalty
  against the closest reference length."""
  match = [0] * n_max
  total = [0] * n_max
  hyp_len = ref_len = 0
  for key, hyp in hyps.items():
    h = hyp.split()
    rs = [r.split() for r in refs[key]]
    hyp_len += len(h)
    ref_len += min((abs(len(r) - len(h)), len(r)) for r in rs)[1]
    for n in range(1, n_max + 1):
      grams = collections.Counter(tuple(h[i:i + n]) for i in range(len(h) - n + 1))
      best = collections.Counter()
      for r in rs:
        for g, c in collections.Counter(tuple(r[i:i + n]) for i in range(len(r) - n + 1)).items():
          best[g] = max(best[g], c)
      match[n - 1] += sum(min(c, best[g]) for g, c in grams.items())
      total[n - 1] += max(len(h) - n + 1, 0)
  bp = 1.0 if hyp_len > ref_len else math.exp(1 - ref_len / hyp_len)
  out = []
  for n in range(1, n_max + 1):
    out.append(bp * math.exp(sum(math.log(match[k] / total[k]) for k in range(n)) / n))
  return out


REFS = {"1": ["walk past the sofa and stop at the fridge .",
              "go past the couch , then stop next to the fridge ."],
        "2": ["turn left and go up the stairs . wait at the top .",
              "turn left , climb the stairs and stop at the top ."],
        "3": ["exit the bedroom and turn right into the hallway ."]}
HYPS = {"1": "walk past the sofa and stop next to the fridge .",
        "2": "turn left and climb the stairs , stop at the top .",
        "3": "exit the bedroom and go right into the hallway ."}


def test_bleu_matches_an_independent_implementation():
  ours = text_metrics.caption_metrics(REFS, HYPS)
  ref = plain_bleu(REFS, HYPS)
  for n in range(4):
    assert ours[f"bleu{n + 1}"] == pytest.approx(ref[n], rel=1e-6)
  assert 0 < ours["bleu4"] < ours["bleu1"] < 1
  assert ours["cider"] > 0 and 0 < ours["rouge_l"] < 1
  assert ours["spice"] is None  # never estimated without its models


def test_perfect_and_unrelated_hypotheses():
  perfect = text_metrics.caption_metrics(REFS, {k: v[0] for k, v in REFS.items()})
  assert perfect["bleu4"] == pytest.approx(1.0, abs=1e-6)
  unrelated = text_metrics.caption_metrics(REFS, {k: "zebra" for k in REFS})
  assert unrelated["bleu1"] < 0.01 and unrelated["cider"] < 0.01


def test_rouge_l_equals_pycocoevalcaps():
  from pycocoevalcap.rouge.rouge import Rouge, my_lcs
  rng = random.Random(0)
  for _ in range(3000):  # small vocabularies: many repeats and ties
    vocab = range(rng.randint(1, 5))
    a, b = ([str(rng.choice(vocab)) for _ in range(rng.randint(0, 30))] for _ in range(2))
    assert text_metrics.lcs_length(a, b) == my_lcs(a, b), (a, b)
  hyps = {k: h for k, h in HYPS.items()}
  hyps["4"], refs = "stop", {**REFS, "4": ["go .", "stop here ."]}
  for res in (hyps, {k: "zebra" for k in refs}, {k: v[-1] for k, v in refs.items()}):
    gts = {k: list(v) for k, v in refs.items()}
    res = {k: [v] for k, v in res.items()}
    ours, theirs = text_metrics._rouge().compute_score(gts, res), Rouge().compute_score(gts, res)
    assert ours[0] == theirs[0] and list(ours[1]) == list(theirs[1])
