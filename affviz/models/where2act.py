"""The baselines of MAAL's comparison (issue 13): a Where2Act-style critic (``where2act-critic``) and random actions
(``random-actions``), both :class:`~affviz.models.actionability.ActionabilityModel` s.

**Critic** (Where2Act, Mo et al. ICCV 2021, its critic module): per-point features from a PointNet++ segmentation
backbone (:class:`~affviz.models.actionability.PointBackbone`, 128 channels), and a critic MLP on [point feature,
direction, up] -> a success logit (Linear(128 + 6, 128), LeakyReLU, Linear(128, 1), as Where2Act's ``Critic``);
trained with binary cross-entropy on every interaction, successes and failures (Where2Act balances them in its
batches; here the positives are weighted by failures / successes). Where2Act distils two more networks from the
critic (an actionability module and an action-proposal module); this baseline asks the critic directly instead:

- ``success``: the sigmoid of the critic's logit;
- ``proposals``: ``candidates`` (128) uniform gripper frames at the point, ranked by the critic;
- ``actionability``: at every point, the mean of the ``topk`` (5) best critic scores over ``directions`` (64)
  uniform frames (one seeded set for all points) — Where2Act's actionability target (top 5 of 100 proposals),
  without the proposal network. The critic's first layer is split into a per-point and a per-frame part, so a
  map costs points x 64 additions of 128 channels, not points x 64 MLP rows; as MAAL's, it is computed at
  ``map_points`` (1024) seeded points and spread to the rest by inverse-distance 3-NN (0: every point).

The critic's loss is balanced BCE (``pos_weight`` = failures / successes), so its sigmoid is 0.5 where a pose's
evidence for success equals that against, whatever the success rate: what Where2Act's 0.5 threshold assumes.

**Random actions** (random proposals, the floor the trained models are compared with): uniform directions and ups
(seeded by the seed and the point), a constant map (points drawn uniformly), and a success likelihood that is a
seeded coin, uniform in [0, 1) per (point, pose) (:func:`coin`, a hash: deterministic). A constant 0.5 would be
the all-positive classifier at the 0.5 threshold (F-score 2p / (1 + p)), not a random one; ``affviz eval`` prints
that all-positive F-score beside the table as a second reference.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import ArrayLike
from torch import Tensor, nn

from affviz.core.errors import AffvizError
from affviz.models.actionability import (
    BACKBONE_DEFAULTS,
    OnePointCloudModel,
    Cloud,
    PointBackbone,
    _point_index,
    backbone_config,
    build_net,
    fit_network,
    frame,
    frames_batch,
    map_rows,
    point_features,
    prepare,
    random_frames,
    register_actionability_model,
    seeded,
    spread,
)

__all__ = ["CRITIC_DEFAULTS", "CriticNet", "Where2ActCritic", "RandomActions", "train_critic", "create",
           "create_random", "coin"]

NAME = "where2act-critic"
RANDOM_NAME = "random-actions"
CRITIC_DEFAULTS: dict[str, Any] = {**BACKBONE_DEFAULTS, "hidden": 128, "directions": 64, "topk": 5,
                                   "candidates": 128, "lr": 1e-3, "weight_decay": 1e-5, "batch": 32}
_ROWS = 4096
_GRID_ELEMENTS = 1 << 18   # (points x frames x hidden) per block of the critic's grid


class CriticNet(nn.Module):
    """Backbone + critic MLP on [f_p, direction, up]."""

    def __init__(self, cfg: dict):
        super().__init__()
        self.backbone = PointBackbone(**backbone_config(cfg))
        self.mlp1 = nn.Linear(int(cfg["feat"]) + 6, int(cfg["hidden"]))
        self.mlp2 = nn.Linear(int(cfg["hidden"]), 1)

    def logits(self, f: Tensor, du: Tensor) -> Tensor:
        """f (M, F), du (M, 6) [direction, up] -> (M,) logits."""
        return self.mlp2(F.leaky_relu(self.mlp1(torch.cat([f, du], -1)))).squeeze(-1)

    def logits_grid(self, f: Tensor, du: Tensor) -> Tensor:
        """Every point with every frame: f (N, F), du (D, 6) -> (N, D), by splitting the first layer."""
        w, b = self.mlp1.weight, self.mlp1.bias
        Fd = f.shape[1]
        hp = F.linear(f, w[:, :Fd], b)                 # (N, H)
        hd = F.linear(du, w[:, Fd:])                   # (D, H)
        out = hp.new_empty(len(f), len(du))
        step = max(1, _GRID_ELEMENTS // (len(du) * hp.shape[1]))
        for r0 in range(0, len(f), step):              # blocks that stay in cache
            h = hp[r0:r0 + step].unsqueeze(1) + hd.unsqueeze(0)
            F.leaky_relu_(h)
            torch.matmul(h, self.mlp2.weight[0], out=out[r0:r0 + step])
        return out.add_(self.mlp2.bias[0])


class Where2ActCritic(OnePointCloudModel):
    """A trained critic answering the actionability interface (module docstring)."""

    kind = NAME
    net: CriticNet

    def __init__(self, net: CriticNet, config: dict, name: str = NAME):
        super().__init__()
        self.net = net.eval()
        self.config = dict(config)
        self.name = name

    def extra_state(self) -> dict:
        return {}

    def success_batch(self, points: np.ndarray, at: ArrayLike, directions: ArrayLike, ups: ArrayLike, *,
                      seed: int = 0) -> np.ndarray:
        cloud, enc = self._encoded(points, seed)
        fr = frames_batch(directions, ups)
        du = np.concatenate([fr[:, :, 0], fr[:, :, 1]], 1)
        p = self._query_rows(cloud, at, len(du))
        with torch.no_grad():
            return torch.sigmoid(self.net.logits(self._features(enc, p), torch.from_numpy(du))).numpy()

    def actionability(self, points: np.ndarray, *, seed: int = 0) -> np.ndarray:
        cloud, enc = self._encoded(points, seed)
        rows = map_rows(len(cloud.xyz), int(self.config["map_points"]), seed)
        xyz = cloud.xyz if rows is None else cloud.xyz[rows]
        d, u = random_frames(int(self.config["directions"]), np.random.default_rng([seed, 11]))
        du = torch.from_numpy(np.concatenate([d, u], 1))
        k = min(int(self.config["topk"]), len(d))
        out = []
        with torch.no_grad():
            for r0 in range(0, len(xyz), _ROWS):
                f = self._features(enc, xyz[r0:r0 + _ROWS])
                s = torch.sigmoid(self.net.logits_grid(f, du))
                out.append(s.topk(k, dim=1).values.mean(1).numpy())
        return spread(cloud, rows, np.concatenate(out).astype(np.float32))

    def proposals(self, points: np.ndarray, at: int | ArrayLike, k: int = 10, *,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = _point_index(np.asarray(points)[:, :3], at)
        k = int(k)
        if k < 1:
            raise AffvizError(f"k must be at least 1, got {k}")
        n = max(int(self.config["candidates"]), k)
        d, u = random_frames(n, np.random.default_rng([seed, 5, i]))
        s = self.success_batch(points, [i], d, u, seed=seed)
        order = np.argsort(-s, kind="stable")[:k]
        return d[order], u[order], s[order].astype(np.float32)


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on uint64 (a bijection that scrambles every bit)."""
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def coin(rows: np.ndarray, seed: int) -> np.ndarray:
    """A uniform [0, 1) number per row of float32 values (M, C), a deterministic hash of the row's bits and the
    seed: the same (point, pose) always gets the same coin, without a random generator's state."""
    bits = np.ascontiguousarray(rows, dtype=np.float32).view(np.uint32).astype(np.uint64)
    with np.errstate(over="ignore"):
        h = np.full(len(bits), np.uint64(seed & 0xFFFFFFFFFFFFFFFF) ^ np.uint64(0x9E3779B97F4A7C15))
        for c in range(bits.shape[1]):
            h = _mix64(h ^ (bits[:, c] + np.uint64(0x9E3779B97F4A7C15) * np.uint64(c + 1)))
    return ((h >> np.uint64(11)).astype(np.float64) / float(1 << 53)).astype(np.float32)


class RandomActions:
    """Random proposals: uniform gripper frames at points drawn uniformly (a constant map), and a success
    likelihood that is a coin, uniform in [0, 1) per (point, pose) and seed (:func:`coin` of the point and the
    orthonormal frame). Not a constant 0.5: at Where2Act's 0.5 threshold that predicts success everywhere, the
    all-positive classifier (F-score 2p / (1 + p) for a success rate p), not a random one; the coin's F-score is
    2p·0.5 / (p + 0.5) in expectation."""

    kind = RANDOM_NAME

    def __init__(self, name: str = RANDOM_NAME):
        self.name = name

    def actionability(self, points: np.ndarray, *, seed: int = 0) -> np.ndarray:
        return np.full(len(Cloud.of(points).xyz), 0.5, np.float32)

    def proposals(self, points: np.ndarray, at: int | ArrayLike, k: int = 10, *,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = _point_index(np.asarray(points)[:, :3], at)
        if int(k) < 1:
            raise AffvizError(f"k must be at least 1, got {k}")
        d, u = random_frames(int(k), np.random.default_rng([seed, 5, i]))
        return d, u, self.success_batch(points, [i], d, u, seed=seed)

    def success(self, points: np.ndarray, at: int | ArrayLike, direction: ArrayLike, up: ArrayLike, *,
                seed: int = 0) -> float:
        i = _point_index(np.asarray(points)[:, :3], at)
        frame(direction, up)
        return float(self.success_batch(points, [i], np.reshape(direction, (1, 3)), np.reshape(up, (1, 3)),
                                        seed=seed)[0])

    def success_batch(self, points: np.ndarray, at: ArrayLike, directions: ArrayLike, ups: ArrayLike, *,
                      seed: int = 0) -> np.ndarray:
        fr = frames_batch(directions, ups)
        pts = np.asarray(points)[:, :3]
        idx = np.atleast_1d(np.asarray(at))
        if idx.ndim == 1 and np.issubdtype(idx.dtype, np.integer):
            p = pts[idx.astype(np.int64)]
        else:
            p = np.asarray(at, dtype=np.float64).reshape(-1, 3)
        if len(p) == 1 and len(fr) > 1:
            p = np.repeat(p, len(fr), 0)
        if len(p) != len(fr):
            raise AffvizError(f"{len(p)} points and {len(fr)} poses: give one point or one per pose")
        # the frame, not the raw vectors: an unnormalised up names the same pose and gets the same coin
        return coin(np.concatenate([p.astype(np.float32), fr[:, :, 0], fr[:, :, 1]], 1), seed)


def train_critic(samples: list, validation: list, *, epochs: int, seed: int, progress: bool, config: dict,
                 batch: int | None) -> dict:
    """The critic on every sample (BCE, positives weighted by failures / successes; Adam as MAAL's).
    ``validation`` is not used for fitting (its mean BCE is reported as ``validation_loss``)."""
    cfg = {**CRITIC_DEFAULTS, **config}
    clouds, items = prepare(samples)
    n_pos = sum(it.success for it in items)
    if n_pos == 0 or n_pos == len(items):
        raise AffvizError(f"the critic needs successes and failures; {n_pos} of {len(items)} samples succeeded",
                          fix="record more interactions (affviz simulate) before training")
    pos_weight = torch.tensor((len(items) - n_pos) / n_pos)
    bs = int(batch or cfg["batch"])
    with seeded(seed):
        net = CriticNet(cfg)

        def loss_fn(b, gen):
            f = point_features(net.backbone, b, gen)
            du = torch.cat([b.action.view(-1, 3, 3)[:, :, 0], b.action.view(-1, 3, 3)[:, :, 1]], 1)
            return F.binary_cross_entropy_with_logits(net.logits(f, du), b.success, pos_weight=pos_weight)

        hist = fit_network(net, loss_fn, clouds, items, epochs=epochs, batch=bs, lr=float(cfg["lr"]),
                           weight_decay=float(cfg["weight_decay"]), seed=seed,
                           context=int(cfg["context_points"]), progress=progress, desc="train where2act-critic")
    model = Where2ActCritic(net, cfg)
    val_loss = None
    if validation:
        from affviz.models.actionability import as_sample

        vs = [as_sample(s) for s in validation]
        prob = np.array([model.success(s.points, s.index, s.direction, s.up) for s in vs], np.float64)
        y = np.array([s.success for s in vs], np.float64)
        prob = np.clip(prob, 1e-7, 1 - 1e-7)
        val_loss = float(-(y * np.log(prob) + (1 - y) * np.log(1 - prob)).mean())
    return {"model": model, **hist, "train": len(items), "validation": len(validation),
            "validation_loss": val_loss}


@register_actionability_model(NAME)
def create(checkpoint: str | Path | None = None, **config) -> Where2ActCritic:
    """Where2Act-style critic: PointNet++ point features + critic MLP on [feature, direction, up]; trained weights
    from ``checkpoint`` (else untrained, for tests)."""
    net, cfg, _ = build_net(CriticNet, CRITIC_DEFAULTS, checkpoint, NAME, config)
    return Where2ActCritic(net, cfg)


@register_actionability_model(RANDOM_NAME)
def create_random(checkpoint: str | Path | None = None, **_options) -> RandomActions:
    """Random actions: uniform gripper frames, a seeded coin as success likelihood (the comparison's floor)."""
    if checkpoint is not None:
        raise AffvizError("random-actions has no weights", file=checkpoint)
    return RandomActions()
