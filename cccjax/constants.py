"""Named constants shared by the data layer, the simulator and the agents.

Matterport3D conventions (heading clockwise from +y, z up) and R2R protocol values live here so
that no module carries a bare magic number.
"""

import math

# Panorama discretisation: 12 headings x 3 elevations. View ix looks at heading (ix % 12) * 30 deg,
# elevation (ix // 12 - 1) * 30 deg: row 0 looks down, row 1 level, row 2 up.
NUM_VIEWS = 36
NUM_HEADINGS = 12
NUM_ELEVATIONS = 3
VIEW_STEP = math.radians(30.0)
LEVEL_ROW = 1
# Horizontal half field of view of a view (vfov 60, 640x480): neighbours within it are navigable.
HALF_HFOV = math.radians(40.0)

# A view's angles: [sin h, cos h, sin e, cos e]. EnvDrop feeds them repeated 32 times (REFERENCE
# C8); here arrays carry the 4 values once, and each layer that reads them sums its 32 copies of
# every weight row: the same function of the same parameters (models/layers.py: `Dense`).
ANGLE_DIM = 4
ANGLE_FEAT_DIM = 128  # the tiled size the parameters are shaped for
ANGLE_REPEATS = ANGLE_FEAT_DIM // ANGLE_DIM

# The creator's λ logit: "centred" (the default, models/creator.py) or "paper" (Eq. 11 as written).
LAMBDA_LOGITS = ("centred", "paper", "words")
# How the creator mixes a view with its reference (models/creator.py: `mix`).
CREATOR_MIXES = ("convex", "norm")
# BT's speaker while it labels paths: frozen (EnvDrop) or still trained on the labelled data (NLL).
BT_SPEAKERS = ("frozen", "nll")
# The creator's L_adv: the paper's log(1 - d(V̄)) or the non-saturating -log d(V̄) (losses.py).
ADV_FORMS = ("minimax", "nonsaturating")
# The creator's L_ℓ2: the root-mean-square of λ (Eq. 12's norm over the views) or its mean (ℓ1).
L2_FORMS = ("rms", "mean")

# Vocabulary specials: PAD/UNK/EOS are the first lines of the R2R vocab files; BOS is appended.
PAD = 0
UNK = 1
EOS = 2
MAX_INSTR_LEN = 80

# R2R protocol.
SPLITS = ("train", "val_seen", "val_unseen", "test")  # every world's, in this order
SUCCESS_RADIUS = 3.0  # metres; success is NE < SUCCESS_RADIUS (strict).
MAX_ACTION_STEPS = 35  # follower step limit (EnvDrop maxAction).

# Low-level (visuomotor) action space of the Seq2Seq baseline.
LOW_LEFT, LOW_RIGHT, LOW_UP, LOW_DOWN, LOW_FORWARD, LOW_STOP = range(6)
NUM_LOW_ACTIONS = 6
LOW_ACTION_NAMES = ("left", "right", "up", "down", "forward", "stop")
