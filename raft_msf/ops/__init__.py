"""Correlation, 3-D projection, upsampling, normalisation and GRU gate ops of raft_msf.

Every op runs the C++ CPU kernels for CPU tensors and the pure-torch reference
(:mod:`raft_msf.ops.reference`) otherwise; see :mod:`raft_msf.ops._dispatch` for the switch.
"""

from ._dispatch import reference_mode, set_reference_mode, use_reference
from ._isa import cpu_capability, cpu_capability_scope, set_cpu_capability, supported_cpu_capabilities
from .correlation import AlternateCorrBlock, CorrBlock, corr_lookup, corr_lookup_alt, corr_pyramid
from .correlation1d import AlternateCorrBlock1D, CorrBlock1D, corr1d_lookup, corr1d_lookup_alt, corr1d_pyramid
from .gates import gru_gates_, gru_update_
from .memory import cached_bytes, empty_cache, keep_freed_memory
from .normalization import instance_norm_
from .upsampling import convex_upsample
from .warping import bilinear_sample, forward_splat, project_scene_flow, warp_by_scene_flow

__all__ = [
    "AlternateCorrBlock",
    "AlternateCorrBlock1D",
    "CorrBlock",
    "CorrBlock1D",
    "bilinear_sample",
    "cached_bytes",
    "convex_upsample",
    "corr1d_lookup",
    "corr1d_lookup_alt",
    "corr1d_pyramid",
    "corr_lookup",
    "corr_lookup_alt",
    "corr_pyramid",
    "cpu_capability",
    "cpu_capability_scope",
    "empty_cache",
    "forward_splat",
    "gru_gates_",
    "gru_update_",
    "instance_norm_",
    "keep_freed_memory",
    "project_scene_flow",
    "reference_mode",
    "set_cpu_capability",
    "set_reference_mode",
    "supported_cpu_capabilities",
    "use_reference",
    "warp_by_scene_flow",
]
