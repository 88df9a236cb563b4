"""Options of ``raft-msf demo`` and its named presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Dict, Tuple

__all__ = ["DemoConfig", "DEMO_PRESETS", "demo_config"]


@dataclass
class DemoConfig:
    """Options of ``raft-msf demo`` (each field is a command-line option of the same name).

    The defaults finish in about ten minutes on 2 CPU cores (``--preset long``: about half
    an hour); raise ``train_steps``, the data sizes or the image size for a longer run
    (docs/flow_learning.md has what the longer runs measured).
    ``train_overrides`` are extra ``key.sub=value`` settings of the training config (``--set``),
    applied after the demo's own, e.g. ``loss.sf_smooth_weight=200`` or ``model.mask_init=default``.
    ``finetune_pairs`` > 0 adds the semi-supervised stage: that many labelled synthetic pairs (of
    scenes outside both the training drives and the evaluation pairs) fine-tune the
    self-supervised model for ``finetune_steps`` steps, scored as one more row.
    """

    out_dir: str = "demo_out"
    data_dir: str = ""  # "" means <out_dir>/data; reused when it holds the same synthetic config
    height: int = 128
    width: int = 416
    num_sequences: int = 6
    frames_per_sequence: int = 12
    num_eval_pairs: int = 16
    train_height: int = 96  # training resolution (the augmentation crops and resizes to it)
    train_width: int = 320
    train_steps: int = 500
    batch_size: int = 2
    iters: int = 4
    lr: float = 4e-4
    model: str = "small"  # a model preset (small, raft_msf) or a model YAML
    seed: int = 0
    threads: int = 0  # 0: torch's default
    picture_pair: int = 0  # which evaluation pair the pictures show
    finetune_pairs: int = 0  # labelled pairs of the semi-supervised stage; 0: no fine-tuning
    finetune_steps: int = 150
    preset: str = "default"  # the preset these values started from (DEMO_PRESETS)
    train_overrides: Tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ("height", "width", "train_height", "train_width"):
            value = getattr(self, name)
            if value < 64 or value % 8:
                raise ValueError(f"demo {name} must be a multiple of 8 and >= 64, got {value}")
        for name in ("num_sequences", "num_eval_pairs", "train_steps", "batch_size", "iters", "finetune_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"demo {name} must be >= 1, got {getattr(self, name)}")
        if self.frames_per_sequence < 2:
            raise ValueError(f"demo frames_per_sequence must be >= 2, got {self.frames_per_sequence}")
        if not 0 <= self.picture_pair < self.num_eval_pairs:
            raise ValueError(f"demo picture_pair must be in [0, {self.num_eval_pairs}), got {self.picture_pair}")
        if self.threads < 0:
            raise ValueError(f"demo threads must be >= 0, got {self.threads}")
        if self.finetune_pairs < 0:
            raise ValueError(f"demo finetune_pairs must be >= 0, got {self.finetune_pairs}")
        if self.preset not in DEMO_PRESETS:
            raise ValueError(f"demo preset must be one of {', '.join(DEMO_PRESETS)}, got {self.preset!r}")
        self.train_overrides = tuple(str(o) for o in self.train_overrides)
        for item in self.train_overrides:
            if "=" not in item:
                raise ValueError(f"demo train override must look like key.sub=value, got {item!r}")


#: Named starting points: field values that differ from the defaults.
DEMO_PRESETS: Dict[str, Dict[str, Any]] = {
    "default": {},
    # About half an hour on 2 cores: twice the steps on the same drives. With twice the drives as
    # well (--num-sequences 12) the measured run learned no motion (docs/flow_learning.md, (e)).
    "long": {"train_steps": 1000},
    # The release's setting at the demo's scale (the small model and world, 500 steps): the model
    # switches of model_release.yaml, the loss of train_kitti_release.yaml (its three exact rules,
    # the 2^i smoothness divisor, max balancing, neither the CPU recipe's consistency term nor its
    # width-scaled smoothness), one model call per direction, lr 1e-4, no sf_update_scale.
    "release": {
        "lr": 1e-4,
        "train_overrides": (
            "model.disp_init_grad=false", "model.mask_init=default", "model.upsample_padding=zeros",
            "model.first_lookup_raw_logit=true", "model.sf_update_scale=1",
            "loss.per_iteration_smooth_divisor=true", "loss.stereo_shift=width_minus_one",
            "loss.out_of_image=zero", "loss.splat_rule=release", "loss.balance=max",
            "loss.sf_consistency_weight=0", "loss.smooth_reference_width=null", "passes=per_direction",
        ),
    },
}


def demo_config(preset: str = "default", **fields: Any) -> DemoConfig:
    """A :class:`DemoConfig` from a preset, with ``fields`` (explicit options) taking precedence."""
    if preset not in DEMO_PRESETS:
        raise ValueError(f"demo preset must be one of {', '.join(DEMO_PRESETS)}, got {preset!r}")
    known = {f.name for f in dataclasses.fields(DemoConfig)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"unknown demo option(s): {', '.join(unknown)}")
    values = {**DEMO_PRESETS[preset], **fields, "preset": preset}
    # explicit --set overrides come after the preset's own (they add to them, and win on a clash)
    values["train_overrides"] = (tuple(DEMO_PRESETS[preset].get("train_overrides", ()))
                                 + tuple(fields.get("train_overrides", ())))
    return DemoConfig(**values)
