"""RAFT-MSF model: encoders, update block, convex upsampling and the :class:`RAFTMSF` module."""

from .config import PRESETS, RAFTMSFConfig, load_config
from .encoder import BasicEncoder, ResidualBlock
from .raft_msf import RAFTMSF, SceneFlowOutput
from .update import MotionEncoder, SepConvGRU, UpdateBlock, UpdateHead
from .upsample import convex_upsample

__all__ = [
    "RAFTMSF",
    "RAFTMSFConfig",
    "PRESETS",
    "load_config",
    "SceneFlowOutput",
    "BasicEncoder",
    "ResidualBlock",
    "MotionEncoder",
    "SepConvGRU",
    "UpdateBlock",
    "UpdateHead",
    "convex_upsample",
]
