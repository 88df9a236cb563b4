"""RAFT-MSF: monocular scene flow with a RAFT-style recurrent optimiser (REFERENCE.md §3).

State per pixel at 1/8 resolution: a disparity logit (disparity = sigmoid(logit) * max_disp,
a fraction of the image width) and a metric scene flow (3, metres, camera frame of image 1).
Each iteration projects the back-projected point plus scene flow into image 2
(:func:`raft_msf.ops.project_scene_flow`), looks the correlation pyramid up there, and lets
the GRU predict residuals of both. Outputs are convex-upsampled to full resolution (no
rescaling: both quantities are resolution invariant) and come with the induced optical flow.

Profiler labels (``torch.profiler.record_function``), used by benchmarks/model_runtime.py:
``raft_msf.encoders`` (fnet, cnet, disparity init), ``raft_msf.corr_pyramid``,
``raft_msf.corr_lookup``, ``raft_msf.geometry`` (1/8 projections), ``raft_msf.update``
(update block) and ``raft_msf.upsample`` (convex upsampling + full-resolution flow).
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from typing import Any, ContextManager, List, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn
from torch.profiler import record_function

from ..geometry import KITTI_BASELINE_M, MAX_DISP_FRACTION, check_intrinsics, scale_intrinsics
from ..ops import AlternateCorrBlock, CorrBlock, project_scene_flow
from ..ops.reference import convex_upsample as reference_convex_upsample
from .config import DispInit, MaskInit, RAFTMSFConfig
from .encoder import BasicEncoder
from .update import UpdateBlock
from .upsample import UpsamplePadding, convex_upsample

__all__ = ["RAFTMSF", "SceneFlowOutput"]

#: Features, context and state live at 1/DOWNSAMPLE of the input.
DOWNSAMPLE = 8


@dataclass
class SceneFlowOutput:
    """Per-iteration full-resolution estimates (one list entry per iteration, the last is the final
    one; only the final one for ``final_only=True``).

    disp: (B, 1, H, W) disparity as a fraction of the image width (pixels = disp * W).
    sf: (B, 3, H, W) scene flow in metres, camera frame of the source image.
    flow: (B, 2, H, W) induced optical flow in pixels (x first), from disp and sf with the input K.
    """

    disp: List[Tensor]
    sf: List[Tensor]
    flow: List[Tensor]

    def __len__(self) -> int:
        return len(self.disp)


class _DispInitHead(nn.Module):
    """Initial disparity logit from fmap1: 'two_convs' (release), 'one_conv' or 'zero' (no parameters)."""

    def __init__(self, kind: DispInit, in_dim: int, hidden_dim: int):
        super().__init__()
        self.kind = kind
        if kind == "two_convs":
            self.layers = nn.Sequential(
                nn.Conv2d(in_dim, hidden_dim, 3, padding=1), nn.LeakyReLU(0.1),
                nn.Conv2d(hidden_dim, 1, 3, padding=1),
            )
        elif kind == "one_conv":
            self.layers = nn.Sequential(nn.Conv2d(in_dim, 1, 3, padding=1))
        else:
            self.layers = None

    def forward(self, fmap1: Tensor) -> Tensor:
        if self.layers is None:
            b, _, h, w = fmap1.shape
            return fmap1.new_zeros(b, 1, h, w)
        return self.layers(fmap1)


class RAFTMSF(nn.Module):
    """RAFT-MSF scene-flow network. Arguments: see :class:`RAFTMSFConfig` (same names, same defaults).

    Defaults build the project's recommended model (model_raft_msf.yaml): the released architecture
    without its unused sf_head, 5,743,871 parameters, with the switches of the README's "Release
    setting vs recommended recipe" table; the authors' exact model is ``load_config("release")``.

    A plain module: every call runs its own sub-modules on their current parameters. For fast
    inference take a frozen snapshot, :func:`raft_msf.model.optimize` (``predict``, ``raft-msf
    infer``, ``eval`` and ``submit`` do).

    Example:
        >>> model = RAFTMSF(iters=2)
        >>> img = torch.rand(1, 3, 64, 128)
        >>> K = torch.tensor([[[100.0, 0, 63.5], [0, 100.0, 31.5], [0, 0, 1]]])
        >>> out = model(img, img, K)
        >>> len(out), out.disp[-1].shape, out.sf[-1].shape, out.flow[-1].shape
        (2, torch.Size([1, 1, 64, 128]), torch.Size([1, 3, 64, 128]), torch.Size([1, 2, 64, 128]))
    """

    def __init__(
        self,
        feature_dim: int = 256,
        hidden_dim: int = 128,
        context_dim: int = 128,
        encoder_dims: Sequence[int] = (64, 96, 128),
        corr_levels: int = 4,
        corr_radius: int = 4,
        alternate_corr: bool = False,
        motion_corr_dims: Sequence[int] = (256, 192),
        motion_state_dims: Sequence[int] = (128, 64),
        motion_dim: int = 128,
        head_dims: Sequence[int] = (64, 32),
        mask_dim: int = 256,
        disp_init: DispInit = "two_convs",
        disp_init_dim: int = 128,
        disp_init_grad: bool = True,
        mask_detach: bool = True,
        mask_init: MaskInit = "bilinear",
        upsample_padding: UpsamplePadding = "replicate",
        first_lookup_raw_logit: bool = False,
        sf_update_scale: float = 1.0,
        iters: int = 10,
        mixed_precision: bool = False,
        baseline: float = KITTI_BASELINE_M,
        max_disp: float = MAX_DISP_FRACTION,
    ):
        super().__init__()
        values = {name: value for name, value in locals().items() if name in _CONFIG_FIELDS}
        self.config = RAFTMSFConfig(**values)  # validates
        cfg = self.config
        self.fnet = BasicEncoder(cfg.feature_dim, "instance", cfg.encoder_dims)
        self.cnet = BasicEncoder(cfg.hidden_dim + cfg.context_dim, "batch", cfg.encoder_dims)
        self.disp_init_head = _DispInitHead(cfg.disp_init, cfg.feature_dim, cfg.disp_init_dim)
        self.update_block = UpdateBlock(
            corr_channels=cfg.corr_levels * (2 * cfg.corr_radius + 1) ** 2,
            hidden_dim=cfg.hidden_dim,
            context_dim=cfg.context_dim,
            motion_corr_dims=cfg.motion_corr_dims,
            motion_state_dims=cfg.motion_state_dims,
            motion_dim=cfg.motion_dim,
            head_dims=cfg.head_dims,
            mask_dim=cfg.mask_dim,
            upsample_factor=DOWNSAMPLE,
            mask_detach=cfg.mask_detach,
            mask_init=cfg.mask_init,
        )

    @classmethod
    def from_config(cls, config: RAFTMSFConfig) -> "RAFTMSF":
        """Build from a :class:`RAFTMSFConfig`."""
        return cls(**dataclasses.asdict(config))

    @property
    def iters(self) -> int:
        return self.config.iters

    # ---- helpers -----------------------------------------------------------------------------
    def _stage(self, name: str, method: str = "forward", float_outputs: bool = True):
        """The sub-module ``name`` (fnet, cnet, disp_init_head, update_block), or its ``method``, as a call.

        The plain model calls its own modules; :class:`~raft_msf.model.frozen.InferenceModel`
        overrides this with its snapshot's layouts and precision (``float_outputs=False`` keeps a
        bf16 stage's results bf16 there; here it changes nothing).
        """
        module = getattr(self, name)
        return module if method == "forward" else getattr(module, method)

    def _heads_channels_last(self) -> bool:
        """The update block runs its heads on a channels-last hidden state (:meth:`UpdateBlock.forward`)."""
        return False

    def _autocast(self, like: Tensor) -> ContextManager[Any]:
        if not self.config.mixed_precision:
            return contextlib.nullcontext()
        dtype = torch.bfloat16 if like.device.type == "cpu" else torch.float16
        return torch.autocast(device_type=like.device.type, dtype=dtype)

    @staticmethod
    def _check_inputs(img1: Tensor, img2: Tensor, K: Tensor, name_k: str = "K") -> None:
        for name, img in (("img1", img1), ("img2", img2)):
            if not isinstance(img, Tensor) or img.dim() != 4 or img.shape[1] != 3:
                shape = tuple(img.shape) if isinstance(img, Tensor) else type(img).__name__
                raise ValueError(f"{name} must be a (B, 3, H, W) image tensor, got {shape}")
        if img1.shape != img2.shape:
            raise ValueError(f"img1 and img2 must have the same shape, got {tuple(img1.shape)} and {tuple(img2.shape)}")
        h, w = img1.shape[-2:]
        if h % DOWNSAMPLE or w % DOWNSAMPLE or h == 0 or w == 0:
            raise ValueError(
                f"image height and width must be positive multiples of {DOWNSAMPLE}, got {h}x{w} "
                f"(pad or resize, e.g. to {max(DOWNSAMPLE, -(-h // DOWNSAMPLE) * DOWNSAMPLE)}x"
                f"{max(DOWNSAMPLE, -(-w // DOWNSAMPLE) * DOWNSAMPLE)})"
            )
        if not isinstance(K, Tensor):
            raise ValueError(f"{name_k} must be a (B, 3, 3) tensor, got {type(K).__name__}")
        if torch.compiler.is_compiling():
            # The value check stays in the graph (no .item() graph break); it raises at run time.
            if K.dim() != 3 or K.shape[-2:] != (3, 3):
                raise ValueError(f"{name_k} must be a (B, 3, 3) intrinsics tensor, got shape {tuple(K.shape)}")
            torch._assert_async(torch.all(K[:, 0, 0] > 0) & torch.all(K[:, 1, 1] > 0),
                                f"{name_k} must have positive focal lengths f_x, f_y")
        else:
            check_intrinsics(K, name_k)
        if K.shape[0] != img1.shape[0]:
            raise ValueError(f"{name_k} has batch {K.shape[0]} but the images have batch {img1.shape[0]}")

    def _disp_fraction(self, logit: Tensor) -> Tensor:
        return torch.sigmoid(logit) * self.config.max_disp

    # ---- forward -----------------------------------------------------------------------------
    def forward(self, img1: Tensor, img2: Tensor, K: Tensor, *, iters: Optional[int] = None,
                final_only: bool = False) -> SceneFlowOutput:
        """Scene flow from img1 to img2.

        Args:
            img1, img2: (B, 3, H, W) RGB in [0, 1] (no normalisation), H and W multiples of 8.
            K: (B, 3, 3) intrinsics of the H x W images.
            iters: number of updates (default: config.iters).
            final_only: upsample the last iteration only (RAFT's inference timing: "upsampling only
                at the end"); the intermediate iterations skip the mask head and the upsampling.
                The final estimate is the same as with ``final_only=False``.

        Returns:
            :class:`SceneFlowOutput` with one full-resolution estimate per iteration (one in all
            with ``final_only``).
        """
        self._check_inputs(img1, img2, K)
        b = img1.shape[0]
        with record_function("raft_msf.encoders"), self._autocast(img1):
            fmaps = self._stage("fnet")(torch.cat([img1, img2], dim=0))
            ctx = self._stage("cnet")(img1)
        fmaps = fmaps.float()
        fmap1, fmap2 = fmaps[:b], fmaps[b:]  # slices, not split(b): an ONNX export keeps the batch dynamic
        return self._estimate(fmap1, fmap2, ctx, K, img1.shape[-2:], iters, final_only)

    def forward_bidirectional(self, img1: Tensor, img2: Tensor, K: Tensor, K2: Optional[Tensor] = None, *,
                              iters: Optional[int] = None,
                              final_only: bool = False) -> Tuple[SceneFlowOutput, SceneFlowOutput]:
        """Both directions with shared weights, batched: (img1 -> img2, img2 -> img1).

        The encoders run once on [img1, img2]; the two directions then run as one batch of 2B.
        The context encoder's BatchNorm (in training mode) sees both frames' statistics
        together, as a batch of 2B would. K2 defaults to K (intrinsics of img2); ``iters`` and
        ``final_only`` as in :meth:`forward`.

        Returns:
            (forward, backward): forward has disparity of img1 and scene flow 1 -> 2, backward
            disparity of img2 and scene flow 2 -> 1.
        """
        K2 = K if K2 is None else K2
        self._check_inputs(img1, img2, K)
        self._check_inputs(img1, img2, K2, "K2")
        b = img1.shape[0]
        with record_function("raft_msf.encoders"), self._autocast(img1):
            fmaps = self._stage("fnet")(torch.cat([img1, img2], dim=0))
            ctx = self._stage("cnet")(torch.cat([img1, img2], dim=0))
        fmaps = fmaps.float()
        fmap1, fmap2 = fmaps[:b], fmaps[b:]
        out = self._estimate(fmaps, torch.cat([fmap2, fmap1], dim=0), ctx, torch.cat([K, K2], dim=0),
                             img1.shape[-2:], iters, final_only)
        fwd = SceneFlowOutput(*([t[:b] for t in seq] for seq in (out.disp, out.sf, out.flow)))
        bwd = SceneFlowOutput(*([t[b:] for t in seq] for seq in (out.disp, out.sf, out.flow)))
        return fwd, bwd

    def _estimate(self, fmap1: Tensor, fmap2: Tensor, ctx: Tensor, K: Tensor, size: Sequence[int],
                  iters: Optional[int], final_only: bool = False) -> SceneFlowOutput:
        cfg = self.config
        iters = cfg.iters if iters is None else int(iters)
        if iters < 1:
            raise ValueError(f"iters must be >= 1, got {iters}")
        height, width = int(size[0]), int(size[1])
        b, _, h8, w8 = fmap1.shape
        K = K.to(torch.float32)
        K8 = scale_intrinsics(K, w8 / width, h8 / height)

        with record_function("raft_msf.corr_pyramid"):
            block = AlternateCorrBlock if cfg.alternate_corr else CorrBlock
            corr_fn = block(fmap1, fmap2, num_levels=cfg.corr_levels, radius=cfg.corr_radius)
        with record_function("raft_msf.encoders"):
            net, inp = torch.split(ctx, [cfg.hidden_dim, cfg.context_dim], dim=1)
            if self._heads_channels_last():  # a channel slice of a channels-last map: dense first (vectorised tanh)
                net = net.contiguous(memory_format=torch.channels_last)
            net = torch.tanh(net)
            inp = torch.relu(inp)
            disp_logit = self._stage("disp_init_head")(fmap1).float()
        with record_function("raft_msf.update"), self._autocast(fmap1):
            # the GRU's per-image constants; bf16 on the bf16 path, as the update block's copy takes them
            context = self._stage("update_block", "prepare", float_outputs=False)(inp)
        sf = fmap1.new_zeros(b, 3, h8, w8)
        channels_last = self._heads_channels_last()

        disps, sfs, flows = [], [], []
        for itr in range(iters):
            # The update block (and the lookup) see detached states, as in RAFT; the residual
            # sum keeps the init head's gradient in the first iteration when disp_init_grad is on.
            logit_in = disp_logit.detach()
            sf = sf.detach()
            with record_function("raft_msf.geometry"), torch.no_grad():
                if itr == 0 and cfg.first_lookup_raw_logit:
                    disp_lookup = logit_in * cfg.max_disp  # the release's first lookup (no sigmoid)
                else:
                    disp_lookup = self._disp_fraction(logit_in)
                coords, flow8 = project_scene_flow(disp_lookup, sf, K8, cfg.baseline)
            with record_function("raft_msf.corr_lookup"):
                # channels-last in the snapshot: the motion encoder's first (packed) convolution reads it
                # as is (the plain call keeps RAFT's block signature, corr_fn(coords))
                corr = corr_fn(coords.detach(), channels_last=True) if channels_last else corr_fn(coords.detach())
            output = itr == iters - 1 or not final_only
            with record_function("raft_msf.update"), self._autocast(fmap1):
                net, mask, delta_logit, delta_sf = self._stage("update_block")(
                    net, context, corr, flow8.detach(), logit_in, sf, output, channels_last)
            base = disp_logit if (itr == 0 and cfg.disp_init_grad) else logit_in
            disp_logit = base + delta_logit.float()
            sf = sf + cfg.sf_update_scale * delta_sf.float()
            if not output:
                continue
            with record_function("raft_msf.upsample"):
                mask = mask.float()
                pad = cfg.upsample_padding
                # One call for both maps (the mask is shared; channels are upsampled independently).
                # Eval mode takes the op (the fused CPU kernel); training keeps the pure-torch
                # formulation, whose float bits the trained results were reported with (the op
                # made a training step no faster: benchmarks/README.md).
                upsample = reference_convex_upsample if self.training else convex_upsample
                up = upsample(torch.cat([self._disp_fraction(disp_logit), sf], dim=1), mask, DOWNSAMPLE, pad)
                disp_up, sf_up = up.split([1, 3], dim=1)
                flow_up = project_scene_flow(disp_up, sf_up, K, cfg.baseline)[1]
            disps.append(disp_up)
            sfs.append(sf_up)
            flows.append(flow_up)
        return SceneFlowOutput(disps, sfs, flows)


_CONFIG_FIELDS = frozenset(f.name for f in dataclasses.fields(RAFTMSFConfig))
