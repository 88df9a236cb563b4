"""Losses of RAFT-MSF: one function per term, combined by two small modules.

* :mod:`.photometric` -- rho = 0.15 * L1 + 0.85 * SSIM term (3x3).
* :mod:`.smoothness` -- edge-aware second-order smoothness (beta = 10), per pixel and mean.
* :mod:`.occlusion` -- stereo occlusion and temporal disocclusion masks by forward splatting
  (taps dropped one by one, or Self-Mono-SF's kernel rule: ``splat_rule``).
* :mod:`.disparity` -- stereo reconstruction loss of one left image (shift d * W pixels, or
  d * (W - 1) as the release: ``stereo_shift``).
* :mod:`.scene_flow` -- image, 3-D point and 3-D smoothness terms, both directions.
* :mod:`.selfsup` -- :class:`SelfSupSceneFlowLoss` (all iterations, gamma weights, max
  balancing) and :func:`run_selfsup_passes` (the four model passes of a training sample).
* :mod:`.finetune` -- :class:`SemiSupFinetuneLoss` (KITTI GT terms + self-supervised total).

See :mod:`raft_msf.losses.selfsup` for the trainer-facing interface.
"""

from .disparity import DisparityLossTerms, disparity_loss, reconstruct_left_from_right
from .finetune import FinetuneTargets, SemiSupFinetuneLoss, robust_flow_penalty
from .occlusion import disocclusion_mask, release_rule_splat_mass, splat_visibility, stereo_occlusion_mask
from .photometric import photometric_distance, ssim_term
from .scene_flow import SceneFlowLossTerms, scene_flow_loss
from .selfsup import (
    LossOutput,
    SceneFlowPrediction,
    SelfSupPasses,
    SelfSupSceneFlowLoss,
    StereoImages,
    balance_by_max,
    run_selfsup_passes,
    sequence_weights,
)
from .smoothness import edge_aware_smoothness, edge_aware_smoothness_map

__all__ = [
    "DisparityLossTerms",
    "FinetuneTargets",
    "LossOutput",
    "SceneFlowLossTerms",
    "SceneFlowPrediction",
    "SelfSupPasses",
    "SelfSupSceneFlowLoss",
    "SemiSupFinetuneLoss",
    "StereoImages",
    "balance_by_max",
    "disocclusion_mask",
    "disparity_loss",
    "edge_aware_smoothness",
    "edge_aware_smoothness_map",
    "photometric_distance",
    "reconstruct_left_from_right",
    "release_rule_splat_mass",
    "robust_flow_penalty",
    "run_selfsup_passes",
    "scene_flow_loss",
    "sequence_weights",
    "splat_visibility",
    "ssim_term",
    "stereo_occlusion_mask",
]
