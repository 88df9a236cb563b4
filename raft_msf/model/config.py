"""Typed configuration of :class:`raft_msf.model.RAFTMSF`, one field per constructor argument.

``RAFTMSFConfig(**kw)`` and ``RAFTMSF(**kw)`` accept the same names with the same defaults
(a test pins this); YAML and JSON files hold a flat mapping of these fields.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Literal, Mapping, Tuple, Union

import yaml

from ..geometry import KITTI_BASELINE_M, MAX_DISP_FRACTION
from ..io_utils import atomic_write_text
from .upsample import UPSAMPLE_PADDINGS, UpsamplePadding

__all__ = ["RAFTMSFConfig", "DispInit", "MaskInit", "PRESETS", "load_config"]

DispInit = Literal["zero", "one_conv", "two_convs"]
_DISP_INITS = ("zero", "one_conv", "two_convs")
MaskInit = Literal["bilinear", "default"]
_MASK_INITS = ("bilinear", "default")
_TUPLE_FIELDS = {"encoder_dims": 3, "motion_corr_dims": 2, "motion_state_dims": 2, "head_dims": 2}


@dataclass
class RAFTMSFConfig:
    """Every architecture and behaviour switch of RAFT-MSF.

    Defaults = the project's recommended model at the released size (``load_config("raft_msf")``,
    configs/model_raft_msf.yaml). The released model, behaviour for behaviour, is the preset
    ``load_config("release")`` (configs/model_release.yaml: ``disp_init_grad=False``,
    ``mask_init='default'``, ``upsample_padding='zeros'``, ``first_lookup_raw_logit=True``);
    neither stores the release's unused sf_head.

    Sizes:
        feature_dim: feature-encoder (fnet, instance norm) output channels.
        hidden_dim, context_dim: context-encoder (cnet, batch norm) split: GRU state and context.
        encoder_dims: widths of the three encoder stages (both encoders).
        corr_levels, corr_radius: correlation pyramid levels and lookup radius.
        alternate_corr: on-the-fly correlation (AlternateCorrBlock), same values, no stored volume.
        motion_corr_dims, motion_state_dims, motion_dim: motion-encoder widths (output motion_dim
            includes the 6 raw state channels).
        head_dims: hidden widths of the disparity / scene-flow update heads (3 convs each).
        mask_dim: hidden width of the convex-upsampling mask head.
        disp_init_dim: hidden width of the two-conv disparity init head.
    Method switches (the paper's ablations and release-vs-paper differences):
        disp_init: initial disparity logit: 'zero' (logit 0, i.e. disparity 0.5 * max_disp),
            'one_conv' (3x3 conv on fmap1) or 'two_convs' (3x3 conv + LeakyReLU(0.1) + 3x3 conv, the release).
        disp_init_grad: let the init head learn through the first update (disp_1 = init + delta_1).
            False is the release, which detaches the initial logit before the first update, so its
            init head never receives a gradient.
        mask_detach: mask head on the detached hidden state (the release).
        mask_init: initialisation of the mask head's last conv: 'bilinear' (zero weights, bias =
            the logits for which convex upsampling is bilinear interpolation, so smooth fields
            start smooth) or 'default' (PyTorch's init, the release).
        upsample_padding: border neighbours of the convex upsampling: 'replicate' (a constant
            field stays constant) or 'zeros' (RAFT and the release).
        first_lookup_raw_logit: first lookup projects with logit * max_disp without the sigmoid (the
            release); False uses sigmoid(logit) * max_disp for every lookup.
        sf_update_scale: factor on the scene-flow head's output: each update adds
            sf_update_scale * sf_head(h) metres (1 = the release). Adam's steps are scale-free in the
            parameters, so this sets how fast the scene flow can move (docs/flow_learning.md).
        iters: recurrent updates per forward pass.
        mixed_precision: autocast (bfloat16 on CPU, float16 on CUDA) around the encoders and the
            update block; correlation, geometry and upsampling stay in float32. On CPUs with
            AMX-BF16 / AVX512-BF16, eval-mode calls without autograd run bf16 channels-last
            copies of those modules instead (raft_msf.model.bf16).
    Geometry:
        baseline: stereo baseline in metres that relates disparity to depth (KITTI: 0.54).
        max_disp: disparity cap as a fraction of image width: disp = sigmoid(logit) * max_disp.
    """

    feature_dim: int = 256
    hidden_dim: int = 128
    context_dim: int = 128
    encoder_dims: Tuple[int, int, int] = (64, 96, 128)
    corr_levels: int = 4
    corr_radius: int = 4
    alternate_corr: bool = False
    motion_corr_dims: Tuple[int, int] = (256, 192)
    motion_state_dims: Tuple[int, int] = (128, 64)
    motion_dim: int = 128
    head_dims: Tuple[int, int] = (64, 32)
    mask_dim: int = 256
    disp_init: DispInit = "two_convs"
    disp_init_dim: int = 128
    disp_init_grad: bool = True
    mask_detach: bool = True
    mask_init: MaskInit = "bilinear"
    upsample_padding: UpsamplePadding = "replicate"
    first_lookup_raw_logit: bool = False
    sf_update_scale: float = 1.0
    iters: int = 10
    mixed_precision: bool = False
    baseline: float = KITTI_BASELINE_M
    max_disp: float = MAX_DISP_FRACTION

    def __post_init__(self) -> None:
        for name, length in _TUPLE_FIELDS.items():
            value = getattr(self, name)
            if isinstance(value, (list, tuple)):
                value = tuple(int(v) for v in value)
            if not isinstance(value, tuple) or len(value) != length:
                raise ValueError(f"{name} must be a sequence of {length} ints, got {value!r}")
            setattr(self, name, value)
        if self.disp_init not in _DISP_INITS:
            raise ValueError(f"disp_init must be one of {_DISP_INITS}, got {self.disp_init!r}")
        if self.mask_init not in _MASK_INITS:
            raise ValueError(f"mask_init must be one of {_MASK_INITS}, got {self.mask_init!r}")
        if self.upsample_padding not in UPSAMPLE_PADDINGS:
            raise ValueError(f"upsample_padding must be one of {UPSAMPLE_PADDINGS}, got {self.upsample_padding!r}")
        for name in ("feature_dim", "hidden_dim", "context_dim", "corr_levels", "iters", "mask_dim", "disp_init_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.corr_radius < 0:
            raise ValueError(f"corr_radius must be >= 0, got {self.corr_radius!r}")
        if self.motion_dim <= 6:
            raise ValueError(f"motion_dim must exceed the 6 raw state channels, got {self.motion_dim!r}")
        if not (math.isfinite(self.sf_update_scale) and self.sf_update_scale > 0):
            raise ValueError(f"sf_update_scale must be a positive finite number, got {self.sf_update_scale!r}")
        if not self.baseline > 0:
            raise ValueError(f"baseline must be positive (metres), got {self.baseline!r}")
        if not 0 < self.max_disp <= 1:
            raise ValueError(f"max_disp must be in (0, 1] (fraction of image width), got {self.max_disp!r}")

    # ---- conversions -------------------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        """Plain dict (tuples as lists), JSON/YAML friendly."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "RAFTMSFConfig":
        """Build from a mapping; unknown keys raise ValueError naming them (missing keys take defaults)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown RAFTMSFConfig field(s): {', '.join(unknown)}; known fields: {', '.join(sorted(known))}")
        return cls(**dict(data))

    def to_json(self, path: Union[str, os.PathLike, None] = None) -> str:
        """JSON text; written to ``path`` (atomically) when given."""
        text = json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"
        if path is not None:
            atomic_write_text(path, text)
        return text

    @classmethod
    def from_json(cls, path_or_text: Union[str, os.PathLike]) -> "RAFTMSFConfig":
        """From a JSON file path, or from JSON text (a string starting with '{')."""
        text = str(path_or_text)
        if not text.lstrip().startswith("{"):
            text = Path(path_or_text).read_text()
        return cls.from_dict(json.loads(text))

    def to_yaml(self, path: Union[str, os.PathLike, None] = None) -> str:
        """YAML text (flat mapping of the fields); written to ``path`` (atomically) when given."""
        text = yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)
        if path is not None:
            atomic_write_text(path, text)
        return text

    @classmethod
    def from_yaml(cls, path: Union[str, os.PathLike]) -> "RAFTMSFConfig":
        """From a YAML file holding a flat mapping of the fields (or ``model: {...}``)."""
        data = yaml.safe_load(Path(path).read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping of RAFTMSFConfig fields, got {type(data).__name__}")
        if set(data) == {"model"} and isinstance(data["model"], dict):
            data = data["model"]
        return cls.from_dict(data)

    @classmethod
    def from_file(cls, path: Union[str, os.PathLike]) -> "RAFTMSFConfig":
        """From a .json or .yaml/.yml file (by suffix)."""
        suffix = Path(path).suffix.lower()
        if suffix == ".json":
            return cls.from_json(Path(path))
        if suffix in (".yaml", ".yml"):
            return cls.from_yaml(path)
        raise ValueError(f"config file must end in .json, .yaml or .yml, got {str(path)!r}")


#: Named configs shipped with the package: raft_msf/configs/model_<name>.yaml.
PRESETS = ("raft_msf", "release", "small")


def load_config(name_or_path: Union[str, os.PathLike]) -> RAFTMSFConfig:
    """A shipped preset by name or a .yaml/.json file.

    Presets: 'raft_msf' (the recommended model at the released size), 'release' (the released
    model's behaviour exactly, what :func:`raft_msf.weights.convert_released_checkpoint` builds),
    'small' (CPU demo size).
    """
    text = str(name_or_path)
    if text in PRESETS:
        return RAFTMSFConfig.from_yaml(Path(__file__).resolve().parent.parent / "configs" / f"model_{text}.yaml")
    path = Path(name_or_path)
    if not path.is_file():
        raise ValueError(f"model config {text!r} is neither a preset ({', '.join(PRESETS)}) nor an existing file")
    return RAFTMSFConfig.from_file(path)
