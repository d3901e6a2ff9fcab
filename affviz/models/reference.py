"""What the three reference ports (PointRefer, IAG-Net, GREAT) share around their networks.

- Their loaders feed exactly 2048 points, ``pc_normalize``-d (minus the centroid, over the largest distance) in the
  array's own dtype; the networks only run on that many (IAG-Net and GREAT broadcast over 2048 point slots), so other
  clouds are resampled — fewer points tiled, more a seeded subset in stored order — and the scores carried back to
  every point (:func:`affviz.models.grounding.spread_scores`).
- Farthest point sampling draws its start once per set-abstraction layer; :func:`fps_generator` is the generator
  ``predict(seed=s)`` draws from, so a batch-size-1 pass equals the reference's after ``torch.manual_seed(s)``.
- Random weights for tests and benchmarks, BatchNorm statistics included (defaults would hide layout bugs).
"""
from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from affviz.core.errors import AffvizError
from affviz.models.grounding import SUBSET, checked_xyz, resample_index

ModuleT = TypeVar("ModuleT", bound=nn.Module)

__all__ = ["N_POINTS", "pc_normalize", "reference_points", "fps_generator", "fps_starts", "randomise_batchnorm",
           "build_random"]

N_POINTS = SUBSET   # the reference loaders feed exactly 2048 points


def pc_normalize(points: np.ndarray) -> np.ndarray:
    """The loaders' ``pc_normalize`` in the array's own dtype: minus the centroid, over the largest distance."""
    centroid = np.mean(points, axis=0)
    pc = points - centroid
    m = np.max(np.sqrt(np.sum(pc ** 2, axis=1)))
    if not m > 0:
        raise AffvizError("all points coincide; the cloud cannot be normalised")
    return pc / m


def reference_points(points, *, seed: int = 0, dtype=np.float64) -> tuple[Tensor, np.ndarray | None, int]:
    """Points as stored (N, 3) -> (xyz (1, 3, 2048) float32 normalised, index of the points used or None, N).

    2048 points are used as they are; other clouds are resampled (fewer: tiled; more: a seeded subset in stored
    order) because the reference networks only run on 2048. ``pc_normalize`` runs in ``dtype`` (IAG-Net: float64,
    its txt is parsed into float64; GREAT and PointRefer: the stored array's dtype)."""
    p = checked_xyz(points)
    n = p.shape[0]
    idx = resample_index(n, minimum=N_POINTS, maximum=N_POINTS, seed=seed)
    used = (p if idx is None else p[idx]).astype(dtype, copy=True)
    xyz = torch.from_numpy(np.ascontiguousarray(pc_normalize(used).T)).float()
    return xyz.unsqueeze(0), idx, n


def fps_generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(seed))


def fps_starts(seeds, sizes) -> list[Tensor]:
    """The farthest-point-sampling starts of a batch, one LongTensor (B,) per set-abstraction layer (``sizes``: the
    points each layer samples from, e.g. 2048, 512, 128): item b's are the draws ``predict(seed=seeds[b])`` makes at
    batch size 1 — ``torch.randint(0, N_l, (1,))`` layer after layer from :func:`fps_generator` — so a batch gives
    each item the starts it would get alone."""
    per_item = []
    for seed in seeds:
        g = fps_generator(seed)
        per_item.append([torch.randint(0, int(n), (1,), generator=g, dtype=torch.long) for n in sizes])
    return [torch.cat([item[layer] for item in per_item]) for layer in range(len(sizes))]


def randomise_batchnorm(module: nn.Module, generator: torch.Generator) -> None:
    """Non-trivial running statistics and affine parameters for every BatchNorm (defaults hide layout bugs)."""
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                n = m.num_features
                assert m.running_mean is not None and m.running_var is not None  # track_running_stats
                m.running_mean.copy_(torch.rand(n, generator=generator) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(n, generator=generator) * 0.5 + 0.75)
                if m.affine:
                    m.weight.copy_(torch.rand(n, generator=generator) * 0.5 + 0.75)
                    m.bias.copy_(torch.rand(n, generator=generator) * 0.2 - 0.1)


def build_random(cls: type[ModuleT], seed: int = 0, **kwargs) -> ModuleT:
    """``cls(**kwargs)`` with weights drawn from ``seed`` (the global RNG state is left as it was), eval mode."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = cls(**kwargs)
    randomise_batchnorm(net, torch.Generator().manual_seed(seed + 1))
    return net.eval()
