"""Argument checks, the masked mean and the channel norm shared by the loss terms."""

from __future__ import annotations

from typing import Literal, Optional

import torch
from torch import Tensor

__all__ = [
    "OutOfImage",
    "OUT_OF_IMAGE_MODES",
    "check_out_of_image",
    "check_map",
    "check_same_shape",
    "check_mask",
    "masked_mean",
    "channel_norm",
]

OutOfImage = Literal["exclude", "zero"]
#: What the photometric and point terms do with a pixel whose match leaves the other image (some
#: bilinear tap outside): leave it out of the means, or keep it with a zeroed sample (the release).
OUT_OF_IMAGE_MODES = ("exclude", "zero")


def check_out_of_image(out_of_image: str) -> None:
    """Raise ValueError unless ``out_of_image`` is one of :data:`OUT_OF_IMAGE_MODES`."""
    if out_of_image not in OUT_OF_IMAGE_MODES:
        raise ValueError(f"out_of_image must be one of {OUT_OF_IMAGE_MODES}, got {out_of_image!r}")


def check_map(tensor: Tensor, name: str, channels: Optional[int] = None) -> None:
    """Raise ValueError unless ``tensor`` is a 4-D (B, C, H, W) tensor (with C == channels if given)."""
    if not isinstance(tensor, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    if tensor.dim() != 4:
        expected = f"(B, {channels}, H, W)" if channels is not None else "(B, C, H, W)"
        raise ValueError(f"{name} must be a 4-D {expected} tensor, got shape {tuple(tensor.shape)}")
    if channels is not None and tensor.shape[1] != channels:
        raise ValueError(f"{name} must have {channels} channel(s), got shape {tuple(tensor.shape)}")


def check_same_shape(a: Tensor, b: Tensor, name_a: str, name_b: str, dims: str = "all") -> None:
    """Raise ValueError unless a and b agree in every dim (``dims="all"``) or in B, H, W (``dims="bhw"``)."""
    if dims == "all":
        if a.shape != b.shape:
            raise ValueError(f"{name_a} and {name_b} must have the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")
    elif (a.shape[0], *a.shape[2:]) != (b.shape[0], *b.shape[2:]):
        raise ValueError(
            f"{name_a} and {name_b} must have the same batch size and spatial size (B, ., H, W), "
            f"got {tuple(a.shape)} and {tuple(b.shape)}"
        )


def check_mask(mask: Tensor, like: Tensor, name: str) -> None:
    """Raise ValueError unless ``mask`` is a bool (B, 1, H, W) tensor matching ``like``'s B, H, W."""
    check_map(mask, name, channels=1)
    if mask.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool tensor, got {mask.dtype}")
    check_same_shape(mask, like, name, "the map it masks", dims="bhw")


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` (B, 1, H, W) over the pixels where ``mask`` (B, 1, H, W, bool) is True.

    Pooled over the whole batch (Self-Mono-SF's ``values[mask].mean()``). Unselected pixels
    take no part, not even in the gradient, so NaN there cannot leak. An empty mask gives 0
    (Self-Mono-SF gives NaN) so that a degenerate batch cannot poison the step.
    """
    selected = torch.where(mask, values, torch.zeros_like(values))
    count = mask.sum().clamp(min=1).to(values.dtype)  # clamp: empty mask -> 0 / 1
    return selected.sum() / count


def channel_norm(x: Tensor) -> Tensor:
    """Euclidean norm over the channels: (B, C, H, W) -> (B, 1, H, W).

    The value and gradient of ``x.norm(p=2, dim=1, keepdim=True)`` up to float rounding, a zero
    gradient where the norm is 0 included, written as the root of a channel sum of squares:
    torch's norm reduction over a strided dim 1 is far slower on CPU (torch 2.13, 2 threads, a
    (2, 3, 256, 832) map: 81 ms against 1.0 ms forward; ``benchmarks/model_ops.py``).
    """
    squares = (x * x).sum(dim=1, keepdim=True)
    positive = squares > 0
    # the inner where keeps sqrt's infinite derivative at 0 out of the graph
    root = torch.where(positive, squares, torch.ones_like(squares)).sqrt()
    return torch.where(positive, root, torch.zeros_like(squares))
