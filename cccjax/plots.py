"""Plots of a run (PNG, matplotlib Agg): learning curves from metrics.jsonl."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

CURVES = ("loss", "il", "nll", "cf_il", "cf_nll", "cyc_a_follower", "cyc_x_speaker", "creator_l2",
          "lambda", "rl", "il_aug", "aps")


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


def aps_losses(rows, path: str, title: str, start: int | None = None) -> None:
  """The follower's loss on π_APS's paths and on shortest paths of the same starts and lengths,
  at every evaluation (evaluate.make_aps_check): an adversarial sampler keeps the first above.
  `start`: the step from which π_APS trains (the end of pretraining)."""
  evals = [r for r in rows if r["kind"] == "eval" and "aps" in r]
  fig, ax = plt.subplots(figsize=(6, 4))
  for name, label in (("sampled", "π_APS paths"), ("shortest", "unlabeled sampler's paths")):
    ax.plot([r["step"] for r in evals], [r["aps"][name] for r in evals], marker="o", label=label)
  if start:
    ax.axvline(start, linestyle=":", color="grey", label="π_APS trains from here")
  ax.set_xlabel("step")
  ax.set_ylabel("follower loss per path (CE summed over steps)")
  ax.set_title(title)
  ax.legend()
  fig.tight_layout()
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fig.savefig(path, dpi=100)
  plt.close(fig)


def trajectory(pos, nbr, nbr_mask, gt_nodes, agent_nodes, human: str, generated: str, path: str,
               title: str) -> None:
  """Top-down graph of one house: ground-truth path vs follower path, human vs generated text.

  pos: (n, 3) viewpoint positions; nbr, nbr_mask: (n, K) adjacency; *_nodes: node sequences.
  """
  import textwrap
  fig, ax = plt.subplots(figsize=(7, 7.5))
  for i in range(len(pos)):
    for j, ok in zip(nbr[i], nbr_mask[i]):
      if ok and j > i:
        ax.plot(*zip(pos[i, :2], pos[j, :2]), color="0.85", lw=0.8, zorder=1)
  ax.scatter(pos[:, 0], pos[:, 1], s=10, c="0.6", zorder=2)
  for nodes, colour, label, width in ((gt_nodes, "tab:green", "ground truth", 4),
                                      (agent_nodes, "tab:red", "follower", 2)):
    xy = pos[list(nodes), :2]
    ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=width, alpha=0.8, label=label, zorder=3)
  ax.scatter(*pos[gt_nodes[0], :2], s=120, facecolors="none", edgecolors="k", lw=2, zorder=4,
             label="start")
  ax.scatter(*pos[gt_nodes[-1], :2], s=180, marker="*", c="gold", edgecolors="k", zorder=4,
             label="goal")
  ax.set_aspect("equal")
  ax.legend(loc="upper right", fontsize=8)
  ax.set_title(title)
  wrap = lambda s: "\n".join(textwrap.wrap(s, 95))
  fig.text(0.02, 0.01, f"human: {wrap(human)}\nspeaker: {wrap(generated)}", fontsize=8,
           va="bottom")
  fig.subplots_adjust(bottom=0.2)
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fig.savefig(path, dpi=100)
  plt.close(fig)


def keep_weights(lam, truth, path: str, title: str) -> None:
  """The creator's λ per view (columns) along a path (rows); ground-truth landmark views boxed.

  lam: (T, 36) keep weights of the valid steps; truth: list of view-index lists per step.
  """
  fig, ax = plt.subplots(figsize=(11, 1.2 + 0.45 * len(lam)))
  im = ax.imshow(lam, vmin=0, vmax=1, cmap="viridis", aspect="auto")
  for t, views in enumerate(truth[:len(lam)]):
    for v in views:
      ax.add_patch(plt.Rectangle((v - 0.5, t - 0.5), 1, 1, fill=False, ec="red", lw=2))
  ax.set_xlabel("view (0-11 down, 12-23 level, 24-35 up); red: views showing a named landmark")
  ax.set_ylabel("path step")
  ax.set_title(title)
  fig.colorbar(im, ax=ax, label="λ (1 = keep)")
  fig.tight_layout()
  os.makedirs(os.path.dirname(path), exist_ok=True)
  fig.savefig(path, dpi=100)
  plt.close(fig)
