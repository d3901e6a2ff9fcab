"""Actionability models for articulated objects (issue 13): where and how to act, as MAAL and Where2Act answer it.

Unlike a :class:`~affviz.models.base.GroundingModel` (one score per point for a query), an actionability model
answers three questions about a primitive action (pulling, pushing, …) on an object's points, all in the object's
frame:

- ``actionability(points)``: (N,) float32 in [0, 1], how likely some action at each point succeeds (φ);
- ``proposals(points, at, k)``: the k best gripper poses at one point — directions (k, 3), ups (k, 3), unit,
  orthogonal, best first — and their success likelihoods (k,) (ρ);
- ``success(points, at, direction, up)``: the success likelihood of one pose at one point, a float in [0, 1] (σ);
  ``success_batch`` scores many (point, pose) pairs of one object at once.

``at`` is a point index into ``points`` or a point (3,) in the object's frame. Points are the object's surface
points as stored (never changed; normalised inside). Every answer is deterministic for a ``seed`` and leaves the
global random generators (numpy, torch, ``random``) as they were.

These models do not fit ``GroundingModel`` (no query, three outputs), so they have their own small registry here
(``register_actionability_model`` / ``create_actionability_model`` / ``list_actionability_models``); the heatmap
registry of :mod:`affviz.models.registry` is unchanged, so the viewer's model lists and the port contract tests
do not see them. Built-ins: ``maal`` (:mod:`affviz.models.maal`), ``where2act-critic`` and ``random-actions``
(:mod:`affviz.models.where2act`).

Shared here: the training sample (:class:`ActionSample`, the team's contract), the gripper frame, the PointNet++
segmentation backbone both networks use (:class:`PointBackbone`), the 1-D KNN scorer of MAAL §4.3
(:class:`KNNScorer`), the training loop with its progress bar (:func:`train_actionability`) and the checkpoint
files (:func:`save_actionability` / :func:`load_actionability`; read through
:func:`affviz.models.checkpoints.load_torch_file`, weights in through :func:`~affviz.models.checkpoints.load_weights`).
"""
from __future__ import annotations

import hashlib
import importlib
import math
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import Tensor, nn

from affviz.core.errors import AffvizError, FormatError
from affviz.models.pointnet2 import FeaturePropagation, SetAbstractionMsg
from affviz.models.registry import ModelError

__all__ = ["ActionabilityModel", "ActionSample", "as_sample", "motion_of", "frame", "frame_from_vector",
           "PointBackbone", "KNNScorer", "Cloud", "register_actionability_model", "create_actionability_model",
           "list_actionability_models", "train_actionability", "save_actionability", "load_actionability",
           "random_frames", "MOTION_DIM"]

MOTION_DIM = 4   # x_h: the touched point's displacement (3) and the target joint's change (1)


# ------------------------------------------------------------------------------------------------- interface
@runtime_checkable
class ActionabilityModel(Protocol):
    """What MAAL, the Where2Act critic and the random baseline answer (see the module docstring)."""

    name: str

    def actionability(self, points: np.ndarray, *, seed: int = 0) -> np.ndarray: ...

    def proposals(self, points: np.ndarray, at: int | ArrayLike, k: int = 10, *,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    def success(self, points: np.ndarray, at: int | ArrayLike, direction: ArrayLike, up: ArrayLike, *,
                seed: int = 0) -> float: ...

    def success_batch(self, points: np.ndarray, at: ArrayLike, directions: ArrayLike, ups: ArrayLike, *,
                      seed: int = 0) -> np.ndarray: ...


# ------------------------------------------------------------------------------------------------------ data
@dataclass(frozen=True)
class ActionSample:
    """One recorded interaction as a training sample (the team's contract): the object's points (N, 3) at the
    recorded joint state, the point acted at (an index into ``points``), the gripper's ``direction`` and ``up``, the
    outcome, and optionally the motion x_h (MAAL §3) of :func:`motion_of` (None: unknown, zeros)."""

    points: np.ndarray
    index: int
    direction: np.ndarray
    up: np.ndarray
    success: bool
    motion: np.ndarray | None = None


def motion_of(interaction: Any) -> np.ndarray:
    """MAAL's x_h of an ``affviz.articulated.sim.Interaction`` (or its ``to_dict()``, a recorded line): the touched
    point's displacement (3, metres, object frame) and the target joint's change (rad or m), float32 (4,)."""
    get = interaction.get if isinstance(interaction, dict) else (lambda key: getattr(interaction, key))
    before = np.asarray(get("touch_before"), dtype=np.float32)
    after = np.asarray(get("touch_after"), dtype=np.float32)
    return np.concatenate([after - before, [np.float32(get("part_motion"))]]).astype(np.float32)


def _point_index(points: np.ndarray, at: int | ArrayLike, *, who: str = "at") -> int:
    if isinstance(at, (int, np.integer)):
        i = int(at)
        if not 0 <= i < len(points):
            raise AffvizError(f"{who} index {i} is out of range for {len(points)} points")
        return i
    p = np.asarray(at, dtype=np.float64).reshape(-1)
    if p.shape != (3,):
        raise AffvizError(f"{who} must be a point index or a point (3,), got shape {np.shape(at)}")
    return int(np.argmin(((np.asarray(points, dtype=np.float64) - p) ** 2).sum(1)))


def as_sample(x: ActionSample | Sequence) -> ActionSample:
    """An :class:`ActionSample` from itself or a tuple ``(points, index or point (3,), direction, up, success[,
    motion])``; points must be (N, 3) real, direction and up (3,) and not parallel."""
    if isinstance(x, ActionSample):
        s = x
    else:
        t = tuple(x)
        if len(t) not in (5, 6):
            raise AffvizError(f"a training sample is (points, index, direction, up, success[, motion]), got "
                              f"{len(t)} items")
        pts = np.asarray(t[0], dtype=np.float32)
        s = ActionSample(pts, _point_index(pts, t[1]) if pts.ndim == 2 else 0, np.asarray(t[2], np.float32),
                         np.asarray(t[3], np.float32), bool(t[4]),
                         None if len(t) == 5 or t[5] is None else np.asarray(t[5], np.float32))
    if s.points.ndim != 2 or s.points.shape[1] < 3 or len(s.points) < 4:
        raise AffvizError(f"a sample's points must be (N, 3) with N >= 4, got {s.points.shape}")
    frame(s.direction, s.up)   # raises on a bad pose
    if s.motion is not None and np.shape(s.motion) != (MOTION_DIM,):
        raise AffvizError(f"a sample's motion must be ({MOTION_DIM},) (motion_of), got {np.shape(s.motion)}")
    return s


def frame(direction: ArrayLike, up: ArrayLike) -> np.ndarray:
    """The gripper frame (3, 3) float32 with columns [direction, up, left], orthonormal (Gram-Schmidt: direction
    normalised, up made orthogonal to it, left = up x direction as in ``affviz.articulated.sim``)."""
    d = np.asarray(direction, dtype=np.float64).reshape(-1)
    u = np.asarray(up, dtype=np.float64).reshape(-1)
    if d.shape != (3,) or u.shape != (3,) or not (np.isfinite(d).all() and np.isfinite(u).all()):
        raise AffvizError(f"direction and up must be finite (3,) vectors, got {np.shape(direction)} and "
                          f"{np.shape(up)}")
    nd = np.linalg.norm(d)
    if nd < 1e-9:
        raise AffvizError("the gripper direction is the zero vector")
    d = d / nd
    u = u - (u @ d) * d
    nu = np.linalg.norm(u)
    if nu < 1e-6:
        raise AffvizError("the gripper's up vector is parallel to its direction", fix="give an up orthogonal to it")
    u = u / nu
    return np.stack([d, u, np.cross(u, d)], axis=1).astype(np.float32)


def frame_from_vector(v: Tensor) -> Tensor:
    """(M, 9) raw frames (columns flattened row-major as ``frame(...).reshape(9)``) -> (M, 3, 3) orthonormal frames
    by Gram-Schmidt on the direction and up columns (torch, differentiable)."""
    m = v.reshape(-1, 3, 3)
    d = torch.nn.functional.normalize(m[:, :, 0], dim=-1, eps=1e-9)
    u = m[:, :, 1] - (m[:, :, 1] * d).sum(-1, keepdim=True) * d
    u = torch.nn.functional.normalize(u, dim=-1, eps=1e-9)
    return torch.stack([d, u, torch.cross(u, d, dim=-1)], dim=-1)


def random_frames(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n directions uniform on the sphere and ups uniform among the unit vectors orthogonal to each, float32."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    u = rng.normal(size=(n, 3))
    u -= (u * d).sum(1, keepdims=True) * d
    u /= np.linalg.norm(u, axis=1, keepdims=True) + 1e-12
    return d.astype(np.float32), u.astype(np.float32)


def frames_batch(directions: ArrayLike, ups: ArrayLike) -> np.ndarray:
    """(M, 3) directions and ups -> (M, 3, 3) frames (:func:`frame` row by row, vectorised)."""
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    u = np.asarray(ups, dtype=np.float64).reshape(-1, 3)
    if d.shape != u.shape or not (np.isfinite(d).all() and np.isfinite(u).all()):
        raise AffvizError(f"directions and ups must be finite (M, 3) arrays of one length, got {d.shape} and "
                          f"{u.shape}")
    nd = np.linalg.norm(d, axis=1, keepdims=True)
    if (nd < 1e-9).any():
        raise AffvizError("a gripper direction is the zero vector")
    d = d / nd
    u = u - (u * d).sum(1, keepdims=True) * d
    nu = np.linalg.norm(u, axis=1, keepdims=True)
    if (nu < 1e-6).any():
        raise AffvizError("a gripper's up vector is parallel to its direction", fix="give ups orthogonal to them")
    u = u / nu
    return np.stack([d, u, np.cross(u, d)], axis=2).astype(np.float32)


@dataclass
class Cloud:
    """An object's points normalised once (centroid at the origin, farthest point at radius 1: directions are
    unchanged by it), float32 (N, 3), with the centre and radius used."""

    xyz: np.ndarray
    centre: np.ndarray
    radius: float

    @classmethod
    def of(cls, points: ArrayLike) -> Cloud:
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] < 3 or len(p) < 4:
            raise AffvizError(f"points must be (N, 3) with N >= 4, got {p.shape}")
        p = p[:, :3]
        if not np.isfinite(p).all():
            raise AffvizError("points hold NaN or infinite coordinates")
        centre = p.mean(0)
        radius = float(np.linalg.norm(p - centre, axis=1).max()) or 1.0
        return cls(((p - centre) / radius).astype(np.float32), centre, radius)

    def normalise(self, p: np.ndarray) -> np.ndarray:
        return ((np.asarray(p, dtype=np.float64).reshape(-1, 3) - self.centre) / self.radius).astype(np.float32)

    def context(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` of the points (all of them, in order, when there are at most ``n``; else a random subset; drawn
        again when fewer) as (n, 3): what the backbone's set abstractions see."""
        N = len(self.xyz)
        if N == n:
            return self.xyz
        idx = rng.choice(N, n, replace=False) if N > n else np.concatenate([np.arange(N), rng.choice(N, n - N)])
        return self.xyz[np.sort(idx)]


def cloud_key(points: np.ndarray) -> str:
    return hashlib.blake2b(np.ascontiguousarray(points, dtype=np.float32).tobytes(), digest_size=16).hexdigest()


# -------------------------------------------------------------------------------------------------- backbone
# Lean for CPUs (the papers' widths are not given; Where2Act's backbone sees 10k points): one training step on 32
# objects costs ~1.9 s of one core here, 10.6 s with 2048 points, 512 / 128 / 32 centres and full widths.
BACKBONE_DEFAULTS: dict[str, Any] = {"feat": 128, "width": 0.5, "nsample": 1.0, "centres": [256, 64, 16],
                                     "context_points": 1024, "map_points": 1024}


def _c(x: int, width: float) -> int:
    return max(8, int(round(x * width)))


def _k(x: int, scale: float) -> int:
    return max(4, int(round(x * scale)))


class PointBackbone(nn.Module):
    """PointNet++ segmentation backbone (Where2Act's role: a feature per point), from the shared layers of
    :mod:`affviz.models.pointnet2`: three two-scale set abstractions (``centres`` centres; radii 0.1/0.2, 0.2/0.4,
    0.4/0.8 of the unit sphere; 16/32 neighbours x ``nsample``; widths x ``width``), fp3 and fp2 on the centres, and
    fp1 evaluated at any query points (all N points for a map, the interaction points when training) -> ``feat``
    channels. The set abstractions see ``context_points`` (1024) of the object (a seeded subset), so a 10k-point map
    costs one 1024-point encoding plus one interpolation."""

    def __init__(self, *, feat: int, width: float, nsample: float, centres: Sequence[int], context_points: int):
        super().__init__()
        c, k = (lambda x: _c(x, width)), (lambda x: _k(x, nsample))
        n1, n2, n3 = (int(v) for v in centres)
        self.context_points = int(context_points)
        self.sa1 = SetAbstractionMsg(n1, (0.1, 0.2), (k(16), k(32)), 0, [[c(32), c(32), c(64)], [c(32), c(48), c(64)]])
        c1 = self.sa1.out_channels
        self.sa2 = SetAbstractionMsg(n2, (0.2, 0.4), (k(16), k(32)), c1,
                                     [[c(64), c(64), c(128)], [c(64), c(96), c(128)]])
        c2 = self.sa2.out_channels
        self.sa3 = SetAbstractionMsg(n3, (0.4, 0.8), (k(16), k(32)), c2,
                                     [[c(128), c(128), c(256)], [c(128), c(196), c(256)]])
        c3 = self.sa3.out_channels
        self.fp3 = FeaturePropagation(c2 + c3, [c(256), c(256)])
        self.fp2 = FeaturePropagation(c1 + c(256), [c(256), c(128)])
        self.fp1 = FeaturePropagation(3 + c(128), [feat, feat])
        self.feat = int(feat)

    def encode(self, xyz: Tensor, *, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """xyz (B, n, 3) normalised -> (l1 centres (B, 3, n1), their features (B, C, n1)) for :meth:`at`.
        Farthest point sampling starts at point 0 in eval mode (deterministic) and at random (``generator``) when
        training."""
        x = xyz.transpose(1, 2).contiguous()
        start = None if self.training else 0
        l1x, l1p = self.sa1(x, None, start=start, generator=generator)
        l2x, l2p = self.sa2(l1x, l1p, start=start, generator=generator)
        l3x, l3p = self.sa3(l2x, l2p, start=start, generator=generator)
        up = self.fp3(l2x, l3x, l2p, l3p)
        return l1x, self.fp2(l1x, l2x, l1p, up)

    def at(self, encoded: tuple[Tensor, Tensor], query: Tensor) -> Tensor:
        """Features (B, M, feat) at query points (B, M, 3) of each encoded cloud."""
        l1x, l1p = encoded
        q = query.transpose(1, 2).contiguous()
        return self.fp1(q, l1x, q, l1p).transpose(1, 2)


def backbone_config(config: dict) -> dict:
    return {k: config[k] for k in BACKBONE_DEFAULTS if k != "map_points"}


def map_rows(n: int, m: int, seed: int) -> np.ndarray | None:
    """The points a map is computed at: None (all ``n``) when ``m`` is 0 or at least ``n``, else a seeded random
    ``m`` of them (the rest are interpolated, :func:`spread`)."""
    if not m or m >= n:
        return None
    return np.sort(np.random.default_rng([seed, 13]).choice(n, int(m), replace=False))


def spread(cloud: Cloud, rows: np.ndarray | None, values: np.ndarray) -> np.ndarray:
    """Scores at ``cloud.xyz[rows]`` -> scores at every point, by inverse-distance 3-NN interpolation (a convex
    combination, so [0, 1] is kept; a map point keeps its own value)."""
    if rows is None:
        return values
    from scipy.spatial import cKDTree

    # Weights 1 / (d^2 + 1e-8) as PointNet++'s feature propagation; a k-d tree, as a 10k x 1k distance matrix
    # costs more than the whole network.
    d, nn_idx = cKDTree(cloud.xyz[rows]).query(cloud.xyz, k=3)
    w = 1.0 / (d * d + 1e-8)
    out = ((np.asarray(values, np.float64)[nn_idx] * w).sum(1) / w.sum(1)).astype(np.float32)
    out[rows] = values
    return np.clip(out, 0.0, 1.0)


# ------------------------------------------------------------------------------------------------------- KNN
class KNNScorer:
    """MAAL §4.3's KNN on reconstruction errors: fitted on validation errors (positive and negative samples) with
    their success labels, it maps an error to the fraction of successes among its ``k`` nearest validation errors.

    The paper's k is 500; with fewer samples ``k = min(500, max(1, n // 10))`` (k = n would give every error the
    same score). One-dimensional, so the k nearest are a window of the sorted errors, found by binary search:
    ties in distance go to the smaller error (deterministic).

    ``balanced``: a class-balanced vote instead — each neighbour weighted by the inverse of its class's count in the
    fitted set, score = (s / P) / (s / P + f / N) for s successes and f failures among the k neighbours and P, N
    successes and failures in all. It is 0.5 exactly where successes are as frequent among the neighbours as in
    the whole set, above where they are over-represented: what a 0.5 threshold (Where2Act's F-score) assumes of
    a likelihood, whatever the success rate. The plain vote estimates P(success | error), which with 10-30 %
    successes stays below 0.5 almost everywhere (F-score 0). The paper does not say how its votes are thresholded.
    With one class only, the plain vote."""

    def __init__(self, errors: ArrayLike, labels: ArrayLike, k: int | None = None, *, balanced: bool = False):
        e = np.asarray(errors, dtype=np.float64).reshape(-1)
        y = np.asarray(labels).reshape(-1).astype(bool)
        if len(e) == 0 or len(e) != len(y) or not np.isfinite(e).all():
            raise AffvizError(f"the KNN scorer needs finite validation errors with one label each, got {len(e)} "
                              f"errors and {len(y)} labels")
        order = np.argsort(e, kind="stable")
        self.errors = e[order]
        self.labels = y[order]
        self.k = int(k) if k is not None else min(500, max(1, len(e) // 10))
        self.k = max(1, min(self.k, len(e)))
        self._pos = np.concatenate([[0], np.cumsum(self.labels)])
        n, kk = len(self.errors), self.k
        self._pair = self.errors[: n - kk] + self.errors[kk:]   # e[s] + e[s + k]: move right while < 2x
        n_pos = int(self.labels.sum())
        self.balanced = bool(balanced) and 0 < n_pos < n
        self._n_pos, self._n_neg = n_pos, n - n_pos

    def __call__(self, errors: ArrayLike) -> np.ndarray:
        x = np.asarray(errors, dtype=np.float64).reshape(-1)
        start = np.searchsorted(self._pair, 2 * x, side="left")
        s = (self._pos[start + self.k] - self._pos[start]).astype(np.float64)
        if not self.balanced:
            return (s / self.k).astype(np.float32)
        ws, wf = s / self._n_pos, (self.k - s) / self._n_neg   # never both 0: the window holds k >= 1 samples
        return (ws / (ws + wf)).astype(np.float32)

    def state(self) -> dict:
        return {"errors": torch.from_numpy(self.errors.copy()), "labels": torch.from_numpy(self.labels.copy()),
                "k": self.k, "balanced": self.balanced}

    @classmethod
    def from_state(cls, state: dict) -> KNNScorer:
        # checkpoints written before the balanced vote hold no "balanced": they meant the plain one
        return cls(state["errors"].numpy(), state["labels"].numpy(), int(state["k"]),
                   balanced=bool(state.get("balanced", False)))


# ------------------------------------------------------------------------------------- a model over one cloud
class OnePointCloudModel:
    """What MAAL and the critic share: the object's cloud encoded once by ``self.net.backbone`` (cached for the
    last few objects: a clicked point's proposals reuse its map's encoding), features at query points, and the
    rows of an (at, poses) query. Subclasses set ``net`` and ``config`` and define ``success_batch``."""

    net: nn.Module
    _CACHED = 4

    def __init__(self) -> None:
        from collections import OrderedDict

        self._cache: OrderedDict[tuple[str, int], tuple[Cloud, tuple[Tensor, Tensor]]] = OrderedDict()

    def _encoded(self, points: np.ndarray, seed: int) -> tuple[Cloud, tuple[Tensor, Tensor]]:
        key = (cloud_key(np.asarray(points)[:, :3]), int(seed))
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        cloud = Cloud.of(points)
        backbone: Any = self.net.backbone
        ctx = cloud.context(backbone.context_points, np.random.default_rng([seed, 3]))
        with torch.no_grad():
            enc = backbone.encode(torch.from_numpy(np.ascontiguousarray(ctx))[None])
        self._cache[key] = (cloud, enc)
        while len(self._cache) > self._CACHED:
            self._cache.popitem(last=False)
        return cloud, enc

    def _features(self, enc: tuple[Tensor, Tensor], p: np.ndarray) -> Tensor:
        backbone: Any = self.net.backbone
        return backbone.at(enc, torch.from_numpy(np.ascontiguousarray(p))[None])[0]

    @staticmethod
    def _query_rows(cloud: Cloud, at: ArrayLike, poses: int) -> np.ndarray:
        """The normalised points of a query: ``at`` as point indices or as points (object frame), one for every
        pose or one for all of them."""
        idx = np.atleast_1d(np.asarray(at))
        if idx.ndim == 1 and np.issubdtype(idx.dtype, np.integer):
            p = cloud.xyz[idx.astype(np.int64) if idx.size else np.zeros(0, np.int64)]
        else:
            p = cloud.normalise(np.asarray(at, dtype=np.float64))
        if len(p) == 1 and poses > 1:
            p = np.repeat(p, poses, 0)
        if len(p) != poses:
            raise AffvizError(f"{len(p)} points and {poses} poses: give one point or one per pose")
        return p

    def success_batch(self, points: np.ndarray, at: ArrayLike, directions: ArrayLike, ups: ArrayLike, *,
                      seed: int = 0) -> np.ndarray:
        raise NotImplementedError

    def success(self, points: np.ndarray, at: int | ArrayLike, direction: ArrayLike, up: ArrayLike, *,
                seed: int = 0) -> float:
        i = _point_index(np.asarray(points)[:, :3], at)
        frame(direction, up)
        return float(self.success_batch(points, [i], np.reshape(direction, (1, 3)), np.reshape(up, (1, 3)),
                                        seed=seed)[0])


# -------------------------------------------------------------------------------------------------- registry
_FACTORIES: dict[str, Callable[..., ActionabilityModel]] = {}
_BUILTIN_MODULES = ("affviz.models.maal", "affviz.models.where2act")
# Training recipes: module:function(samples, validation, *, epochs, seed, progress, config, batch) -> result dict
TRAINERS = {"maal": "affviz.models.maal:train_maal", "where2act-critic": "affviz.models.where2act:train_critic"}


def register_actionability_model(name: str):
    """Decorator: register ``factory(checkpoint=None, **options) -> ActionabilityModel`` under ``name``."""
    def deco(factory):
        _FACTORIES[name] = factory
        return factory
    return deco


def _load_builtins() -> None:
    for module in _BUILTIN_MODULES:
        importlib.import_module(module)


def list_actionability_models() -> list[str]:
    _load_builtins()
    return sorted(_FACTORIES)


def create_actionability_model(name: str, **kwargs) -> ActionabilityModel:
    """A registered actionability model: ``create_actionability_model("maal", checkpoint=PATH)``."""
    _load_builtins()
    if name not in _FACTORIES:
        raise ModelError(f"unknown actionability model {name!r}",
                         fix=f"choose one of {', '.join(sorted(_FACTORIES))}")
    return _FACTORIES[name](**kwargs)


# -------------------------------------------------------------------------------------------------- training
@dataclass
class Prepared:
    """A sample ready for the network: its cloud (shared by the samples of one point set), the point normalised,
    the frame (9,), the motion (4,), the label."""

    cloud: int
    point: np.ndarray
    action: np.ndarray
    motion: np.ndarray
    success: bool


def prepare(samples: Iterable[ActionSample | Sequence]) -> tuple[list[Cloud], list[Prepared]]:
    """Normalise each distinct point set once (samples that share points share a cloud)."""
    clouds: list[Cloud] = []
    keys: dict[str, int] = {}
    out: list[Prepared] = []
    for raw in samples:
        s = as_sample(raw)
        key = cloud_key(s.points[:, :3])
        if key not in keys:
            keys[key] = len(clouds)
            clouds.append(Cloud.of(s.points))
        c = keys[key]
        motion = np.zeros(MOTION_DIM, np.float32) if s.motion is None else np.asarray(s.motion, np.float32)
        out.append(Prepared(c, clouds[c].xyz[s.index].copy(), frame(s.direction, s.up).reshape(9), motion,
                            bool(s.success)))
    return clouds, out


@dataclass
class Batch:
    """Training batch: context clouds (U, n, 3), per sample its cloud in the batch (B,), point (B, 3), frame (B, 9),
    motion (B, 4), label (B,)."""

    xyz: Tensor
    owner: Tensor
    point: Tensor
    action: Tensor
    motion: Tensor
    success: Tensor


def make_batch(clouds: list[Cloud], items: Sequence[Prepared], context: int, rng: np.random.Generator) -> Batch:
    used = sorted({it.cloud for it in items})
    where = {c: i for i, c in enumerate(used)}
    xyz = np.stack([clouds[c].context(context, rng) for c in used])
    return Batch(torch.from_numpy(xyz), torch.tensor([where[it.cloud] for it in items], dtype=torch.long),
                 torch.from_numpy(np.stack([it.point for it in items])),
                 torch.from_numpy(np.stack([it.action for it in items])),
                 torch.from_numpy(np.stack([it.motion for it in items])),
                 torch.tensor([it.success for it in items], dtype=torch.float32))


def point_features(backbone: PointBackbone, batch: Batch, generator: torch.Generator | None) -> Tensor:
    """The backbone's feature (B, feat) at each sample's point, one encoding per cloud of the batch."""
    l1x, l1p = backbone.encode(batch.xyz, generator=generator)
    enc = (l1x.index_select(0, batch.owner), l1p.index_select(0, batch.owner))
    return backbone.at(enc, batch.point.unsqueeze(1))[:, 0]


def split_validation(samples: list, fraction: float, seed: int) -> tuple[list, list]:
    """A seeded random split of the samples into (train, validation)."""
    rng = np.random.default_rng([seed, 7])
    order = rng.permutation(len(samples))
    n_val = int(round(fraction * len(samples)))
    val = set(order[:n_val].tolist())
    return [s for i, s in enumerate(samples) if i not in val], [s for i, s in enumerate(samples) if i in val]


def fit_network(net: nn.Module, loss_fn: Callable[[Batch, torch.Generator], Tensor], clouds: list[Cloud],
                items: list[Prepared], *, epochs: int, batch: int, lr: float, weight_decay: float, seed: int,
                context: int, progress: bool, desc: str) -> dict:
    """Adam over ``items`` for ``epochs`` (seeded shuffles, context subsets and FPS starts; a tqdm bar on stderr).
    Call inside :func:`seeded` so that the global torch generator is left alone. Returns losses per step and the
    mean per epoch."""
    rng = np.random.default_rng([seed, 1])
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=lr, weight_decay=weight_decay)
    steps_per_epoch = math.ceil(len(items) / batch)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=epochs * steps_per_epoch, desc=desc, unit="step", file=sys.stderr, dynamic_ncols=True)
    losses: list[float] = []
    epoch_losses: list[float] = []
    t0 = time.perf_counter()
    net.train()
    try:
        for epoch in range(epochs):
            order = rng.permutation(len(items))
            seen = []
            for b0 in range(0, len(order), batch):
                group = [items[i] for i in order[b0:b0 + batch]]
                if len(group) < 2:   # BatchNorm needs two rows
                    continue
                loss = loss_fn(make_batch(clouds, group, context, rng), gen)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                value = float(loss.detach())
                losses.append(value)
                seen.append(value)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{value:.4f}", epoch=epoch + 1)
            epoch_losses.append(float(np.mean(seen)) if seen else float("nan"))
    finally:
        if bar is not None:
            bar.close()
    net.eval()
    return {"losses": losses, "epoch_losses": epoch_losses, "seconds": time.perf_counter() - t0}


class seeded:
    """``with seeded(seed):`` torch's global CPU generator seeded inside, restored after (initialisation, dropout)."""

    def __init__(self, seed: int):
        self.seed = int(seed)
        self._fork = torch.random.fork_rng(devices=[])

    def __enter__(self):
        self._fork.__enter__()
        torch.manual_seed(self.seed)
        return self

    def __exit__(self, *exc):
        return self._fork.__exit__(*exc)


def train_actionability(model_name: str, samples: Sequence[ActionSample | Sequence], *, epochs: int, seed: int = 0,
                        progress: bool = True, validation: Sequence[ActionSample | Sequence] | None = None,
                        config: dict | None = None, batch: int | None = None,
                        out: str | Path | None = None) -> dict:
    """Train ``maal`` (on the positive samples only, KNN fitted on the validation errors) or ``where2act-critic``
    (on all samples, BCE). ``validation``: samples to fit MAAL's KNN on (default: a seeded 20 % of ``samples``, held
    out of training for both models). ``config`` overrides the network's defaults (``MAAL_DEFAULTS``,
    ``CRITIC_DEFAULTS``). ``out``: also write the checkpoint there. Deterministic for a seed on one machine; the
    global generators are left as they were.

    Returns ``{"model": ActionabilityModel, "losses": per step, "epoch_losses", "seconds", "train": n,
    "validation": n, "checkpoint": path or None}``."""
    if model_name not in TRAINERS:
        raise ModelError(f"no actionability training for {model_name!r}", fix=f"choose one of {', '.join(TRAINERS)}")
    module, _, attr = TRAINERS[model_name].partition(":")
    trainer = getattr(importlib.import_module(module), attr)
    samples = list(samples)
    if validation is None:
        samples, validation = split_validation(samples, 0.2, seed)
    result = trainer(samples, list(validation), epochs=int(epochs), seed=int(seed), progress=progress,
                     config=config or {}, batch=batch)
    result["checkpoint"] = None
    if out is not None:
        result["checkpoint"] = save_actionability(result["model"], out)
    return result


# ----------------------------------------------------------------------------------------------- checkpoints
def save_actionability(model: Any, path: str | Path) -> Path:
    """``{'model': state_dict, 'config', 'kind', 'extra'}`` written atomically (``extra``: MAAL's KNN)."""
    from affviz.store.atomic import replace_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().clone() for k, v in model.net.state_dict().items()}
    payload = {"model": state, "config": dict(model.config), "kind": model.kind, "extra": model.extra_state()}
    replace_file(path, lambda f: torch.save(payload, f))
    return path


def load_actionability(path: str | Path, kind: str) -> dict:
    """The checkpoint dict of a ``kind`` model, tensors and plain data only (``weights_only``); AffvizError naming
    the file when it is not one."""
    from affviz.models.checkpoints import load_torch_file

    path = Path(path)
    try:
        ckpt = load_torch_file(path, allow_pickles=False)
    except FormatError as exc:
        raise ModelError(f"cannot read the {kind} checkpoint: {exc.problem}", file=path) from exc
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("model"), dict) or "config" not in ckpt:
        raise ModelError(f"not an affviz {kind} checkpoint (no 'model' / 'config')", file=path)
    if ckpt.get("kind") != kind:
        raise ModelError(f"a {ckpt.get('kind')!r} checkpoint, not {kind!r}", file=path,
                         fix=f"give it to --model {ckpt.get('kind')}")
    return ckpt


def load_net(net: nn.Module, ckpt: dict, path: str | Path, kind: str) -> nn.Module:
    from affviz.models.checkpoints import load_weights

    return load_weights(net, ckpt["model"], file=path, model=kind,
                        fix=f"retrain it: train_actionability({kind!r}, ...)")


def build_net(net_class: Callable[[dict], nn.Module], defaults: dict, checkpoint: str | Path | None, kind: str,
              config: dict) -> tuple[Any, dict, dict]:
    """(network, config, checkpoint dict) for a model factory: built from ``defaults`` + ``config`` and seeded 0,
    untrained without a ``checkpoint`` (for tests; the dict is then empty), else from the file's config with its
    weights loaded."""
    if checkpoint is None:
        cfg = {**defaults, **config}
        with seeded(0):
            return net_class(cfg), cfg, {}
    ckpt = load_actionability(checkpoint, kind)
    cfg = {**defaults, **ckpt["config"]}
    with seeded(0):
        net = net_class(cfg)
    load_net(net, ckpt, checkpoint, kind)
    return net, cfg, ckpt
