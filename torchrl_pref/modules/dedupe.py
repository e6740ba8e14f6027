"""Each distinct input once: the rows of a batch that a reward net would score twice.

Segments drawn from one store overlap, frames rendered from a low-dimensional state
repeat (a car resting in the valley of a 48x48 MountainCar frame is the same image at
many steps), and an augmented copy equals its original wherever the motion mask is
empty. A member scores identical inputs identically, so the batch can be reduced to
its distinct rows, scored once, and the rewards expanded back. Gathering the rewards
with the inverse index sums the gradient of every duplicate, so the loss and its
gradient are those of the full batch (up to the order of float summation).

Measured on the demo's preference batches (MountainCar, 48x48 grey, two sigmas):
36-38% of the frames a member's training step reads are duplicates.
"""

from __future__ import annotations

import torch

# keyed by (words per row, part, device)
_COEFFICIENTS: dict[tuple[int, int, str], torch.Tensor] = {}


def _row_bytes(rows: torch.Tensor) -> torch.Tensor:
    """``[N, ...]`` of any dtype as its raw bytes ``[N, bytes]`` (a view where possible)."""
    flat = rows.detach().reshape(rows.shape[0], -1).contiguous()
    return flat.view(torch.uint8) if flat.dtype != torch.uint8 else flat


def _words(data: torch.Tensor) -> torch.Tensor:
    """``[N, bytes]`` as int64 words: a view when a row is a whole number of 8-byte
    words (frames), else padded and widened from 32-bit words (sign-extended, so a
    difference in any byte of a word changes at least 32 bits of its product)."""
    if data.shape[1] % 8 == 0 and data.stride(0) % 8 == 0 and data.data_ptr() % 8 == 0:
        return data.view(torch.int64)
    pad = (-data.shape[1]) % 4
    if pad:
        data = torch.nn.functional.pad(data, (0, pad))
    return data.view(torch.int32).to(torch.int64)


def _hashes(data: torch.Tensor, part: int = 0) -> torch.Tensor:
    """One int64 per row of ``data [N, bytes]``: a random linear hash of its words.

    Odd multipliers are invertible modulo 2**64, so changing one word always changes
    its product; ``part`` draws another set of multipliers, so the hashes of the parts
    of a row (frame, action) can be added without concatenating them. Rows that share
    a hash are compared byte for byte afterwards (:func:`unique_rows`).
    """
    words = _words(data)
    key = (words.shape[1], part, str(words.device))
    if key not in _COEFFICIENTS:
        # no random stream moves
        generator = torch.Generator().manual_seed(words.shape[1] * 1009 + part)
        coefficients = torch.randint(-(2**62), 2**62, (words.shape[1],), generator=generator)
        _COEFFICIENTS[key] = (coefficients * 2 + 1).to(words.device)  # odd
    return (words * _COEFFICIENTS[key]).sum(-1)


def unique_rows(*tensors: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Indices of the distinct rows of ``tensors`` (read together) and the inverse.

    Args:
        tensors: tensors with the same first dim ``N``; ``None`` entries are skipped.

    Returns:
        ``(first, inverse)``: ``first [U]`` the first row of each distinct input, in
        the order they appear, and ``inverse [N]`` with ``rows[i] == rows[first[inverse[i]]]``
        exactly (rows that share a hash but differ are kept apart), or ``None`` when
        every row is distinct (nothing to save).

    Examples:
        >>> import torch
        >>> frames = torch.tensor([[1, 2], [3, 4], [1, 2]], dtype=torch.uint8)
        >>> first, inverse = unique_rows(frames)
        >>> first.tolist(), inverse.tolist()
        ([0, 1], [0, 1, 0])
        >>> unique_rows(frames, torch.tensor([[0.0], [0.0], [1.0]])) is None  # actions differ
        True
    """
    parts = [_row_bytes(t) for t in tensors if t is not None]
    n, device = parts[0].shape[0], parts[0].device
    row_hashes = sum(_hashes(data, part) for part, data in enumerate(parts))
    hashes, inverse = torch.unique(row_hashes, return_inverse=True)
    if hashes.numel() == n:
        return None
    rows = torch.arange(n, device=device)
    first = torch.full((hashes.numel(),), n, dtype=torch.long, device=device)
    first.scatter_reduce_(0, inverse, rows, reduce="amin")
    merged = (first[inverse] != rows).nonzero().squeeze(-1)
    kept = first[inverse[merged]]
    differs = torch.zeros(merged.numel(), dtype=torch.bool, device=device)
    for data in parts:
        differs |= (data[merged] != data[kept]).any(-1)
    if differs.any():  # a hash collision: those rows are scored on their own
        apart = merged[differs]
        inverse[apart] = torch.arange(apart.numel(), device=device) + first.numel()
        first = torch.cat([first, apart])
    if first.numel() == n:
        return None
    order = first.argsort()  # distinct inputs in the order they first appear
    rank = torch.empty_like(order)
    rank[order] = torch.arange(order.numel(), device=order.device)
    return first[order], rank[inverse]
