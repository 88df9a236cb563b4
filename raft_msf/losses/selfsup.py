"""The self-supervised RAFT-MSF loss: Self-Mono-SF's terms applied to every GRU iteration.

REFERENCE.md sections 4 and 4.6. For iteration i (0-based) of N, with the full-resolution
(upsampled) predictions of that iteration:

    L_disp,i = sum_{t in {1, 2}} [ photo_d(t) + lambda_d_sm * S(d_l,t, I_l,t) / div_i ]
    L_sf,i   = image + lambda_sf_pnt * points + lambda_sf_sm * smoothness_3d / div_i + lambda_cons * consistency
    L_D = sum_i gamma^(N-i-1) L_disp,i       L_S = sum_i gamma^(N-i-1) L_sf,i
    total = L_S * (m / L_S) + L_D * (m / L_D),   m = max(L_D, L_S), magnitudes detached

so ``total`` equals 2m in value while each part's gradient is rescaled to the larger one.
div_i = 2^i with ``per_iteration_smooth_divisor=True`` (the release, REFERENCE.md 3.6 item 2:
the per-pyramid-level divisor carried over to iterations, so iteration 10 gets 1/512 of the
smoothness), 1 by default (the paper's equation); with ``smooth_reference_width`` = W_ref the
smoothness terms are also multiplied by (W / W_ref)^2 (see the class). Constants: lambda_d_sm = 0.1,
lambda_sf_pnt = 0.2, lambda_sf_sm = 200, gamma = 0.8, beta = 10, alpha = 0.85 (Self-Mono-SF
losses.py, Bayrambai/raft-msf losses.py), all constructor arguments; lambda_cons = 0 (the
forward-backward consistency of :func:`raft_msf.losses.scene_flow.scene_flow_loss` is not part of
the published loss; the demo's recipe switches it on).

Interface for the trainer::

    images = StereoImages(left1=l1, left2=l2, right1=r1, right2=r2)  # each (B, 3, H, W) in [0, 1]
    passes = run_selfsup_passes(model, images, K_l, K_r)              # K_* (B, 3, 3) for H x W
    out = loss_fn(images, K_l, *passes)                               # loss_fn = SelfSupSceneFlowLoss(...)
    out.total.backward(); log {k: v.item() for k, v in out.terms.items()}

``run_selfsup_passes`` runs the four passes of REFERENCE.md 3.5: (L1 -> L2, L2 -> L1) through
``model.forward_bidirectional`` with autograd, and (flip R1 -> flip R2, flip R2 -> flip R1)
under ``torch.no_grad`` with the flipped right intrinsics, whose disparities are flipped back:
they only build the detached stereo occlusion masks, so no gradient flows through them (the
right-view scene flow is not needed and is dropped). The model's forward outputs need
``.disp`` (list of (B, 1, H, W), fraction of W) and ``.sf`` (list of (B, 3, H, W), metres), one
entry per iteration, at the image resolution.

``LossOutput.terms`` (all detached 0-dim tensors, gamma-weighted sums over the iterations, before
the lambda weights and the balancing, after the divisor and the resolution factor): ``total``, ``disp`` (L_D), ``sf`` (L_S),
``disp_photo``, ``disp_smooth``, ``sf_image``, ``sf_points``, ``sf_smooth``, ``sf_consistency``.

Ablations are switches of this one class (REFERENCE.md 11.4 anti-pattern 2): no points term
(``sf_points_weight=0``), no occlusion masks (``use_occlusion=False``; the right-view
disparities may then be ``None``), the release's divisor.

The release setting: ``stereo_shift="width_minus_one", out_of_image="zero",
splat_rule="release", per_iteration_smooth_divisor=True`` with the other defaults is the RAFT-MSF
release's ``Loss_SceneFlow_SelfSup`` (REFERENCE.md 4.6): its stereo shift d (W - 1) (P1), its
out-of-image samples zeroed and kept in the means over the occlusion masks (P4, and with it P2,
which is no switch of its own: a kept sample is in the mean, an excluded one is not, and an
excluded sample counted in a mean's denominator would be a third rule that neither loss uses),
its splat rule (P5). Two float-rounding details are not reproduced
(tests/losses/test_release_loss.py measures both on its rendered batch, 2 x 64 x 208 at 4
iterations, float64):

* P3: the release tests a scene-flow sample's validity with ``grid_sample(ones) >= 1``, which
  rounding fails (one ulp below 1) at matches well inside the image; those are zeroed and
  compared with black like out-of-image ones. Here validity is exact (p' in [0, W-1] x [0, H-1]).
  Which matches fail depends on the last bit of the coordinates, i.e. on the exact sequence of
  float operations and on the device's ``grid_sample`` kernel, so another implementation cannot
  reproduce the same set. The effect is not small: on the test batch 1.6 % of the in-image
  matches fail, which moves the total by 14 %, the scene-flow image term by 19 % and the point
  term by 7 %.
* P6: the release's projection divides by z + 1e-8, ``raft_msf.ops.project_scene_flow`` by
  max(z, 1e-3): 1.8e-9 of the total in float64, exactly 0 in float32 (1e-8 is below half an ulp
  of any z > 0.25 m).

With the release's rules for these two, the test's re-implementation of the release agrees with
the release's own losses.py; with raft_msf's, the release setting agrees with it to 1e-14 in the
values and 1e-12 in the gradients.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, NamedTuple, Optional, Protocol, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry import KITTI_BASELINE_M, FlipConvention, check_flip_convention, check_intrinsics, flip_intrinsics, pool_intrinsics
from ._utils import OutOfImage, check_map, check_out_of_image, check_same_shape
from .disparity import StereoShift, check_stereo_shift, disparity_loss
from .occlusion import SplatRule, check_splat_rule, stereo_occlusion_mask
from .photometric import DEFAULT_SSIM_WEIGHT, PHOTOMETRIC_KINDS, Photometric
from .scene_flow import scene_flow_loss
from .smoothness import DEFAULT_SMOOTH_BETA

__all__ = [
    "DEFAULT_GAMMA",
    "DEFAULT_DISP_SMOOTH_WEIGHT",
    "DEFAULT_SF_POINTS_WEIGHT",
    "DEFAULT_SF_SMOOTH_WEIGHT",
    "SMOOTH_DIVISOR_BASE",
    "PAPER_TRAIN_WIDTH",
    "StereoImages",
    "SceneFlowPrediction",
    "SelfSupPasses",
    "LossOutput",
    "sequence_weights",
    "balance_by_max",
    "run_selfsup_passes",
    "SelfSupSceneFlowLoss",
]

#: Decay of the per-iteration weight gamma^(N-i-1) (RAFT sequence loss; RAFT-MSF ``_gamma``).
DEFAULT_GAMMA = 0.8
#: lambda_d_sm, weight of the disparity smoothness (Self-Mono-SF ``_disp_smooth_w``).
DEFAULT_DISP_SMOOTH_WEIGHT = 0.1
#: lambda_sf_pnt, weight of the 3-D point term (Self-Mono-SF ``_sf_3d_pts``).
DEFAULT_SF_POINTS_WEIGHT = 0.2
#: lambda_sf_sm, weight of the 3-D smoothness (Self-Mono-SF ``_sf_3d_sm``).
DEFAULT_SF_SMOOTH_WEIGHT = 200.0
#: The release divides the smoothness terms of iteration i by SMOOTH_DIVISOR_BASE ** i.
SMOOTH_DIVISOR_BASE = 2.0
#: How L_D and L_S are combined: max-balancing (the paper) or a plain sum.
BALANCE_MODES = ("max", "none")
#: Image width of the paper's training crops (256 x 832), the reference of ``smooth_reference_width``.
PAPER_TRAIN_WIDTH = 832


@dataclass(frozen=True)
class StereoImages:
    """The four images of one training sample, each (B, 3, H, W) in [0, 1], same shape.

    left1, left2: left camera at t and t+1; right1, right2: right camera at t and t+1.
    """

    left1: Tensor
    left2: Tensor
    right1: Tensor
    right2: Tensor

    def __post_init__(self) -> None:
        check_map(self.left1, "left1", channels=3)
        for name in ("left2", "right1", "right2"):
            check_same_shape(getattr(self, name), self.left1, name, "left1")

    @property
    def width(self) -> int:
        return self.left1.shape[-1]


class SceneFlowPrediction(Protocol):
    """What the loss reads from a model pass: per-iteration lists, first iteration first."""

    disp: Sequence[Tensor]  # (B, 1, H, W), fraction of W
    sf: Sequence[Tensor]  # (B, 3, H, W), metres


class SelfSupPasses(NamedTuple):
    """Outputs of :func:`run_selfsup_passes`, in the argument order of ``SelfSupSceneFlowLoss.forward``."""

    fwd: SceneFlowPrediction  # L1 -> L2: disparity of t, forward scene flow (with grad)
    bwd: SceneFlowPrediction  # L2 -> L1: disparity of t+1, backward scene flow (with grad)
    disp_r1: List[Tensor]  # right disparity of t per iteration, flipped back, no grad
    disp_r2: List[Tensor]  # right disparity of t+1 per iteration, flipped back, no grad


class LossOutput(NamedTuple):
    """A loss value to backpropagate and its detached parts for logging."""

    total: Tensor
    terms: Dict[str, Tensor]


def sequence_weights(num_iterations: int, gamma: float = DEFAULT_GAMMA) -> List[float]:
    """Per-iteration weights gamma^(N-i-1), i = 0..N-1: the last iteration weighs 1."""
    if num_iterations < 1:
        raise ValueError(f"num_iterations must be >= 1, got {num_iterations}")
    if not gamma > 0:
        raise ValueError(f"gamma must be > 0, got {gamma}")
    return [gamma ** (num_iterations - i - 1) for i in range(num_iterations)]


def balance_by_max(*losses: Tensor) -> Tensor:
    """sum_k L_k * (m / L_k) with m = max_k L_k, the scales computed from detached values.

    Every loss is rescaled to the largest one, so the value is K * m for K positive losses and
    the gradient of each part is multiplied by m / L_k. A loss that is exactly 0 keeps scale 1
    (Self-Mono-SF divides by it and gives NaN).

    Args:
        losses: 0-dim tensors, >= 0.

    Returns:
        0-dim tensor.
    """
    if not losses:
        raise ValueError("balance_by_max needs at least one loss")
    magnitudes = torch.stack([loss.detach() for loss in losses])
    largest = magnitudes.max()
    total = losses[0].new_zeros(())
    for loss, magnitude in zip(losses, magnitudes):
        scale = torch.where(magnitude > 0, largest / magnitude, torch.ones_like(magnitude))
        total = total + loss * scale
    return total


def run_selfsup_passes(
    model: nn.Module,
    images: StereoImages,
    K_l: Tensor,
    K_r: Optional[Tensor] = None,
    flip_convention: FlipConvention = "pixel",
) -> SelfSupPasses:
    """The four passes of one training sample (REFERENCE.md 3.5).

    Args:
        model: exposes ``forward_bidirectional(img1, img2, K) -> (fwd, bwd)``, each with
            per-iteration ``.disp`` and ``.sf`` lists (:class:`SceneFlowPrediction`).
        images: the sample's four (B, 3, H, W) images.
        K_l: (B, 3, 3) left intrinsics for H x W.
        K_r: (B, 3, 3) right intrinsics for H x W; ``None`` uses K_l (rectified KITTI: same f, c).
        flip_convention: how the flipped right view's principal point is mirrored
            (:func:`raft_msf.geometry.flip_intrinsics`): ``"pixel"`` (W - 1 - c_x) or
            ``"release"`` (W - c_x, the release's ``input_k_r1_flip_aug``).

    Returns:
        SelfSupPasses(fwd, bwd, disp_r1, disp_r2): the left passes with autograd; the right
        disparities from the horizontally flipped right pair (intrinsics mirrored with
        :func:`raft_msf.geometry.flip_intrinsics`), run under ``torch.no_grad`` and flipped back.
    """
    check_intrinsics(K_l, "K_l")
    K_r = K_l if K_r is None else K_r
    check_intrinsics(K_r, "K_r")
    check_flip_convention(flip_convention)
    fwd, bwd = model.forward_bidirectional(images.left1, images.left2, K_l)
    with torch.no_grad():
        fwd_r, bwd_r = model.forward_bidirectional(
            images.right1.flip(-1), images.right2.flip(-1), flip_intrinsics(K_r, images.width, flip_convention)
        )
    disp_r1 = [disp.flip(-1) for disp in fwd_r.disp]
    disp_r2 = [disp.flip(-1) for disp in bwd_r.disp]
    return SelfSupPasses(fwd, bwd, disp_r1, disp_r2)


#: A pixel of a downsampled occlusion mask is kept when at least this share of its fine pixels is.
MASK_KEEP_FRACTION = 0.5


class SelfSupSceneFlowLoss(nn.Module):
    """Self-supervised scene-flow + disparity loss over all GRU iterations, max-balanced.

    Args:
        ssim_weight: alpha of the photometric distance (SSIM share).
        disp_smooth_weight: lambda_d_sm.
        sf_points_weight: lambda_sf_pnt (0 switches the 3-D point term off).
        sf_smooth_weight: lambda_sf_sm.
        sf_consistency_weight: lambda_cons of the forward-backward scene-flow consistency
            (0: off, the published loss).
        smooth_beta: edge sensitivity beta of both smoothness terms.
        gamma: per-iteration decay of the sequence weights gamma^(N-i-1).
        per_iteration_smooth_divisor: divide the smoothness terms of iteration i by 2^i
            (the released code); off by default (the paper's equation).
        baseline: stereo baseline in metres (disparity -> depth).
        use_occlusion: use the stereo occlusion and temporal disocclusion masks (the
            Self-Mono-SF "NoOcc" ablation is False).
        smooth_reference_width: when set, both smoothness terms are multiplied by
            (W / smooth_reference_width)^2 for images of width W. Second differences of a field
            that is smooth in the image grow as 1 / W^2 when the same scene is sampled more
            coarsely, while the photometric terms do not, so fixed weights regularise a
            low-resolution run much harder than the paper's 832-pixel-wide training
            (6.8x at W = 320). ``PAPER_TRAIN_WIDTH`` (832) keeps the paper's balance at any
            width; ``None`` (default) applies the weights as given, per pixel.
        balance: ``"max"`` rescales L_D and L_S to the larger of the two at every step
            (Self-Mono-SF, RAFT-MSF); ``"none"`` adds them with weight 1 each.
        sf_photometric: distance of the scene-flow image term: ``"ssim_l1"`` (Self-Mono-SF,
            RAFT-MSF) or ``"census"`` (soft ternary census, UnFlow / Multi-Mono-SF). The stereo
            (disparity) term always uses SSIM + L1.
        sf_image_scales: the scene-flow image term is the mean of this term at full resolution
            and at 2x, 4x, ... (``sf_image_scales - 1`` more) area-downsampled copies of the
            images, disparities, scene flows and occlusion masks, with the intrinsics of the
            coarser grids (:func:`raft_msf.geometry.pool_intrinsics`). A coarse copy sees a displacement of d
            pixels as d / 2^s, so its photometric error stays informative for motions far
            beyond the one or two pixels where a full-resolution image gradient points the
            right way (coarse-to-fine photometric loss). 1: the paper (full resolution only).
        stereo_shift: pixels of stereo shift per unit of disparity in the stereo reconstruction:
            ``"width"`` (W, the depth's and the masks' convention) or ``"width_minus_one"``
            (W - 1, the release; :mod:`raft_msf.losses.disparity`).
        out_of_image: pixels whose match leaves the other image: ``"exclude"`` leaves them out
            of the photometric and point means; ``"zero"`` (the release) keeps them wherever the
            occlusion masks say visible, with zeroed samples (:mod:`raft_msf.losses.scene_flow`;
            in the stereo term the zero-padded taps, :mod:`raft_msf.losses.disparity`).
        splat_rule: forward-splat rule of all occlusion masks: ``"per_tap"`` or ``"release"``
            (Self-Mono-SF's kernel: a splat with a tap outside is dropped whole, the batch's
            last pixel never splats; :mod:`raft_msf.losses.occlusion`).
    """

    def __init__(
        self,
        ssim_weight: float = DEFAULT_SSIM_WEIGHT,
        disp_smooth_weight: float = DEFAULT_DISP_SMOOTH_WEIGHT,
        sf_points_weight: float = DEFAULT_SF_POINTS_WEIGHT,
        sf_smooth_weight: float = DEFAULT_SF_SMOOTH_WEIGHT,
        sf_consistency_weight: float = 0.0,
        smooth_beta: float = DEFAULT_SMOOTH_BETA,
        gamma: float = DEFAULT_GAMMA,
        per_iteration_smooth_divisor: bool = False,
        baseline: float = KITTI_BASELINE_M,
        use_occlusion: bool = True,
        smooth_reference_width: Optional[float] = None,
        sf_photometric: Photometric = "ssim_l1",
        balance: str = "max",
        sf_image_scales: int = 1,
        stereo_shift: StereoShift = "width",
        out_of_image: OutOfImage = "exclude",
        splat_rule: SplatRule = "per_tap",
    ) -> None:
        super().__init__()
        for name, value in (
            ("disp_smooth_weight", disp_smooth_weight),
            ("sf_points_weight", sf_points_weight),
            ("sf_smooth_weight", sf_smooth_weight),
            ("sf_consistency_weight", sf_consistency_weight),
        ):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if not 0.0 <= ssim_weight <= 1.0:
            raise ValueError(f"ssim_weight must be in [0, 1], got {ssim_weight}")
        if not gamma > 0:
            raise ValueError(f"gamma must be > 0, got {gamma}")
        if not baseline > 0:
            raise ValueError(f"baseline must be > 0, got {baseline}")
        if smooth_reference_width is not None and not smooth_reference_width > 0:
            raise ValueError(f"smooth_reference_width must be > 0 or None, got {smooth_reference_width}")
        if balance not in BALANCE_MODES:
            raise ValueError(f"balance must be one of {BALANCE_MODES}, got {balance!r}")
        if isinstance(sf_image_scales, bool) or not isinstance(sf_image_scales, int) or sf_image_scales < 1:
            raise ValueError(f"sf_image_scales must be an int >= 1, got {sf_image_scales!r}")
        if sf_photometric not in PHOTOMETRIC_KINDS:
            raise ValueError(f"sf_photometric must be one of {PHOTOMETRIC_KINDS}, got {sf_photometric!r}")
        check_stereo_shift(stereo_shift)
        check_out_of_image(out_of_image)
        check_splat_rule(splat_rule)
        self.ssim_weight = ssim_weight
        self.disp_smooth_weight = disp_smooth_weight
        self.sf_points_weight = sf_points_weight
        self.sf_smooth_weight = sf_smooth_weight
        self.sf_consistency_weight = sf_consistency_weight
        self.smooth_beta = smooth_beta
        self.gamma = gamma
        self.per_iteration_smooth_divisor = per_iteration_smooth_divisor
        self.baseline = baseline
        self.use_occlusion = use_occlusion
        self.smooth_reference_width = smooth_reference_width
        self.sf_photometric = sf_photometric
        self.balance = balance
        self.sf_image_scales = sf_image_scales
        self.stereo_shift = stereo_shift
        self.out_of_image = out_of_image
        self.splat_rule = splat_rule

    def extra_repr(self) -> str:
        return (
            f"ssim_weight={self.ssim_weight}, disp_smooth_weight={self.disp_smooth_weight}, "
            f"sf_points_weight={self.sf_points_weight}, sf_smooth_weight={self.sf_smooth_weight}, "
            f"sf_consistency_weight={self.sf_consistency_weight}, "
            f"smooth_beta={self.smooth_beta}, gamma={self.gamma}, "
            f"per_iteration_smooth_divisor={self.per_iteration_smooth_divisor}, baseline={self.baseline}, "
            f"use_occlusion={self.use_occlusion}, smooth_reference_width={self.smooth_reference_width}, "
            f"sf_photometric={self.sf_photometric!r}, balance={self.balance!r}, "
            f"sf_image_scales={self.sf_image_scales}, stereo_shift={self.stereo_shift!r}, "
            f"out_of_image={self.out_of_image!r}, splat_rule={self.splat_rule!r}"
        )

    def _check_predictions(
        self,
        images: StereoImages,
        fwd: SceneFlowPrediction,
        bwd: SceneFlowPrediction,
        disp_r1: Optional[Sequence[Tensor]],
        disp_r2: Optional[Sequence[Tensor]],
    ) -> int:
        lists = {"fwd.disp": fwd.disp, "fwd.sf": fwd.sf, "bwd.disp": bwd.disp, "bwd.sf": bwd.sf}
        if self.use_occlusion:
            if disp_r1 is None or disp_r2 is None:
                raise ValueError("disp_r1 and disp_r2 are required when use_occlusion=True")
            lists.update({"disp_r1": disp_r1, "disp_r2": disp_r2})
        lengths = {name: len(values) for name, values in lists.items()}
        if len(set(lengths.values())) != 1 or lengths["fwd.disp"] == 0:
            raise ValueError(f"every prediction list needs the same number (>= 1) of iterations, got {lengths}")
        b, _, h, w = images.left1.shape
        for name, values in lists.items():
            channels = 3 if name.endswith(".sf") else 1
            for i, tensor in enumerate(values):
                check_map(tensor, f"{name}[{i}]", channels=channels)
                if tensor.shape != (b, channels, h, w):
                    raise ValueError(
                        f"{name}[{i}] must be ({b}, {channels}, {h}, {w}) (the image resolution), got {tuple(tensor.shape)}"
                    )
        return lengths["fwd.disp"]

    def _coarse_inputs(self, images: StereoImages, K: Tensor) -> List[tuple]:
        """(factor, left1, left2, K) of each coarser scale: the same in every GRU iteration, pooled once."""
        factor = 2 ** (self.sf_image_scales - 1)
        if min(images.left1.shape[-2:]) < factor:
            raise ValueError(f"sf_image_scales={self.sf_image_scales} needs images of at least {factor} x {factor} "
                             f"pixels (the coarsest copy is 1/{factor}), got {tuple(images.left1.shape[-2:])}")
        return [(2**s, F.avg_pool2d(images.left1, 2**s), F.avg_pool2d(images.left2, 2**s), pool_intrinsics(K, 2**s))
                for s in range(1, self.sf_image_scales)]

    def _coarse_sf_image(self, coarse: tuple, disp1: Tensor, disp2: Tensor, sf_fwd: Tensor, sf_bwd: Tensor,
                         occ1: Optional[Tensor], occ2: Optional[Tensor]) -> Tensor:
        """The scene-flow image term on one area-downsampled copy (disparity is a fraction of W: unchanged)."""
        factor, left1, left2, K = coarse

        def down(x: Tensor) -> Tensor:
            return F.avg_pool2d(x, factor)

        def down_mask(mask: Optional[Tensor]) -> Optional[Tensor]:
            return None if mask is None else down(mask.to(left1.dtype)) >= MASK_KEEP_FRACTION

        return scene_flow_loss(
            left1, left2, down(disp1), down(disp2), down(sf_fwd), down(sf_bwd), K, down_mask(occ1), down_mask(occ2),
            disocclusion=self.use_occlusion, ssim_weight=self.ssim_weight, smooth_beta=self.smooth_beta,
            baseline=self.baseline, photometric=self.sf_photometric, consistency_grad=False,
            out_of_image=self.out_of_image, splat_rule=self.splat_rule,
        ).image

    def forward(
        self,
        images: StereoImages,
        K: Tensor,
        fwd: SceneFlowPrediction,
        bwd: SceneFlowPrediction,
        disp_r1: Optional[Sequence[Tensor]] = None,
        disp_r2: Optional[Sequence[Tensor]] = None,
        include_sf: bool = True,
    ) -> LossOutput:
        """Total loss over all iterations.

        Args:
            images: the four (B, 3, H, W) images of the sample.
            K: (B, 3, 3) left intrinsics for H x W (frames t and t+1).
            fwd: L1 -> L2 pass: ``disp`` N x (B, 1, H, W) of t, ``sf`` N x (B, 3, H, W) t -> t+1.
            bwd: L2 -> L1 pass: ``disp`` of t+1, ``sf`` t+1 -> t.
            disp_r1, disp_r2: N x (B, 1, H, W) right-view disparities of t and t+1 (flipped
                back, no grad needed: only the detached occlusion masks use them).
            include_sf: False makes the total L_D alone (a disparity-only training phase); the
                scene-flow terms are still computed and returned for logging.

        Returns:
            LossOutput(total, terms); see the module docstring for the terms.
        """
        n = self._check_predictions(images, fwd, bwd, disp_r1, disp_r2)
        check_intrinsics(K)
        names = ("disp", "sf", "disp_photo", "disp_smooth", "sf_image", "sf_points", "sf_smooth", "sf_consistency")
        sums = {name: images.left1.new_zeros(()) for name in names}
        resolution = 1.0
        if self.smooth_reference_width is not None:
            resolution = (images.width / self.smooth_reference_width) ** 2
        coarse_inputs = self._coarse_inputs(images, K)
        for i, weight in enumerate(sequence_weights(n, self.gamma)):
            divisor = (SMOOTH_DIVISOR_BASE**i if self.per_iteration_smooth_divisor else 1.0) / resolution
            if self.use_occlusion:
                occ1 = stereo_occlusion_mask(disp_r1[i], self.splat_rule)
                occ2 = stereo_occlusion_mask(disp_r2[i], self.splat_rule)
            else:
                occ1 = occ2 = None
            disp_t1 = disparity_loss(images.left1, images.right1, fwd.disp[i], occ1, self.ssim_weight, self.smooth_beta,
                                     self.stereo_shift, self.out_of_image)
            disp_t2 = disparity_loss(images.left2, images.right2, bwd.disp[i], occ2, self.ssim_weight, self.smooth_beta,
                                     self.stereo_shift, self.out_of_image)
            disp_photo = disp_t1.photometric + disp_t2.photometric
            disp_smooth = (disp_t1.smoothness + disp_t2.smoothness) / divisor
            sf = scene_flow_loss(
                images.left1,
                images.left2,
                fwd.disp[i],
                bwd.disp[i],
                fwd.sf[i],
                bwd.sf[i],
                K,
                occ1,
                occ2,
                disocclusion=self.use_occlusion,
                ssim_weight=self.ssim_weight,
                smooth_beta=self.smooth_beta,
                baseline=self.baseline,
                photometric=self.sf_photometric,
                consistency_grad=self.sf_consistency_weight > 0,
                out_of_image=self.out_of_image,
                splat_rule=self.splat_rule,
            )
            sf_image = sf.image
            for coarse in coarse_inputs:
                sf_image = sf_image + self._coarse_sf_image(coarse, fwd.disp[i], bwd.disp[i], fwd.sf[i], bwd.sf[i],
                                                            occ1, occ2)
            sf_image = sf_image / self.sf_image_scales
            sf_smooth = sf.smoothness / divisor
            parts = {
                "disp": disp_photo + self.disp_smooth_weight * disp_smooth,
                "sf": sf_image + self.sf_points_weight * sf.points + self.sf_smooth_weight * sf_smooth
                + self.sf_consistency_weight * sf.consistency,
                "disp_photo": disp_photo,
                "disp_smooth": disp_smooth,
                "sf_image": sf_image,
                "sf_points": sf.points,
                "sf_smooth": sf_smooth,
                "sf_consistency": sf.consistency,
            }
            for name in names:
                sums[name] = sums[name] + weight * parts[name]
        if not include_sf:
            total = sums["disp"]
        elif self.balance == "max":
            total = balance_by_max(sums["disp"], sums["sf"])
        else:
            total = sums["disp"] + sums["sf"]
        terms = {"total": total.detach(), **{name: value.detach() for name, value in sums.items()}}
        return LossOutput(total, terms)
