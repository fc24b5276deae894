"""Camera frames shared by the dataset importers (HDF5 and LeRobot): the requested image size
and the resize applied to frames on import.

Examples:
    >>> import torch
    >>> parse_image_size(64)
    (64, 64)
    >>> frames = torch.zeros(2, 3, 128, 96, dtype=torch.uint8)  # [T, 3, H, W]
    >>> resize_images(frames, (64, 48)).shape
    torch.Size([2, 3, 64, 48])
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

__all__ = ["parse_image_size", "resize_images"]


def parse_image_size(image_size: int | Sequence[int] | None) -> tuple[int, int] | None:
    """``(H, W)`` from an int (square), a pair, or ``None`` (frames kept at their size).

    Raises:
        ValueError: not an int or a pair of positive ints.
    """
    if image_size is None:
        return None
    if isinstance(image_size, int):
        return (image_size, image_size)
    size = tuple(int(s) for s in image_size)
    if len(size) != 2 or min(size) <= 0:
        raise ValueError(f"image_size must be an int or (H, W), got {image_size!r}.")
    return size  # type: ignore[return-value]


def resize_images(img: torch.Tensor, size: tuple[int, int] | None) -> torch.Tensor:
    """uint8 ``[T, 3, H, W]`` resized to ``size`` (antialiased bilinear; ``None``: as is)."""
    if size is None or tuple(img.shape[-2:]) == size:
        return img
    out = F.interpolate(img.float(), size=size, mode="bilinear", antialias=True,
                        align_corners=False)
    return out.round_().clamp_(0, 255).to(torch.uint8)
