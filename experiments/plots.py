"""Plots of a run (PNG, matplotlib Agg): learning curves from metrics.jsonl."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

CURVES = ("loss", "il", "nll", "cf_il", "cf_nll", "cyc_a_follower", "cyc_x_speaker", "creator_l2",
          "lambda", "rl")


def learning_curves(rows, path: str, title: str) -> None:
  train = [r for r in rows if r["kind"] == "train"]
  evals = [r for r in rows if r["kind"] == "eval"]
  fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
  for name in CURVES:
    pts = [(r["step"], r[name]) for r in train if r.get(name) is not None]
    if pts:
      ax1.plot(*zip(*pts), label=name)
  ax1.set_xlabel("step")
  ax1.set_title("training losses")
  ax1.legend(fontsize=7)
  for split in ("val_seen", "val_unseen"):
    pts = [(r["step"], r[split]["sr"]) for r in evals]
    if pts:
      ax2.plot(*zip(*pts), marker="o", label=f"{split} SR")
  ax2.set_xlabel("step")
  ax2.set_ylim(0, 1)
  ax2.set_title("greedy follower success rate")
  ax2.legend()
  fig.suptitle(title)
  fig.tight_layout()
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fig.savefig(path, dpi=100)
  plt.close(fig)
