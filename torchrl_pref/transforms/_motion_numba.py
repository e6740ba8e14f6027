"""The Numba kernel of the motion-mask augmentation (imported only where Numba is).

The kernels live at module level, not inside a function: Numba's disk cache
(``cache=True``) indexes a function by its module and qualified name, and a kernel made
by calling a function was compiled again in every process (14 s on a 2-core CPU) while
its cache file was written and never read. ``_motion_kernels._numba_kernel`` sets the
threading layer before importing this module.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(inline="always")
def reflect101(i, n):
    if i < 0:
        return -i
    if i >= n:
        return 2 * (n - 1) - i
    return i


# Loop shapes were chosen by measurement (benchmarks/augment.py): full taps with an
# inlined reflect ran 2-3x faster here than symmetric tap pairs with an index table.
# Region r is 0 where the mask is set (moving), 1 elsewhere (static); each region is
# blurred (blur[r]), then jittered and overlaid (pointwise[r]), then rounded.
@numba.njit(parallel=True, fastmath=True, cache=True, nogil=True)
def fused(
    cur,
    ref,
    ref_idx,
    weights,
    radii,
    threshold,
    blur,
    pointwise,
    gain,
    offset,
    alpha,
    source,
    bank,
    perturb_first,
    round_to_uint8,
    out,
    mask_out,
):
    n_frames, n_channels, height, width = cur.shape
    n_sigmas = weights.shape[0]
    rmax = radii.max()
    write_mask = mask_out.shape[0] > 0
    b0, b1, p0, p1 = blur[0], blur[1], pointwise[0], pointwise[1]
    any_pointwise = p0 or p1
    for n in numba.prange(n_frames):
        mask = np.zeros((height, width), np.bool_)
        j = ref_idx[n]
        if j >= 0:
            for c in range(n_channels):
                for h in range(height):
                    for w in range(width):
                        d = np.float32(cur[n, c, h, w]) - np.float32(ref[j, c, h, w])
                        if abs(d) > threshold:
                            mask[h, w] = True
        if write_mask:
            for h in range(height):
                for w in range(width):
                    mask_out[n, h, w] = mask[h, w]
        # Rows without a pixel to change are copied: motion is sparse in real frames.
        # A frame without predecessor is copied whole (the paper's s_0), or with
        # perturb_first its empty mask makes it all static.
        blur_row = np.zeros(height, np.bool_)
        touch_row = np.zeros(height, np.bool_)
        for h in range(height if (j >= 0 or perturb_first) else 0):
            for w in range(width):
                moved = mask[h, w]
                if b0 if moved else b1:
                    blur_row[h] = True
                    touch_row[h] = True
                    break
                if p0 if moved else p1:
                    touch_row[h] = True
        plane = np.empty((height, width), np.float32)
        padded = np.empty(width + 2 * rmax, np.float32)
        acc = np.empty(width, np.float32)
        for c in range(n_channels):
            for h in range(height):
                for w in range(width):
                    plane[h, w] = cur[n, c, h, w]
            for k in range(n_sigmas):
                r = radii[k]
                first = rmax - r  # kernel k's taps in the centred table
                g0, g1 = gain[n, k, 0, c], gain[n, k, 1, c]
                o0, o1 = offset[n, k, 0, c], offset[n, k, 1, c]
                a0, a1 = alpha[n, k, 0], alpha[n, k, 1]
                s = source[n, k]
                for h in range(height):
                    if not touch_row[h]:
                        for w in range(width):
                            out[n, k, c, h, w] = cur[n, c, h, w]
                        continue
                    if blur_row[h]:
                        # Vertical pass for this row, with reflect-101 margins...
                        for w in range(width):
                            acc[w] = 0.0
                        for i in range(2 * r + 1):
                            src = reflect101(h + i - r, height)
                            wt = weights[k, first + i]
                            for w in range(width):
                                acc[w] += wt * plane[src, w]
                        for w in range(width):
                            padded[r + w] = acc[w]
                        for i in range(1, r + 1):
                            padded[r - i] = acc[i]
                            padded[r + width - 1 + i] = acc[width - 1 - i]
                        # ...then the horizontal pass, fused with the compose below.
                        for w in range(width):
                            acc[w] = 0.0
                        for i in range(2 * r + 1):
                            wt = weights[k, first + i]
                            for w in range(width):
                                acc[w] += wt * padded[w + i]
                    if not any_pointwise:  # the paper's blur: the lean compose
                        for w in range(width):
                            v = acc[w] if (b0 if mask[h, w] else b1) else plane[h, w]
                            if round_to_uint8:
                                v = min(
                                    max(v + np.float32(0.5), np.float32(0.0)),
                                    np.float32(255.0),
                                )
                            out[n, k, c, h, w] = v
                        continue
                    for w in range(width):
                        moved = mask[h, w]
                        v = acc[w] if (b0 if moved else b1) else plane[h, w]
                        if p0 if moved else p1:
                            v = v * (g0 if moved else g1) + (o0 if moved else o1)
                            a = a0 if moved else a1
                            if a > 0:
                                v = (np.float32(1.0) - a) * v + a * np.float32(bank[s, c, h, w])
                        if round_to_uint8:
                            v = min(max(v + np.float32(0.5), np.float32(0.0)), np.float32(255.0))
                        out[n, k, c, h, w] = v
