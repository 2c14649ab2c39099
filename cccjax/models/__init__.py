"""The agents' neural modules, as pure functions of parameter pytrees.

`make_follower`, `make_speaker`, `make_creator`, `make_discriminator` and `make_sampler` return
small frozen facades whose methods take `params` first; the Flax modules behind them are their
`.module`.
"""

from cccjax.models.creator import (Creator, Discriminator, make_creator, make_discriminator, mix,
                                   rebuild_action)
from cccjax.models.follower import (KINDS as FOLLOWER_KINDS, Follower, FollowerState, LowInput,
                                    PanoInput, make_follower, record_action)
from cccjax.models.layers import LSTMState, ModelConfig, Panoramas, param_count
from cccjax.models.sampler import PathSampler, make_sampler
from cccjax.models.speaker import Decoded, Speaker, decode_limit, make_speaker

__all__ = [
    "Creator", "Decoded", "Discriminator", "FOLLOWER_KINDS", "Follower", "FollowerState", "LSTMState",
    "LowInput", "ModelConfig", "PanoInput", "Panoramas", "PathSampler", "Speaker", "decode_limit",
    "make_creator", "make_discriminator", "make_follower", "make_sampler", "make_speaker", "mix",
    "param_count", "rebuild_action", "record_action",
]
