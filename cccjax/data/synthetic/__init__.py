"""The built-in synthetic world: R2R-format houses, episodes, instructions and view features.

Everything is generated from a seed and written in exactly the layout of real R2R
(`../shared/data/r2r`), so loaders, simulator, metrics and trainer run on it unchanged:

  DIR/connectivity/<scan>_connectivity.json   Matterport format (REFERENCE C1): image_id (32 hex),
                                              pose (16 floats, row-major, translation at 3/7/11,
                                              z up, camera ~1.5 m above its floor), included (a few
                                              false, like the real data), visible, unobstructed
                                              (symmetric), height
  DIR/connectivity/scans.txt                  every scan id, one per line
  DIR/annotations/R2R_<split>.json            train, val_seen, val_unseen, test in R2R format
                                              (REFERENCE C2). Unlike real R2R, the synthetic test
                                              split keeps its full paths and distances, so it can
                                              be scored locally.
  DIR/annotations/unlabeled_scans.txt         (only with unlabeled_houses > 0) scans in no split,
                                              one per line: augmentation samples paths there as
                                              well as in the train scans
  DIR/vocab/train_vocab.txt                   <PAD>, <UNK>, <EOS>, then train words with count >=
                                              vocab_min_count by descending count, ties alphabetical
  DIR/features/                               feature store (cccjax.data.features), float16,
                                              (viewpoints, 36, F), included viewpoints only
  DIR/landmarks.json                          ground truth for the creator (below)
  DIR/scenes.json                             the scenes behind the files: per scan its floors,
                                              rooms (floor, type, rect [x0, y0, x1, y1]), doors,
                                              viewpoints (id, room, kind, floor, included) and
                                              objects (category, colour, pos, floor, room)
  DIR/world.json                              manifest, written last: generator version, size,
                                              seed, feature dim, config, counts, sha256 of every
                                              other file; a world without it is incomplete

landmarks.json maps every path_id (as a string) to
  {"scan": ..., "split": ...,
   "named": [category, ...],               landmark categories the path's instructions name
   "instruction_named": [[category, ...], one list per instruction],
   "phrases": {category: [words used, e.g. "couch" for sofa]},
   "views": [[ix, ...], one list per path step],   views (0..35) at path[t] that show a named
                                                   landmark instance (render weight >= 0.25)
   "views_by_name": {category: [[ix, ...] per step]}}
A landmark instance is the object an instruction refers to (the sofa passed, the fridge stopped at,
the staircase climbed); other objects of the same category are not counted.

House ids: syntrNN (train, also val_seen), synvuNN (val_unseen), synteNN (test), synunNN
(unlabeled).

Public API: `generate_world(out_dir, size, seed, feature_dim=None, overrides=None) -> stats`,
`ensure_world(cache_dir, size, seed, feature_dim=None) -> path`, `world_stats(dir)`, `SIZES`,
`WorldConfig`, `appearance_codes(dim)`, `tokenize`. CLI: `python -m cccjax.data.synthetic --help`.
"""

from cccjax.data.synthetic.config import GENERATOR_VERSION, SIZES, WorldConfig, world_config
from cccjax.data.synthetic.language import build_vocab, tokenize
from cccjax.data.synthetic.lexicon import LANDMARKS, ROOM_WORDS
from cccjax.data.synthetic.render import appearance_codes
from cccjax.data.synthetic.stats import world_stats
from cccjax.data.synthetic.world import ensure_world, generate_world, is_complete

__all__ = [
    "GENERATOR_VERSION", "SIZES", "WorldConfig", "world_config", "generate_world", "ensure_world",
    "is_complete", "world_stats", "appearance_codes", "tokenize", "build_vocab", "LANDMARKS",
    "ROOM_WORDS",
]
