"""Training checkpoints: save / load / find, atomically, loadable with ``torch.load(weights_only=True)``.

Layout inside a run's ``checkpoints/`` folder::

    step_00001000.pt   numbered checkpoints (the newest ``keep`` are kept)
    latest             text file holding the file name of the newest checkpoint

Each file is written to a temporary file in the same folder, fsynced, then ``os.replace``d
(:func:`raft_msf.io_utils.atomic_path`), and ``latest`` is updated the same way only after the
checkpoint is in place, so a crash (even SIGKILL) at any moment leaves the previous checkpoint
and pointer intact. Stray temporary files of a killed writer (``.step_*.pt.*.tmp``) are ignored
and removed by the next save.

Payload (plain containers, tensors and numbers only, hence ``weights_only``-safe): ``format``,
``version``, ``step``, ``epoch``, ``model``, ``optimizer``, ``scheduler``, ``scaler``, ``rng``
(python / numpy / torch / cuda / generators by name) and ``config`` (a plain dict), plus any
``extra`` entries the caller adds.
"""

from __future__ import annotations

import contextlib
import random
import re
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Union

import numpy as np
import torch

from raft_msf.io_utils import atomic_path, atomic_write_text

__all__ = [
    "CheckpointError",
    "CHECKPOINT_FORMAT",
    "checkpoint_name",
    "capture_rng_state",
    "restore_rng_state",
    "save_checkpoint",
    "load_checkpoint",
    "list_checkpoints",
    "latest_checkpoint",
    "prune_checkpoints",
]

CHECKPOINT_FORMAT = "raft_msf.train_checkpoint"
CHECKPOINT_VERSION = 1
LATEST_POINTER = "latest"
_NAME_RE = re.compile(r"^step_(\d+)\.pt$")

PathLike = Union[str, Path]


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read (torn, corrupt, not a training checkpoint) or none exists."""


def checkpoint_name(step: int) -> str:
    return f"step_{int(step):08d}.pt"


# --------------------------------------------------------------------------------------------
# RNG states as weights_only-safe payloads
# --------------------------------------------------------------------------------------------


def _numpy_state_to_plain(state: tuple) -> Dict[str, Any]:
    kind, keys, pos, has_gauss, cached = state
    return {
        "kind": str(kind),
        "keys": torch.from_numpy(np.asarray(keys, dtype=np.uint32).astype(np.int64)),
        "pos": int(pos),
        "has_gauss": int(has_gauss),
        "cached_gaussian": float(cached),
    }


def _numpy_state_from_plain(plain: Mapping[str, Any]) -> tuple:
    keys = plain["keys"].numpy().astype(np.uint32)
    return (plain["kind"], keys, int(plain["pos"]), int(plain["has_gauss"]), float(plain["cached_gaussian"]))


def capture_rng_state(generators: Optional[Mapping[str, torch.Generator]] = None) -> Dict[str, Any]:
    """Python, numpy, torch CPU and (if initialised) CUDA RNG states, plus named torch generators."""
    py_version, py_internal, py_gauss = random.getstate()
    state: Dict[str, Any] = {
        "python": [int(py_version), [int(x) for x in py_internal], py_gauss],
        "numpy": _numpy_state_to_plain(np.random.get_state()),
        "torch": torch.get_rng_state(),
        "cuda": [],
        "generators": {},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = [s for s in torch.cuda.get_rng_state_all()]
    for name, gen in (generators or {}).items():
        state["generators"][name] = gen.get_state()
    return state


def restore_rng_state(state: Mapping[str, Any], generators: Optional[Mapping[str, torch.Generator]] = None) -> None:
    """Inverse of :func:`capture_rng_state` (generators are restored in place, by name)."""
    py_version, py_internal, py_gauss = state["python"]
    random.setstate((int(py_version), tuple(int(x) for x in py_internal), py_gauss))
    np.random.set_state(_numpy_state_from_plain(state["numpy"]))
    torch.set_rng_state(state["torch"])
    cuda_states = state.get("cuda") or []
    if cuda_states and torch.cuda.is_available():
        n = min(len(cuda_states), torch.cuda.device_count())
        for i in range(n):
            torch.cuda.set_rng_state(cuda_states[i], device=i)
    saved = state.get("generators") or {}
    for name, gen in (generators or {}).items():
        if name in saved:
            gen.set_state(saved[name])


# --------------------------------------------------------------------------------------------
# save / load
# --------------------------------------------------------------------------------------------


def _state(obj: Any) -> Optional[Dict[str, Any]]:
    if obj is None:
        return None
    if hasattr(obj, "module") and isinstance(obj, torch.nn.Module) and hasattr(obj.module, "state_dict"):
        obj = obj.module  # DistributedDataParallel / DataParallel: store the plain model's keys
    return obj.state_dict()


def save_checkpoint(
    directory: PathLike,
    step: int,
    *,
    model: torch.nn.Module,
    optimizer: Optional[torch.optim.Optimizer] = None,
    scheduler: Any = None,
    scaler: Any = None,
    epoch: int = 0,
    config: Optional[Mapping[str, Any]] = None,
    generators: Optional[Mapping[str, torch.Generator]] = None,
    extra: Optional[Mapping[str, Any]] = None,
    keep: int = 0,
) -> Path:
    """Write ``directory/step_<step>.pt`` atomically, then point ``directory/latest`` at it.

    ``keep`` > 0 deletes all but the newest ``keep`` numbered checkpoints afterwards. Returns the path.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(directory)
    payload: Dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "step": int(step),
        "epoch": int(epoch),
        "model": _state(model),
        "optimizer": _state(optimizer),
        "scheduler": _state(scheduler),
        "scaler": _state(scaler),
        "rng": capture_rng_state(generators),
        "config": dict(config) if config is not None else None,
    }
    if extra:
        for key, value in extra.items():
            if key in payload:
                raise ValueError(f"extra checkpoint entry {key!r} collides with a reserved key")
            payload[key] = value
    path = directory / checkpoint_name(step)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    atomic_write_text(directory / LATEST_POINTER, path.name + "\n")
    if keep > 0:
        prune_checkpoints(directory, keep)
    return path


def load_checkpoint(path: PathLike, map_location: Union[str, torch.device, None] = "cpu") -> Dict[str, Any]:
    """Read a checkpoint with ``torch.load(weights_only=True)``.

    ``path`` may be a checkpoint file or a ``checkpoints/`` folder (then its newest valid one).
    A torn or corrupt file raises :class:`CheckpointError` naming it.
    """
    path = Path(path)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise CheckpointError(f"no training checkpoint in {path}")
        path = found
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling/zip error means an unreadable file
        raise CheckpointError(
            f"checkpoint {path} cannot be read (torn, truncated or not a torch file): {type(exc).__name__}: {exc}"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not a raft_msf training checkpoint (no format={CHECKPOINT_FORMAT!r})")
    if int(payload.get("version", 0)) > CHECKPOINT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {payload.get('version')}, newer than this raft_msf "
            f"(reads up to {CHECKPOINT_VERSION})"
        )
    payload["path"] = str(path)
    return payload


def list_checkpoints(directory: PathLike) -> List[Path]:
    """Numbered checkpoints in ``directory``, oldest first (temporary files excluded)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    found = []
    for p in directory.iterdir():
        m = _NAME_RE.match(p.name)
        if m and p.is_file():
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


def _is_loadable(path: Path) -> bool:
    try:
        load_checkpoint(path)
    except CheckpointError:
        return False
    return True


def latest_checkpoint(directory: PathLike, verify: bool = True) -> Optional[Path]:
    """The checkpoint named by ``latest``; falls back to the highest-numbered loadable file."""
    directory = Path(directory)
    pointer = directory / LATEST_POINTER
    if pointer.is_file():
        name = pointer.read_text().strip()
        cand = directory / name
        if name and _NAME_RE.match(name) and cand.is_file() and (not verify or _is_loadable(cand)):
            return cand
    for cand in reversed(list_checkpoints(directory)):
        if not verify or _is_loadable(cand):
            return cand
    return None


def prune_checkpoints(directory: PathLike, keep: int) -> List[Path]:
    """Delete all but the newest ``keep`` numbered checkpoints (never the one ``latest`` names)."""
    directory = Path(directory)
    pointer = directory / LATEST_POINTER
    protected = pointer.read_text().strip() if pointer.is_file() else ""
    removed = []
    ckpts = list_checkpoints(directory)
    for p in ckpts[: max(0, len(ckpts) - keep)]:
        if p.name == protected:
            continue
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
            removed.append(p)
    return removed


def _remove_stale_temporaries(directory: Path) -> None:
    for p in directory.iterdir():
        if p.name.startswith(".") and p.name.endswith(".tmp") and (".step_" in p.name or ".latest" in p.name):
            with contextlib.suppress(OSError):
                p.unlink()
