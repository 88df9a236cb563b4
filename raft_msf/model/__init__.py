"""RAFT-MSF model: encoders, update block, convex upsampling, the :class:`RAFTMSF` module and its
frozen inference snapshot (:func:`optimize`)."""

from .config import PRESETS, RAFTMSFConfig, load_config
from .encoder import BasicEncoder, ResidualBlock
from .frozen import InferenceModel, optimize
from .raft_msf import RAFTMSF, SceneFlowOutput
from .update import MotionEncoder, SepConvGRU, UpdateBlock, UpdateHead
from .upsample import convex_upsample

__all__ = [
    "RAFTMSF",
    "InferenceModel",
    "optimize",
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
