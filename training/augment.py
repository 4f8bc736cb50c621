"""Image augmentation of RAD and DrQ: a random shift of +-pad pixels (replicate padding)."""

from __future__ import annotations

import torch


def replicate_pad(images: torch.Tensor, pad: int) -> torch.Tensor:
    """(B, C, H, W) -> (B, C, H + 2 pad, W + 2 pad), border pixels repeated, in any dtype
    (``F.pad`` replicate wants float; the replay's images are uint8). Slice copies: 10x
    faster than ``index_select`` with clamped indices on CPU."""
    b, c, h, w = images.shape
    out = images.new_empty(b, c, h + 2 * pad, w + 2 * pad)
    out[:, :, pad : pad + h, pad : pad + w] = images
    out[:, :, :pad, pad : pad + w] = images[:, :, :1]
    out[:, :, pad + h :, pad : pad + w] = images[:, :, -1:]
    out[..., :pad] = out[..., pad : pad + 1]
    out[..., pad + w :] = out[..., pad + w - 1 : pad + w]
    return out


def random_shift(
    images: torch.Tensor, pad: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Shift each image of a (B, C, H, W) batch by its own integer offset in [-pad, pad].

    Padding replicates the border pixels, then a crop of the original size is taken.
    """
    if pad <= 0:
        return images
    b, c, h, w = images.shape
    padded = replicate_pad(images, pad)
    width = w + 2 * pad
    shifts = torch.randint(0, 2 * pad + 1, (b, 2), device=images.device, generator=generator)
    # One gather over the flattened padded image, in the images' own dtype (uint8 in
    # training): 6x faster than two float gathers, which took a fifth of a DrQ update.
    rows = torch.arange(h, device=images.device)[:, None]
    crop = rows * width + torch.arange(w, device=images.device)
    index = crop.reshape(1, 1, h * w) + (shifts[:, 0] * width + shifts[:, 1])[:, None, None]
    flat = padded.reshape(b, c, -1).gather(2, index.expand(b, c, h * w))
    return flat.reshape(b, c, h, w)
