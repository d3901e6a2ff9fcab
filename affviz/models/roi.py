"""``roi_align`` in plain PyTorch, with the semantics of ``torchvision.ops.roi_align`` (torchvision must not be
imported beside our torch build).

Rules (read from torchvision's ``csrc/ops/cpu/roi_align_kernel.cpp`` and ``roi_align_common.h``), per box
``(batch_index, x1, y1, x2, y2)`` on a map (H, W), output ``ph x pw`` bins:

- ``offset = 0.5 if aligned else 0``; ``start = x1 * spatial_scale - offset`` (y likewise), ``size = end - start``;
  when not aligned the size is at least 1 (``max(size, 1)``: malformed boxes become 1x1).
- ``bin = size / ph``; samples per bin ``sampling_ratio`` if > 0, else ``ceil(size / ph)`` (per box, per axis).
- sample ``y = start_y + p * bin_y + (i + 0.5) * bin_y / grid_y`` (x likewise); the bin's value is the sum of its
  samples' bilinear values divided by ``max(grid_y * grid_x, 1)``.
- bilinear value at (y, x): 0 when ``y < -1 or y > H or x < -1 or x > W`` (or NaN); else y (x) below 0 becomes 0,
  ``low = int(y)``; when ``low >= H - 1`` both neighbours are row ``H - 1`` (and ``y = H - 1``), otherwise
  ``low, low + 1``; weights ``(1 - ly)(1 - lx)``, ``(1 - ly) lx``, ``ly (1 - lx)``, ``ly lx``.

The implementation uses that both the weights and the zero rule factor into a y part and an x part: each box gets a
row matrix ``A_y`` (ph, H) and a column matrix ``A_x`` (pw, W), the sum of its samples' 1-D weights, and the output
is ``A_y F A_x^T / count`` — one batched matrix product instead of a loop over samples. Values equal torchvision's
to float rounding (the sums run in another order).
"""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["roi_align"]


def _as_rois(boxes, dtype: torch.dtype, device: torch.device) -> Tensor:
    """(K, 5) [batch_index, x1, y1, x2, y2] from a (K, 5) tensor or a list of (L_i, 4) tensors (one per image)."""
    if isinstance(boxes, Tensor):
        if boxes.dim() != 2 or boxes.shape[1] != 5:
            raise ValueError(f"roi_align: boxes must be (K, 5) [batch_index, x1, y1, x2, y2] or a list of (L, 4) "
                             f"tensors, got a tensor of shape {tuple(boxes.shape)}")
        return boxes.to(device=device, dtype=dtype)
    rows = []
    for i, b in enumerate(boxes):
        b = torch.as_tensor(b).to(device=device, dtype=dtype)
        if b.dim() != 2 or b.shape[1] != 4:
            raise ValueError(f"roi_align: boxes[{i}] must be (L, 4) [x1, y1, x2, y2], got {tuple(b.shape)}")
        rows.append(torch.cat([torch.full((b.shape[0], 1), float(i), dtype=dtype, device=device), b], 1))
    if not rows:
        return torch.zeros(0, 5, dtype=dtype, device=device)
    return torch.cat(rows)


def _axis_weights(start: Tensor, bin_size: Tensor, grid: Tensor, pooled: int, length: int) -> Tensor:
    """Summed 1-D bilinear weights (K, pooled, length) of every box's samples along one axis."""
    K = start.shape[0]
    dtype, device = start.dtype, start.device
    g_max = max(int(grid.max()), 0) if K else 0
    out = torch.zeros(K, pooled, length, dtype=dtype, device=device)
    if g_max == 0:
        return out
    p = torch.arange(pooled, dtype=dtype, device=device).view(1, pooled, 1)
    i = torch.arange(g_max, device=device).view(1, 1, g_max)
    # As the kernel: start + p * bin + (i + 0.5) * bin / grid, in this order, in the map's dtype.
    pos = (start.view(K, 1, 1) + p * bin_size.view(K, 1, 1)
           + (i.to(dtype) + 0.5) * bin_size.view(K, 1, 1) / grid.clamp_min(1).to(dtype).view(K, 1, 1))
    used = i < grid.view(K, 1, 1)  # samples beyond this box's own grid (adaptive grids differ per box)
    valid = used & (pos >= -1.0) & (pos <= length)  # NaN fails both comparisons: zero, as in the kernel
    pos = torch.where(valid, pos.clamp_min(0.0), torch.zeros_like(pos))
    low = pos.floor()  # pos >= 0 here, so floor == the kernel's (int) cast
    edge = low >= length - 1
    low = torch.where(edge, torch.full_like(low, length - 1), low)
    pos = torch.where(edge, low, pos)
    high = torch.where(edge, low, low + 1)
    frac = pos - low
    keep = valid.to(dtype)
    out.scatter_add_(2, low.long(), (1.0 - frac) * keep)
    out.scatter_add_(2, high.long(), frac * keep)
    return out


def roi_align(input: Tensor, boxes, output_size,  # noqa: A002 - torchvision's signature
              spatial_scale: float = 1.0, sampling_ratio: int = -1, aligned: bool = False) -> Tensor:
    """``torchvision.ops.roi_align`` in pure torch: input (N, C, H, W), boxes (K, 5) or a list of (L_i, 4) ->
    (K, C, ph, pw). ``output_size`` is an int or (ph, pw); see the module docstring for the exact rules."""
    if input.dim() != 4:
        raise ValueError(f"roi_align: input must be (N, C, H, W), got {tuple(input.shape)}")
    ph, pw = (output_size, output_size) if isinstance(output_size, int) else (int(output_size[0]),
                                                                                int(output_size[1]))
    N, C, H, W = input.shape
    dtype, device = input.dtype, input.device
    rois = _as_rois(boxes, dtype, device)
    K = rois.shape[0]
    if K == 0:
        return input.new_zeros(0, C, ph, pw)
    batch = rois[:, 0].long()
    if int(batch.min()) < 0 or int(batch.max()) >= N:
        raise ValueError(f"roi_align: box batch indices must lie in [0, {N}), got {batch.tolist()}")
    offset = 0.5 if aligned else 0.0
    x1, y1 = rois[:, 1] * spatial_scale - offset, rois[:, 2] * spatial_scale - offset
    x2, y2 = rois[:, 3] * spatial_scale - offset, rois[:, 4] * spatial_scale - offset
    rw, rh = x2 - x1, y2 - y1
    if not aligned:
        rw, rh = rw.clamp_min(1.0), rh.clamp_min(1.0)  # malformed boxes are forced to 1x1
    bin_h, bin_w = rh / ph, rw / pw
    if sampling_ratio > 0:
        gh = torch.full((K,), int(sampling_ratio), dtype=torch.long, device=device)
        gw = gh
    else:
        gh = torch.ceil(rh / ph).nan_to_num(0.0).long().clamp_min(0)
        gw = torch.ceil(rw / pw).nan_to_num(0.0).long().clamp_min(0)
    count = (gh * gw).clamp_min(1).to(dtype)
    ay = _axis_weights(y1, bin_h, gh, ph, H)  # (K, ph, H)
    ax = _axis_weights(x1, bin_w, gw, pw, W)  # (K, pw, W)
    fmap = input.index_select(0, batch)  # (K, C, H, W)
    out = torch.einsum("kph,kchw,kqw->kcpq", ay, fmap, ax)
    return out / count.view(K, 1, 1, 1)
