"""Model weights on disk: safetensors tensors + the model config as JSON, never a pickle.

Layout: ``save_weights(model, "weights/kitti")`` writes the directory ``weights/kitti/`` with

    model.safetensors   the state dict (the config JSON is also in its metadata, key "raft_msf_config")
    config.json         RAFTMSFConfig fields

Each file is written to a temporary name in the same directory and renamed (os.replace), so
an interrupted save never leaves a torn file. :func:`load_weights` accepts the directory, its
model.safetensors, or any ``.safetensors`` file that carries the config in its metadata (or
has a ``<stem>.json`` beside it).

:func:`convert_released_checkpoint` turns the released RAFT-MSF ``.ckpt`` (a torch pickle,
read with ``weights_only=True``) into the ``release`` model preset, and into this format.
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path
from typing import Dict, Mapping, Optional, Tuple, Union

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from .io_utils import atomic_path, atomic_write_text
from .model import RAFTMSF, RAFTMSFConfig, load_config

__all__ = ["WEIGHTS_FILE", "CONFIG_FILE", "save_weights", "load_weights", "load_state_dict_strict",
           "convert_released_state_dict", "convert_released_checkpoint"]

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
_META_KEY = "raft_msf_config"
PathLike = Union[str, os.PathLike]


def save_weights(model: RAFTMSF, path: PathLike) -> Path:
    """Write ``path/model.safetensors`` and ``path/config.json`` (directory created). Returns the directory."""
    if not isinstance(model, RAFTMSF):
        raise TypeError(f"save_weights expects a RAFTMSF model, got {type(model).__name__}")
    directory = Path(path)
    directory.mkdir(parents=True, exist_ok=True)
    config_json = model.config.to_json()
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    with atomic_path(directory / WEIGHTS_FILE) as tmp:
        save_file(tensors, str(tmp), metadata={_META_KEY: config_json, "format": "pt"})
    atomic_write_text(directory / CONFIG_FILE, config_json)
    return directory


def _resolve(path: PathLike) -> Tuple[Path, Optional[Path]]:
    """(weights file, config file or None) for a directory or a .safetensors path."""
    p = Path(path)
    if p.is_dir():
        weights = p / WEIGHTS_FILE
        if not weights.is_file():
            raise FileNotFoundError(f"{p} is a directory without {WEIGHTS_FILE}")
        config = p / CONFIG_FILE
        return weights, config if config.is_file() else None
    if not p.is_file():
        raise FileNotFoundError(f"weights not found: {p} (expected a directory written by save_weights or a .safetensors file)")
    if p.suffix != ".safetensors":
        raise ValueError(f"{p}: expected a .safetensors file or a weights directory (pickled checkpoints are not loaded; "
                         "use convert_released_checkpoint for the released .ckpt)")
    for candidate in (p.with_suffix(".json"), p.with_name(CONFIG_FILE)):
        if candidate.is_file():
            return p, candidate
    return p, None


def load_state_dict_strict(model: torch.nn.Module, tensors: Mapping[str, torch.Tensor], source: str = "weights") -> None:
    """Load ``tensors`` into ``model``, raising ValueError that lists missing, unexpected and mismatched keys."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    mismatched = sorted(
        f"{k}: file {tuple(tensors[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in set(expected) & set(tensors) if tuple(tensors[k].shape) != tuple(expected[k].shape)
    )
    if missing or unexpected or mismatched:
        parts = []
        for label, keys in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", mismatched)):
            if keys:
                shown = ", ".join(keys[:12]) + (f", ... ({len(keys) - 12} more)" if len(keys) > 12 else "")
                parts.append(f"{len(keys)} {label}: {shown}")
        raise ValueError(f"{source} do not match the model config; " + "; ".join(parts))
    model.load_state_dict(dict(tensors), strict=True)


def load_weights(path: PathLike, map_location: Union[str, torch.device] = "cpu",
                 config: Optional[RAFTMSFConfig] = None) -> RAFTMSF:
    """Build a RAFTMSF from the stored config and load its tensors (safetensors only; nothing is unpickled).

    Args:
        path: a directory written by :func:`save_weights`, or a ``.safetensors`` file.
        map_location: device for the model.
        config: overrides the stored config (e.g. to change ``iters`` or ``mixed_precision``).

    Raises:
        ValueError: no config found, or the tensors do not match it (missing / unexpected /
            mismatched-shape keys are listed).
    """
    weights, config_path = _resolve(path)
    with safe_open(str(weights), framework="pt", device="cpu") as f:
        metadata = f.metadata() or {}
        tensors: Dict[str, torch.Tensor] = {k: f.get_tensor(k) for k in f.keys()}
    if config is None:
        if config_path is not None:
            config = RAFTMSFConfig.from_json(config_path)
        elif _META_KEY in metadata:
            config = RAFTMSFConfig.from_json(metadata[_META_KEY])
        else:
            raise ValueError(f"{weights}: no model config ({CONFIG_FILE} beside it or '{_META_KEY}' metadata); "
                             "pass config=RAFTMSFConfig(...)")
    model = RAFTMSF.from_config(config)
    load_state_dict_strict(model, tensors, source=f"weights in {weights}")
    return model.to(map_location)


# ---- the released checkpoint ---------------------------------------------------------------

#: Prefixes of the release's saved names: ``ModelAndLoss._model`` and the DistributedDataParallel
#: wrapper (the published checkpoint has both, ``_model.module.``; the release's loader strips them).
_RELEASE_PREFIXES = ("_model.", "module.")

# Released module names -> ours (Bayrambai/raft-msf models/raft_sf.py, update.py, extractor.py).
_RENAMES = [
    (r"^disp_head\.0\.0\.", "disp_init_head.layers.0."),
    (r"^disp_head\.1\.0\.", "disp_init_head.layers.2."),
    (r"^update_block\.encoder\.convc1\.", "update_block.encoder.corr.0."),
    (r"^update_block\.encoder\.convc2\.", "update_block.encoder.corr.2."),
    (r"^update_block\.encoder\.convf1\.", "update_block.encoder.flow.0."),
    (r"^update_block\.encoder\.convf2\.", "update_block.encoder.flow.2."),
    (r"^update_block\.encoder\.convd1\.", "update_block.encoder.disp.0."),
    (r"^update_block\.encoder\.convd2\.", "update_block.encoder.disp.2."),
    (r"^update_block\.encoder\.convsf1\.", "update_block.encoder.sf.0."),
    (r"^update_block\.encoder\.convsf2\.", "update_block.encoder.sf.2."),
    (r"^update_block\.conv_d1\.(\d)\.0\.", lambda m: f"update_block.disp_head.{2 * int(m.group(1))}."),
    (r"^update_block\.conv_sf\.(\d)\.0\.", lambda m: f"update_block.sf_head.{2 * int(m.group(1))}."),
]
# Dropped: the unused sf_head, RAFT's leftover flow_head (in the release's first checkpoints) and the
# encoders' norm3, which is the same BatchNorm as downsample.1 (stored under both names).
_DROP = (re.compile(r"^sf_head\."), re.compile(r"^update_block\.flow_head\."), re.compile(r"\.norm3\."))


def convert_released_state_dict(state_dict: Mapping[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """Map a released RAFT-MSF state dict onto :class:`RAFTMSF` names.

    Strips the ``_model.`` / ``module.`` prefixes (any of them, in that order), drops the unused
    ``sf_head``, leftover RAFT ``update_block.flow_head`` keys and the encoders' ``norm3`` aliases
    (the same BatchNorm is also stored as ``downsample.1``), and renames the update-block and
    init-head modules. Which keys the result must hold is checked when it is loaded
    (:func:`load_state_dict_strict`).

    Raises:
        ValueError: a value is not a tensor (the key is named).
    """
    out: Dict[str, torch.Tensor] = {}
    for key, value in state_dict.items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"released state dict entry {key!r} is a {type(value).__name__}, expected a tensor")
        k = key
        for prefix in _RELEASE_PREFIXES:
            if k.startswith(prefix):
                k = k[len(prefix):]
        if any(p.search(k) for p in _DROP):
            continue
        for pattern, repl in _RENAMES:
            k = re.sub(pattern, repl, k)
        out[k] = value
    return out


def _released_state(ckpt: object, ckpt_path: PathLike) -> Mapping[str, torch.Tensor]:
    """The state dict of a loaded release checkpoint: wrapped ``{"state_dict": {...}, ...}`` or bare."""
    if not isinstance(ckpt, Mapping):
        raise ValueError(f"{ckpt_path}: expected the release's checkpoint (a dict with a 'state_dict' entry) "
                         f"or a bare state dict, got a {type(ckpt).__name__}")
    if "state_dict" in ckpt:
        state = ckpt["state_dict"]
        if not isinstance(state, Mapping):
            raise ValueError(f"{ckpt_path}: 'state_dict' holds a {type(state).__name__}, expected a dict of tensors")
        return state
    others = sorted(str(k) for k, v in ckpt.items() if not isinstance(v, torch.Tensor))
    if others or not ckpt:
        shown = ", ".join(others[:8]) + (f", ... ({len(others) - 8} more)" if len(others) > 8 else "")
        raise ValueError(f"{ckpt_path}: neither the release's checkpoint (no 'state_dict' entry) nor a bare state dict "
                         f"of tensors ({'empty' if not ckpt else 'non-tensor entries: ' + shown})")
    return ckpt


def convert_released_checkpoint(ckpt_path: PathLike, out_dir: Optional[PathLike] = None, **config_overrides) -> RAFTMSF:
    """Load the released ``.ckpt`` (``torch.load(weights_only=True)``) into the ``release`` preset.

    Args:
        ckpt_path: the release's checkpoint, ``{"state_dict": {"_model.module.<name>": tensor, ...}, ...}``
            as its training saves it, or a bare state dict (with or without the prefixes).
        out_dir: also written there with :func:`save_weights`; :func:`load_weights` then restores
            the release's config with the weights.
        config_overrides: :class:`RAFTMSFConfig` fields that replace the preset's (e.g. ``iters=6``).

    Returns:
        The model, built from ``load_config("release")`` plus the overrides.

    Raises:
        ValueError: not a checkpoint, an unknown override, or tensors that do not match the model
            (missing, unexpected and mismatched keys are listed by their converted names).
    """
    config = load_config("release")
    unknown = sorted(set(config_overrides) - {f.name for f in dataclasses.fields(RAFTMSFConfig)})
    if unknown:
        raise ValueError(f"unknown RAFTMSFConfig field(s) in the overrides: {', '.join(unknown)}")
    config = dataclasses.replace(config, **config_overrides)
    ckpt = torch.load(str(ckpt_path), map_location="cpu", weights_only=True)
    state = _released_state(ckpt, ckpt_path)
    model = RAFTMSF.from_config(config)
    load_state_dict_strict(model, convert_released_state_dict(state), source=f"converted tensors of {ckpt_path}")
    if out_dir is not None:
        save_weights(model, out_dir)
    return model
