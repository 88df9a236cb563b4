"""Typed training configuration: ``TrainConfig`` and its sections, YAML round trip, CLI overrides.

A training run is described by one YAML file (``raft_msf/configs/train_*.yaml``) plus
``key.sub=value`` overrides from the command line::

    cfg = load_train_config("raft_msf/configs/train_small_cpu.yaml", ["total_steps=50", "optim.lr=2e-4"])

Every key is checked against the dataclass fields: an unknown key, or a value of the wrong type,
raises :class:`ConfigError` naming the key, what was expected and what arrived. The model section
is either a nested mapping of :class:`raft_msf.model.config.RAFTMSFConfig` fields or the path of a
model YAML (absolute, relative to the training YAML, or a file name in ``raft_msf/configs``); it is
resolved at load time, so ``to_dict``/``to_yaml`` always write the full model config and a saved
config reproduces the run on its own.
"""

from __future__ import annotations

import dataclasses
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Literal, Mapping, Optional, Sequence, Tuple, Union

import yaml

from ..geometry import FLIP_CONVENTIONS, FlipConvention
from ..io_utils import atomic_write_text
from ..model.config import PRESETS as MODEL_PRESETS
from ..model.config import load_config as load_model_preset
from .grad_stats import DEFAULT_GRAD_NORM_GROUPS
from .schedule import SCHEDULES, Schedule

__all__ = [
    "ConfigError",
    "DataConfig",
    "AugmentationConfig",
    "LossConfig",
    "OptimConfig",
    "FinetuneConfig",
    "TrainConfig",
    "load_train_config",
    "apply_overrides",
    "resolve_model_config",
    "CONFIG_DIR",
]

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

MixedPrecision = Literal["none", "bf16", "fp16"]
#: How the trainer runs the two directions of a pair: one batch of 2B (``forward_bidirectional``)
#: or one model call per direction (the release's run_raft; see ``trainer.PerDirectionPasses``).
Passes = Literal["batched", "per_direction"]
PASSES = ("batched", "per_direction")


class ConfigError(ValueError):
    """A configuration key is unknown, or its value has the wrong type or an invalid value."""


# --------------------------------------------------------------------------------------------
# sections
# --------------------------------------------------------------------------------------------


@dataclass
class DataConfig:
    """KITTI raw training (and self-supervised validation) data."""

    root: str = ""  # KITTI raw root (the folder holding 2011_09_26/ ...)
    split_file: str = ""  # training split (lines "date/drive frame" or image paths); relative to root if not absolute
    val_split_file: Optional[str] = None  # validation split (self-supervised loss); None: no validation
    val_root: Optional[str] = None  # None: same as root
    image_ext: str = "auto"
    crop_size: Optional[Tuple[int, int]] = (370, 1224)  # dataset-level random crop (REFERENCE §6.4); None: full frame
    flip_prob: float = 0.5  # dataset-level flip that swaps the views
    on_error: Literal["raise", "skip"] = "raise"
    num_workers: int = 4
    val_batch_size: int = 1
    val_max_batches: Optional[int] = None  # None: the whole validation split


@dataclass
class AugmentationConfig:
    """Batch augmentation: the arguments of ``raft_msf.data.augmentation.SceneFlowAugmentation``.

    ``enabled=False`` only resizes to ``output_size`` (``ResizeOnly``), as validation does.
    """

    enabled: bool = True
    output_size: Tuple[int, int] = (256, 832)
    scale_range: Tuple[float, float] = (0.93, 1.0)
    max_translation: float = 0.07
    photometric_prob: float = 0.5
    gamma_range: Tuple[float, float] = (0.8, 1.2)
    brightness_range: Tuple[float, float] = (0.5, 2.0)
    color_range: Tuple[float, float] = (0.8, 1.2)
    photometric_per_sample: bool = False
    exact_corners: bool = False
    # consistent: images and intrinsics on one map; release: the release's sampling grid and
    # intrinsics (its images lag their intrinsics by 0-1 source px)
    geometry: Literal["consistent", "release"] = "consistent"


@dataclass
class LossConfig:
    """Arguments of ``raft_msf.losses.SelfSupSceneFlowLoss`` (REFERENCE §4.5-4.6), same names and defaults."""

    ssim_weight: float = 0.85
    disp_smooth_weight: float = 0.1
    sf_points_weight: float = 0.2
    sf_smooth_weight: float = 200.0
    sf_consistency_weight: float = 0.0  # forward-backward scene-flow consistency (not in the paper's loss)
    smooth_beta: float = 10.0
    gamma: float = 0.8
    per_iteration_smooth_divisor: bool = False  # True: the release's 2^ii smoothness divisor (REFERENCE §3.6 item 2)
    baseline: float = 0.54
    use_occlusion: bool = True
    smooth_reference_width: Optional[float] = None  # 832: smoothness scaled by (W/832)^2, the paper's balance at any width
    sf_photometric: Literal["ssim_l1", "census"] = "ssim_l1"  # scene-flow image term: Self-Mono-SF's or a soft census
    balance: Literal["max", "none"] = "max"  # L_D, L_S rescaled to the larger (the paper) or summed
    sf_image_scales: int = 1  # sf image term averaged over full and 2x, 4x, ... downsampled copies; 1: the paper
    stereo_shift: Literal["width", "width_minus_one"] = "width"  # stereo shift d*W, or d*(W-1) (the release)
    out_of_image: Literal["exclude", "zero"] = "exclude"  # matches leaving the image: left out, or zeroed (the release)
    splat_rule: Literal["per_tap", "release"] = "per_tap"  # occlusion splat: taps dropped singly, or the release's kernel


@dataclass
class OptimConfig:
    """Adam + a learning-rate schedule (stepped once per optimizer step; see raft_msf.train.schedule) + clipping."""

    lr: float = 1e-4
    betas: Tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    weight_decay: float = 0.0
    milestones: List[int] = field(default_factory=list)
    lr_gamma: float = 0.5
    grad_clip: Optional[float] = 1.0  # max global L2 norm after AMP unscale; None or 0: no clipping
    schedule: Schedule = "multistep"  # multistep (milestones, lr_gamma, warmup_steps) | onecycle (RAFT's)
    warmup_steps: int = 0  # multistep only: linear warm-up over this many steps
    onecycle_pct_start: float = 0.05  # onecycle only: share of the run spent warming up (RAFT: 0.05)


@dataclass
class FinetuneConfig:
    """Semi-supervised fine-tuning (REFERENCE §5): each batch = ``gt_per_batch`` KITTI 2015 + ``raw_per_batch`` raw."""

    kitti2015_root: str = ""  # folder holding training/image_2, disp_occ_0, ... (KITTI Scene Flow 2015 layout)
    gt_indices: Optional[List[int]] = None  # None: all 200; e.g. the 160 training scenes of stage 1
    gt_per_batch: int = 1
    raw_per_batch: int = 3
    init_weights: Optional[str] = None  # weights (raft_msf.weights format) or a training checkpoint to start from
    loss: Dict[str, Any] = field(default_factory=dict)  # keyword arguments of the semi-supervised loss


@dataclass
class TrainConfig:
    """Everything a training run needs. ``batch_size`` is per process; global = batch_size x world x grad_accum."""

    data: DataConfig = field(default_factory=DataConfig)
    augmentation: AugmentationConfig = field(default_factory=AugmentationConfig)
    model: Any = None  # RAFTMSFConfig (resolved from a mapping or a model YAML path at load)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    finetune: FinetuneConfig = field(default_factory=FinetuneConfig)

    iters: Optional[int] = None  # GRU iterations in training; None: the model config's default
    batch_size: int = 2
    grad_accum_steps: int = 1
    total_steps: int = 1000
    mixed_precision: MixedPrecision = "none"  # bf16 works on CPU and GPU; fp16 (with GradScaler) needs CUDA
    # batched: both directions as one batch of 2B (the context encoder's batch norm sees both frames);
    # per_direction: one call per direction, as the release (batch norm per direction's batch of B)
    passes: Passes = "batched"
    # principal point of every flipped image in training (the dataset's view-swapping flip, the
    # loss's flipped right-view passes, fine-tuning's flipped-left pass): pixel, W - 1 - c_x
    # (centres at integers); release, W - c_x (raft_msf.geometry.flip_intrinsics)
    flip_convention: FlipConvention = "pixel"
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3  # numbered checkpoints kept (the newest); 0: keep all
    disparity_only_steps: int = 0  # train on L_D alone for the first N steps (sf terms still logged); 0: the paper
    val_every: int = 0  # 0: no validation during training
    log_every: int = 10
    seed: int = 1
    output_dir: str = "runs/train"
    device: str = "auto"  # auto | cpu | cuda | cuda:N (under torchrun: cuda:LOCAL_RANK)
    num_threads: Optional[int] = None  # torch.set_num_threads for CPU runs; None: leave torch's default
    progress: bool = True  # tqdm progress bar (rank 0)
    tensorboard: bool = True  # scalars + images when the tensorboard package is installed
    image_every: int = 0  # TensorBoard images every N steps; 0: never
    ddp_find_unused_parameters: bool = False
    # parameter-name prefixes whose gradient norms are logged each step as grad_norm.<prefix>
    grad_norm_groups: List[str] = field(default_factory=lambda: list(DEFAULT_GRAD_NORM_GROUPS))

    def __post_init__(self) -> None:
        if self.model is None:
            self.model = resolve_model_config({})

    # -- dict / YAML ------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], base_dir: Optional[Union[str, Path]] = None) -> "TrainConfig":
        """Build from a nested mapping; unknown keys and wrong types raise :class:`ConfigError`."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"a training config must be a mapping, got {type(data).__name__}")
        data = dict(data)
        model = data.pop("model", None)
        cfg = _from_mapping(cls, data, "")
        cfg.model = resolve_model_config(model if model is not None else {}, base_dir=base_dir)
        cfg.validate()
        return cfg

    def to_dict(self) -> Dict[str, Any]:
        """Plain nested dict (lists, no tuples) of every field, the model config included."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = _model_to_dict(value) if f.name == "model" else _to_plain(value)
        return out

    @classmethod
    def from_yaml(cls, path: Union[str, Path]) -> "TrainConfig":
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except OSError as exc:
            raise ConfigError(f"cannot read training config {path}: {exc}") from exc
        except yaml.YAMLError as exc:
            raise ConfigError(f"training config {path} is not valid YAML: {exc}") from exc
        return cls.from_dict(data or {}, base_dir=path.parent)

    def to_yaml(self, path: Optional[Union[str, Path]] = None) -> str:
        """YAML text of :meth:`to_dict`; also written (atomically) to ``path`` when given."""
        text = yaml.safe_dump(self.to_dict(), sort_keys=False)
        if path is not None:
            atomic_write_text(Path(path), text)
        return text

    # -- checks -----------------------------------------------------------------------------

    def validate(self) -> None:
        """Value checks that do not need a device (types are checked on load)."""
        positive = {
            "batch_size": self.batch_size,
            "grad_accum_steps": self.grad_accum_steps,
            "total_steps": self.total_steps,
            "log_every": self.log_every,
            "finetune.gt_per_batch": self.finetune.gt_per_batch,
        }
        for key, value in positive.items():
            if value < 1:
                raise ConfigError(f"{key} must be >= 1, got {value}")
        nonneg = {
            "checkpoint_every": self.checkpoint_every,
            "keep_checkpoints": self.keep_checkpoints,
            "val_every": self.val_every,
            "disparity_only_steps": self.disparity_only_steps,
            "image_every": self.image_every,
            "data.num_workers": self.data.num_workers,
            "finetune.raw_per_batch": self.finetune.raw_per_batch,
        }
        for key, value in nonneg.items():
            if value < 0:
                raise ConfigError(f"{key} must be >= 0, got {value}")
        if self.iters is not None and self.iters < 1:
            raise ConfigError(f"iters must be >= 1 or null, got {self.iters}")
        if self.mixed_precision not in ("none", "bf16", "fp16"):
            raise ConfigError(f"mixed_precision must be one of none, bf16, fp16, got {self.mixed_precision!r}")
        if self.passes not in PASSES:
            raise ConfigError(f"passes must be one of {', '.join(PASSES)}, got {self.passes!r}")
        if self.augmentation.geometry == "release" and self.augmentation.exact_corners:
            raise ConfigError(
                "augmentation.exact_corners=true needs augmentation.geometry=consistent "
                "(the release's grid has no exact-corner variant)"
            )
        if self.flip_convention not in FLIP_CONVENTIONS:
            raise ConfigError(f"flip_convention must be one of {', '.join(FLIP_CONVENTIONS)}, got {self.flip_convention!r}")
        if not 0.0 <= self.data.flip_prob <= 1.0:
            raise ConfigError(f"data.flip_prob must be in [0, 1], got {self.data.flip_prob}")
        if self.optim.lr <= 0:
            raise ConfigError(f"optim.lr must be > 0, got {self.optim.lr}")
        if self.optim.schedule not in SCHEDULES:
            raise ConfigError(f"optim.schedule must be one of {', '.join(SCHEDULES)}, got {self.optim.schedule!r}")
        if self.optim.warmup_steps < 0:
            raise ConfigError(f"optim.warmup_steps must be >= 0, got {self.optim.warmup_steps}")
        if not 0.0 < self.optim.onecycle_pct_start < 1.0:
            raise ConfigError(f"optim.onecycle_pct_start must be in (0, 1), got {self.optim.onecycle_pct_start}")
        if list(self.optim.milestones) != sorted(self.optim.milestones):
            raise ConfigError(f"optim.milestones must be increasing, got {self.optim.milestones}")
        if self.device != "auto" and not (self.device == "cpu" or self.device.startswith("cuda")):
            raise ConfigError(f"device must be auto, cpu, cuda or cuda:N, got {self.device!r}")

    def check_device(self, device_type: str) -> None:
        """Errors that depend on the resolved device: fp16 needs CUDA."""
        if self.mixed_precision == "fp16" and device_type != "cuda":
            raise ConfigError(
                "mixed_precision=fp16 needs a CUDA device (float16 autocast + GradScaler); "
                f"this run is on {device_type!r}: use mixed_precision=bf16 on the CPU, or none"
            )

    def copy(self) -> "TrainConfig":
        return TrainConfig.from_dict(self.to_dict())


# --------------------------------------------------------------------------------------------
# model section
# --------------------------------------------------------------------------------------------


def _model_config_class():
    from raft_msf.model.config import RAFTMSFConfig

    return RAFTMSFConfig


def _find_model_yaml(name: str, base_dir: Optional[Union[str, Path]]) -> Path:
    candidates = [Path(name)]
    if base_dir is not None:
        candidates.append(Path(base_dir) / name)
    candidates.append(CONFIG_DIR / name)
    for cand in candidates:
        if cand.is_file():
            return cand
    tried = ", ".join(str(c) for c in candidates)
    raise ConfigError(f"model config file {name!r} not found (tried {tried})")


def resolve_model_config(value: Any, base_dir: Optional[Union[str, Path]] = None) -> Any:
    """A RAFTMSFConfig from an instance, a mapping of its fields, a preset name or the path of a model YAML."""
    cls = _model_config_class()
    if isinstance(value, cls):
        return value
    if isinstance(value, str) and value in MODEL_PRESETS:
        return load_model_preset(value)
    if isinstance(value, (str, os.PathLike)):
        path = _find_model_yaml(str(value), base_dir)
        try:
            value = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"model config {path} is not valid YAML: {exc}") from exc
    if not isinstance(value, Mapping):
        raise ConfigError(f"model must be a mapping of model settings or a model YAML path, got {type(value).__name__}")
    if dataclasses.is_dataclass(cls):
        # typed check with our own machinery (clear messages), then the class's own validation if any
        checked = _from_mapping(cls, dict(value), "model.")
        if hasattr(cls, "from_dict"):
            return cls.from_dict(_to_plain(checked))
        return checked
    if hasattr(cls, "from_dict"):
        return cls.from_dict(dict(value))
    return cls(**value)


def _model_to_dict(model_cfg: Any) -> Dict[str, Any]:
    if hasattr(model_cfg, "to_dict"):
        return _to_plain(model_cfg.to_dict())
    return _to_plain(model_cfg)


# --------------------------------------------------------------------------------------------
# typed conversion
# --------------------------------------------------------------------------------------------


def _to_plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is Union:
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (list, List, Sequence):
        return f"list of {_type_name(typing.get_args(tp)[0])}" if typing.get_args(tp) else "list"
    if origin in (tuple, Tuple):
        args = typing.get_args(tp)
        return f"{len(args)}-element list of " + "/".join(_type_name(a) for a in args) if args else "list"
    if origin in (dict, Dict, Mapping):
        return "mapping"
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check (and gently convert: int -> float, '1e-4' -> float, list -> tuple) ``value`` against ``tp``."""
    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)

    def fail() -> "typing.NoReturn":
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})")

    if origin is Union:
        if value is None:
            if type(None) in args:
                return None
            fail()
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, key)
            except ConfigError as exc:
                errors.append(exc)
        fail()
    if origin is Literal:
        if value in args:
            return value
        fail()
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            fail()
        return _from_mapping(tp, dict(value), key + ".")
    if tp is bool:
        if isinstance(value, bool):
            return value
        fail()
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, str):  # "2e5": PyYAML reads it as a string
            try:
                as_float = float(value)
            except ValueError:
                fail()
            if as_float.is_integer():
                return int(as_float)
        if isinstance(value, float) and value.is_integer() and abs(value) >= 1000:  # 2.0e5
            return int(value)
        fail()
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # PyYAML reads "1e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                fail()
        fail()
    if tp is str:
        if isinstance(value, str):
            return value
        if isinstance(value, os.PathLike):
            return os.fspath(value)
        fail()
    if origin in (list, List, Sequence) or tp in (list, List):
        if not isinstance(value, (list, tuple)):
            fail()
        item = args[0] if args else Any
        return [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin in (tuple, Tuple):
        if not isinstance(value, (list, tuple)):
            fail()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if args and len(value) != len(args):
            fail()
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args or [Any] * len(value))))
    if origin in (dict, Dict, Mapping) or tp in (dict, Dict):
        if not isinstance(value, Mapping):
            fail()
        return dict(value)
    if isinstance(tp, type):
        if isinstance(value, tp):
            return value
        fail()
    return value


def _hints(cls: type) -> Dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # noqa: BLE001 - unresolvable forward refs: fall back to no checking
        return {f.name: Any for f in dataclasses.fields(cls)}


def _from_mapping(cls: type, data: Dict[str, Any], prefix: str) -> Any:
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(
            f"unknown config key{'s' if len(unknown) > 1 else ''} "
            + ", ".join(repr(prefix + u) for u in unknown)
            + f"; valid keys{(' under ' + prefix.rstrip('.')) if prefix else ''}: "
            + ", ".join(names)
        )
    kwargs = {}
    for name in names:
        if name not in data:
            continue
        tp = hints.get(name, Any)
        if prefix == "" and name == "model" and cls is TrainConfig:
            kwargs[name] = data[name]
            continue
        kwargs[name] = _coerce(data[name], tp, prefix + name)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{prefix.rstrip('.') or cls.__name__}: {exc}") from exc


# --------------------------------------------------------------------------------------------
# overrides and loading
# --------------------------------------------------------------------------------------------


def _parse_override(item: str) -> Tuple[List[str], Any]:
    if "=" not in item:
        raise ConfigError(f"override {item!r} is not of the form key.sub=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {item!r} has an empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() != "" else ""
    except yaml.YAMLError:
        value = raw
    return key.split("."), value


def apply_overrides(data: Dict[str, Any], overrides: Sequence[str]) -> Dict[str, Any]:
    """Apply ``key.sub=value`` strings to a nested plain dict (values parsed as YAML scalars/lists).

    Only the structure is changed here; key names and types are checked when the dict becomes a
    :class:`TrainConfig`. Setting ``model=FILE`` replaces the whole model section with that file.
    """
    for item in overrides:
        parts, value = _parse_override(item)
        node = data
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part)
            if child is None:
                child = {}
                node[part] = child
            if not isinstance(child, dict):
                where = ".".join(parts[: depth + 1])
                raise ConfigError(f"override {item!r}: {where} is not a section (it holds {child!r})")
            node = child
        node[parts[-1]] = value
    return data


def load_train_config(path: Optional[Union[str, Path]], overrides: Sequence[str] = ()) -> TrainConfig:
    """Read a training YAML (or the defaults when ``path`` is None) and apply CLI overrides.

    ``path`` may also be a file name in ``raft_msf/configs`` (e.g. ``train_small_cpu.yaml``).
    """
    base_dir: Optional[Path] = None
    data: Dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file() and (CONFIG_DIR / p).is_file():
            p = CONFIG_DIR / p
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except OSError as exc:
            raise ConfigError(f"cannot read training config {p}: {exc}") from exc
        except yaml.YAMLError as exc:
            raise ConfigError(f"training config {p} is not valid YAML: {exc}") from exc
        if not isinstance(data, dict):
            raise ConfigError(f"training config {p} must hold a mapping, got {type(data).__name__}")
        base_dir = p.parent
    # a model given as a file must be expanded before model.* overrides can apply to it
    model_overrides = [o for o in overrides if o.split("=", 1)[0].strip() == "model"]
    for item in model_overrides:
        data["model"] = _parse_override(item)[1]
    if isinstance(data.get("model"), (str, os.PathLike)):
        data["model"] = _model_to_dict(resolve_model_config(data["model"], base_dir=base_dir))
    elif data.get("model") is None:
        data["model"] = {}
    rest = [o for o in overrides if o not in model_overrides]
    data = apply_overrides(data, rest)
    return TrainConfig.from_dict(data, base_dir=base_dir)


