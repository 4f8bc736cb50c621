"""Image augmentation of RAD and DrQ: a random shift of +-pad pixels (replicate padding)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def random_shift(
    images: torch.Tensor, pad: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Shift each image of a (B, C, H, W) batch by its own integer offset in [-pad, pad].

    Padding replicates the border pixels, then a crop of the original size is taken.
    """
    if pad <= 0:
        return images
    b, c, h, w = images.shape
    padded = F.pad(images.float(), (pad, pad, pad, pad), mode="replicate")
    shifts = torch.randint(0, 2 * pad + 1, (b, 2), device=images.device, generator=generator)
    rows = torch.arange(h, device=images.device)[None, :] + shifts[:, :1]  # (B, H)
    cols = torch.arange(w, device=images.device)[None, :] + shifts[:, 1:]  # (B, W)
    # Two gathers (rows, then columns) instead of one 3-index lookup: 2-3x faster on CPU.
    out = padded.gather(2, rows[:, None, :, None].expand(b, c, h, w + 2 * pad))
    out = out.gather(3, cols[:, None, None, :].expand(b, c, h, w))
    return out.to(images.dtype)
