"""MAAL ("MAAL: Multimodality-Aware Autoencoder-based Affordance Learning for 3D Articulated Objects", §4)
re-implemented from the paper, CPU, registered as the actionability model ``maal``
(:mod:`affviz.models.actionability`).

What the paper gives (§4) and how it is built here:

- **Inputs** (§3): the object's points x_o, the interaction point x_p, the action x_a as the gripper frame in
  R^{3x3} (columns direction, up, left = up x direction; flattened to 9 numbers), the motion x_h — here the touched
  point's displacement and the target joint's change (:func:`~affviz.models.actionability.motion_of`, 4 numbers)
  taken from the recorded ``Interaction`` when training, zeros when a sample has none, and zero-padded at test time
  as §4.3 says.
- **MME encoder** (§4.1): f_o from a PointNet++ (:class:`~affviz.models.actionability.PointBackbone`: the feature
  of a segmentation backbone at x_p, as Where2Act and AdaAfford, whom §4.1 follows; the paper writes f_o ∈ R^C);
  four embedding layers of two fully connected layers each for x_a, x_h, f_o and x_p; the action branch E_a (action
  learner: three FC layers -> θ_a), the object branch E_o (object learner on [emb f_o, emb x_p]: a batch norm and
  three FC layers -> θ_o), the interaction branch E_i (a bilinear network on θ_a and θ_o, and a residual block that
  merges the embeddings of all four inputs into it: intermediate fusion, Eq. 3); an adapter of two FC layers per
  branch and one shared encoding module giving the queries q_a, q_o, q_i of dimension C.
- **Action memory** (§4.2) following MemAE (Gong et al. 2019): N = 200 items of C = 128; attention addressing
  w = softmax(q M^T) (dot product, as MemAE's released code), hard shrinkage
  ŵ = relu(w - λ) w / (|w - λ| + ε) with λ = 1 / N, ŵ renormalised to sum 1, m = ŵ M. The items start uniform in
  ±sqrt(3) (unit variance), not MemAE's ±1/sqrt(C): with those, q M^T is near 0, the addressing near uniform, the
  shrinkage zeroes half of it and the decoder learnt only the mean action (loss 4.5 vs 3.7 on the tests' data).
- **Action decoder** (§4.2): D(m, f_o, x_p), two batch-norm and five fully connected layers -> a raw frame (9);
  ρ_o = D(m_o, …), ρ_a = D(m_a, …), ρ_i = D(m_i, …) (the paper's "ρ_o = D(m_a, …)" is read as a typo for m_o).
- **Loss** (Eq. 4): ||x_a - ρ_o|| + ||x_a - ρ_a|| + ||x_a - ρ_i||, ℓ2 per sample, averaged over the batch; Adam,
  lr 1e-3, weight decay 1e-5 (§5); trained in one go on the positive samples only.
- **Scores** (§4.3): the validation errors e = mean of the three distances (x_h = 0) with their labels fit a KNN
  (:class:`~affviz.models.actionability.KNNScorer`, k = 500, fewer with fewer samples). σ(x_a) = KNN(e(x_a));
  φ at a point: ρ_o from q_o alone, its frame re-encoded through E_a and E_i (Eqs. 5-8, x_h = 0), φ =
  K_φ((||ρ_o - ρ_a|| + ||ρ_o - ρ_i||) / 2) (the printed formula is garbled; this is its evident reading); the
  proposal at a point is ρ_o (§5.1). The paper uses one K for both; φ's two-term error of a proposal against its
  own re-encoding lies below every validation error of a real action, so that K gave every point the same score.
  K_φ is a second KNN, fitted on φ's error at each validation sample's point with the sample's label.
- **σ's vote is class-balanced** (``knn_balanced``, :class:`~affviz.models.actionability.KNNScorer`): each
  neighbour weighted by the inverse of its class's count, so σ = 0.5 where successes are as frequent among the
  neighbours as in the whole set. The paper's plain vote is P(success | error); with the demo's 10 % (pulling) and
  31 % (pushing) successes it stayed below Where2Act's 0.5 threshold on almost every trial (F-score 0). The paper
  does not say how it thresholds its votes; a threshold calibrated on validation would need a second held-out
  set, which 9 / 21 validation successes cannot spare. σ's KNN also holds the training split's failures
  (``knn_failures``): the network trains on successes only and never sees them. On the held-out train-object
  trials (bundled networks) this moved σ's AUC 0.59 -> 0.63 (pulling) and 0.52 -> 0.66 (pushing). φ keeps the
  plain vote on the validation split: it is a sampling map (points drawn ∝ φ), not a thresholded likelihood.

Where the paper is silent (its supplementary, which has the layer widths, is not available), chosen here:

- Widths: every hidden layer has C channels (128), the backbone gives 128 per point; ReLU activations.
- q_o's object-branch input, the interaction branch's exact wiring: the bilinear network is low-rank
  (P((U θ_a) ⊙ (V θ_o)), Kim et al. 2017), the residual block adds FC(ReLU(FC([emb x_a, emb f_o, emb x_p, emb
  x_h]))) to it; the shared encoding module is two FC layers.
- Every action proposal is orthonormalised (Gram-Schmidt on the decoded direction and up) before it is used or
  re-encoded; errors compare the raw decoded 9 numbers with the orthonormal input frame.
- No MemAE entropy term (Eq. 4 is the whole loss; ``entropy_weight`` adds MemAE's if wanted).
- x_h is zero for the validation errors too: the test-time condition, and the motion of a failed trial would give
  its label away.
- k proposals at a point (the paper gives one, ρ_o): ρ_o, rotations of it (σ = 0.35 rad) and uniform frames,
  ranked by σ (ties by the error); ``candidates`` of them in all.
- Batch 32, the backbone's context (1024 points), centres (256 / 64 / 16) and half widths: affviz's choices, for
  CPUs; the epochs are the caller's.
- A map is computed at ``map_points`` (1024) seeded points and spread to the others by inverse-distance 3-NN
  (0: at every point); the heads cost about 1 M multiply-adds per point.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import Tensor, nn

from affviz.core.errors import AffvizError
from affviz.models.actionability import (
    BACKBONE_DEFAULTS,
    MOTION_DIM,
    KNNScorer,
    OnePointCloudModel,
    PointBackbone,
    _point_index,
    backbone_config,
    build_net,
    cloud_key,
    fit_network,
    frame_from_vector,
    frames_batch,
    map_rows,
    point_features,
    prepare,
    random_frames,
    register_actionability_model,
    seeded,
    spread,
)

__all__ = ["MAAL_DEFAULTS", "MAALNet", "MAAL", "train_maal", "create"]

NAME = "maal"
MAAL_DEFAULTS: dict[str, Any] = {**BACKBONE_DEFAULTS, "dim": 128, "memory": 200, "memory_init": math.sqrt(3),
                                 "shrink": None,
                                 "entropy_weight": 0.0, "candidates": 128, "lr": 1e-3, "weight_decay": 1e-5,
                                 "batch": 32, "knn_balanced": True, "knn_failures": True}
_ROWS = 8192   # rows of the heads run at once at inference


def _mlp(dims: list[int], *, last_relu: bool = True, bn_first: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = [nn.BatchNorm1d(dims[0])] if bn_first else []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or last_relu:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class MAALNet(nn.Module):
    """MME encoder + action memory + action decoder (module docstring). Inputs per row: f_o (F,), x_p (3,),
    x_a (9,), x_h (4,)."""

    def __init__(self, cfg: dict):
        super().__init__()
        C, Fd = int(cfg["dim"]), int(cfg["feat"])
        self.backbone = PointBackbone(**backbone_config(cfg))
        # Embeddings: two FC layers each.
        self.emb_action = _mlp([9, C, C])
        self.emb_motion = _mlp([MOTION_DIM, C, C])
        self.emb_feature = _mlp([Fd, C, C])
        self.emb_point = _mlp([3, C, C])
        # Learners.
        self.action_learner = _mlp([C, C, C, C])
        self.object_learner = _mlp([2 * C, C, C, C], bn_first=True)
        # Interaction: low-rank bilinear on (θ_a, θ_o) + residual merge of every modality's embedding.
        self.bilinear_a = nn.Linear(C, C)
        self.bilinear_o = nn.Linear(C, C)
        self.bilinear_out = nn.Linear(C, C)
        self.merge = _mlp([4 * C, C, C], last_relu=False)
        # Adapters (two FC layers per branch) and the shared encoding module.
        self.adapter_action = _mlp([C, C, C])
        self.adapter_object = _mlp([C, C, C])
        self.adapter_interaction = _mlp([C, C, C])
        self.encoding = _mlp([C, C, C], last_relu=False)
        # Memory (MemAE): N items of C, uniform in ±memory_init (module docstring: not MemAE's ±1/sqrt(C)).
        n_items = int(cfg["memory"])
        stdv = float(cfg["memory_init"])
        self.memory = nn.Parameter(torch.empty(n_items, C).uniform_(-stdv, stdv))
        self.shrink = float(cfg["shrink"]) if cfg.get("shrink") is not None else 1.0 / n_items
        # Decoder: two batch norms, five FC layers, on [m, f_o, x_p].
        self.decoder = nn.Sequential(
            nn.Linear(C + Fd + 3, C), nn.BatchNorm1d(C), nn.ReLU(),
            nn.Linear(C, C), nn.BatchNorm1d(C), nn.ReLU(),
            nn.Linear(C, C), nn.ReLU(),
            nn.Linear(C, C), nn.ReLU(),
            nn.Linear(C, 9))

    # --- the three branches
    def object_branch(self, f: Tensor, p: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """-> (q_o, θ_o, emb f_o, emb x_p)."""
        ef, ep = self.emb_feature(f), self.emb_point(p)
        theta_o = self.object_learner(torch.cat([ef, ep], -1))
        return self.encoding(self.adapter_object(theta_o)), theta_o, ef, ep

    def action_branch(self, a: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """-> (q_a, θ_a, emb x_a)."""
        ea = self.emb_action(a)
        theta_a = self.action_learner(ea)
        return self.encoding(self.adapter_action(theta_a)), theta_a, ea

    def interaction_branch(self, ea: Tensor, ef: Tensor, ep: Tensor, h: Tensor, theta_a: Tensor,
                           theta_o: Tensor) -> Tensor:
        """q_i = E_i(x_a, x_o, x_p, x_h, θ_a, θ_o) (Eq. 3)."""
        z = self.bilinear_out(torch.relu(self.bilinear_a(theta_a)) * torch.relu(self.bilinear_o(theta_o)))
        z = torch.relu(z + self.merge(torch.cat([ea, ef, ep, self.emb_motion(h)], -1)))
        return self.encoding(self.adapter_interaction(z))

    def address(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """MemAE read: (m, ŵ)."""
        w = torch.softmax(q @ self.memory.t(), dim=-1)
        lam = self.shrink
        w = torch.relu(w - lam) * w / ((w - lam).abs() + 1e-12)
        w = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
        return w @ self.memory, w

    def decode(self, m: Tensor, f: Tensor, p: Tensor) -> Tensor:
        return self.decoder(torch.cat([m, f, p], -1))

    def reconstruct(self, f: Tensor, p: Tensor, a: Tensor, h: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        """([ρ_o, ρ_a, ρ_i], [ŵ_o, ŵ_a, ŵ_i]) for rows of f_o, x_p, x_a, x_h."""
        q_o, theta_o, ef, ep = self.object_branch(f, p)
        q_a, theta_a, ea = self.action_branch(a)
        q_i = self.interaction_branch(ea, ef, ep, h, theta_a, theta_o)
        rho, ws = [], []
        for q in (q_o, q_a, q_i):
            m, w = self.address(q)
            rho.append(self.decode(m, f, p))
            ws.append(w)
        return rho, ws

    def loss(self, f: Tensor, p: Tensor, a: Tensor, h: Tensor, entropy_weight: float = 0.0) -> Tensor:
        rho, ws = self.reconstruct(f, p, a, h)
        loss = torch.stack([((a - r) ** 2).sum(-1).clamp_min(1e-12).sqrt().mean() for r in rho]).sum()
        if entropy_weight:
            loss = loss + entropy_weight * torch.stack([(-w * (w + 1e-12).log()).sum(-1).mean() for w in ws]).sum()
        return loss


def _dist(a: Tensor, b: Tensor) -> Tensor:
    return (a - b).norm(dim=-1)


class MAAL(OnePointCloudModel):
    """A trained MAAL (:class:`MAALNet` + the KNN scorer) answering :class:`~affviz.models.actionability.
    ActionabilityModel`. ``knn`` None (before it is fitted): scores are 1 / (1 + error) instead."""

    kind = NAME
    net: MAALNet

    def __init__(self, net: MAALNet, config: dict, knn: KNNScorer | None = None, name: str = NAME,
                 phi_knn: KNNScorer | None = None):
        super().__init__()
        self.net = net.eval()
        self.config = dict(config)
        self.knn = knn
        self.phi_knn = phi_knn
        self.name = name

    def extra_state(self) -> dict:
        return {"knn": self.knn.state() if self.knn is not None else None,
                "phi_knn": self.phi_knn.state() if self.phi_knn is not None else None}

    def _score(self, err: np.ndarray, knn: KNNScorer | None = None) -> np.ndarray:
        knn = knn or self.knn
        if knn is None:
            return (1.0 / (1.0 + err)).astype(np.float32)
        return knn(err)

    def _action_errors(self, f: Tensor, p: Tensor, a: Tensor) -> Tensor:
        """Eq. §4.3: (||x_a - ρ_o|| + ||x_a - ρ_a|| + ||x_a - ρ_i||) / 3 with x_h = 0, per row."""
        h = torch.zeros(len(a), MOTION_DIM)
        rho, _ = self.net.reconstruct(f, p, a, h)
        return (_dist(a, rho[0]) + _dist(a, rho[1]) + _dist(a, rho[2])) / 3

    def errors(self, points: np.ndarray, at: ArrayLike, directions: ArrayLike, ups: ArrayLike, *,
               seed: int = 0) -> np.ndarray:
        """The reconstruction error of each (point, pose) row (what the KNN scores)."""
        cloud, enc = self._encoded(points, seed)
        a = frames_batch(directions, ups).reshape(-1, 9)
        p = self._query_rows(cloud, at, len(a))
        with torch.no_grad():
            f = self._features(enc, p)
            return self._action_errors(f, torch.from_numpy(p), torch.from_numpy(a)).numpy().astype(np.float64)

    # --- the interface
    def success_batch(self, points: np.ndarray, at: ArrayLike, directions: ArrayLike, ups: ArrayLike, *,
                      seed: int = 0) -> np.ndarray:
        return self._score(self.errors(points, at, directions, ups, seed=seed))

    def _proposal_rows(self, f: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
        """(ρ_o as orthonormal frames (M, 9), the actionability error (M,)) at rows of f_o, x_p (Eqs. 5-8)."""
        net = self.net
        q_o, theta_o, ef, ep = net.object_branch(f, p)
        rho_o = frame_from_vector(net.decode(net.address(q_o)[0], f, p)).reshape(-1, 9)
        q_a, theta_a, ea = net.action_branch(rho_o)
        q_i = net.interaction_branch(ea, ef, ep, torch.zeros(len(f), MOTION_DIM), theta_a, theta_o)
        rho_a = net.decode(net.address(q_a)[0], f, p)
        rho_i = net.decode(net.address(q_i)[0], f, p)
        return rho_o, (_dist(rho_o, rho_a) + _dist(rho_o, rho_i)) / 2

    def actionability_errors(self, points: np.ndarray, rows: np.ndarray | None = None, *,
                             seed: int = 0) -> np.ndarray:
        """φ's error (||ρ_o - ρ_a|| + ||ρ_o - ρ_i||) / 2 at every point (or at the point indices ``rows``)."""
        cloud, enc = self._encoded(points, seed)
        xyz = cloud.xyz if rows is None else cloud.xyz[np.asarray(rows, dtype=np.int64)]
        out = []
        with torch.no_grad():
            for r0 in range(0, len(xyz), _ROWS):
                p = xyz[r0:r0 + _ROWS]
                _, err = self._proposal_rows(self._features(enc, p), torch.from_numpy(p))
                out.append(err.numpy().astype(np.float64))
        return np.concatenate(out) if out else np.zeros(0)

    def actionability(self, points: np.ndarray, *, seed: int = 0) -> np.ndarray:
        cloud, _ = self._encoded(points, seed)
        rows = map_rows(len(cloud.xyz), int(self.config["map_points"]), seed)
        return spread(cloud, rows, self._score(self.actionability_errors(points, rows, seed=seed), self.phi_knn))

    def proposals(self, points: np.ndarray, at: int | ArrayLike, k: int = 10, *,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = _point_index(np.asarray(points)[:, :3], at)
        k = int(k)
        if k < 1:
            raise AffvizError(f"k must be at least 1, got {k}")
        cloud, enc = self._encoded(points, seed)
        p = cloud.xyz[i:i + 1]
        rng = np.random.default_rng([seed, 5, i])
        n = max(int(self.config["candidates"]), k)
        with torch.no_grad():
            f = self._features(enc, p)
            rho_o, _ = self._proposal_rows(f, torch.from_numpy(p))
            base = rho_o.numpy().reshape(3, 3)
            near = n // 2
            rot = _small_rotations(near, 0.35, rng) @ base               # rotations of the proposal
            d_far, u_far = random_frames(n - 1 - near, rng)
            far = frames_batch(d_far, u_far)
            cand = np.concatenate([base[None], rot, far]).astype(np.float32)
            a = torch.from_numpy(cand.reshape(-1, 9))
            err = self._action_errors(f.expand(len(a), -1), torch.from_numpy(p).expand(len(a), -1), a)
        err_np = err.numpy().astype(np.float64)
        score = self._score(err_np)
        order = np.lexsort((err_np, -score))[:k]
        return cand[order, :, 0].copy(), cand[order, :, 1].copy(), score[order].astype(np.float32)


def _small_rotations(n: int, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """n rotation matrices about random axes by angles ~ N(0, sigma) (Rodrigues)."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True) + 1e-12
    angle = rng.normal(scale=sigma, size=(n, 1, 1))
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    K = K - K.transpose(0, 2, 1)
    eye = np.eye(3)[None]
    return (eye + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)).astype(np.float32)


# ------------------------------------------------------------------------------------------------ training
def train_maal(samples: list, validation: list, *, epochs: int, seed: int, progress: bool, config: dict,
               batch: int | None) -> dict:
    """MAAL on the positive ``samples`` (Eq. 4, Adam lr 1e-3 wd 1e-5), then the KNNs on the ``validation`` errors
    (positives and negatives, x_h = 0), σ's with the failures of ``samples`` added and a balanced vote (module
    docstring; ``knn_failures``, ``knn_balanced``). See :func:`affviz.models.actionability.train_actionability`;
    ``knn_samples`` in the result: the errors σ's KNN holds."""
    cfg = {**MAAL_DEFAULTS, **config}
    clouds, items = prepare(samples)
    positives = [it for it in items if it.success]
    if len(positives) < 2:
        raise AffvizError(f"MAAL trains on successful interactions and {len(positives)} of {len(items)} samples "
                          "succeeded", fix="record more interactions (affviz simulate) before training")
    if not validation:
        raise AffvizError("MAAL's KNN needs validation samples (successes and failures)")
    bs = int(batch or cfg["batch"])
    with seeded(seed):
        net = MAALNet(cfg)
        ew = float(cfg["entropy_weight"])

        def loss_fn(b, gen):
            f = point_features(net.backbone, b, gen)
            return net.loss(f, b.point, b.action, b.motion, ew)

        hist = fit_network(net, loss_fn, clouds, positives, epochs=epochs, batch=bs, lr=float(cfg["lr"]),
                           weight_decay=float(cfg["weight_decay"]), seed=seed,
                           context=int(cfg["context_points"]), progress=progress, desc="train maal")
    model = MAAL(net, cfg)
    errors, phi_errors, labels = validation_errors(model, validation)
    model.phi_knn = KNNScorer(phi_errors, labels)
    if cfg.get("knn_failures", False):
        # The training split's failures: the network never sees them (it trains on successes), so their errors
        # are drawn as the validation failures' are; σ's vote is balanced, so the extra failures do not bias it.
        failed = [s for s, it in zip(samples, items) if not it.success]
        if failed:
            e_f, _, y_f = validation_errors(model, failed)
            errors, labels = np.concatenate([errors, e_f]), np.concatenate([labels, y_f])
    model.knn = KNNScorer(errors, labels, balanced=bool(cfg.get("knn_balanced", False)))
    return {"model": model, **hist, "train": len(positives), "validation": len(validation),
            "knn_samples": len(labels)}


def validation_errors(model: MAAL, samples: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """σ's reconstruction errors (x_h = 0), φ's errors at their points, and the labels of ``samples``, one encoding
    per distinct point set."""
    from affviz.models.actionability import as_sample

    groups: dict[str, list[int]] = {}
    parsed = [as_sample(s) for s in samples]
    for j, s in enumerate(parsed):
        groups.setdefault(cloud_key(s.points[:, :3]), []).append(j)
    errors = np.zeros(len(parsed))
    phi = np.zeros(len(parsed))
    for rows in groups.values():
        pts = parsed[rows[0]].points
        errors[rows] = model.errors(pts, [parsed[j].index for j in rows],
                                    np.stack([parsed[j].direction for j in rows]),
                                    np.stack([parsed[j].up for j in rows]))
        phi[rows] = model.actionability_errors(pts, np.array([parsed[j].index for j in rows]))
    return errors, phi, np.array([s.success for s in parsed])


@register_actionability_model(NAME)
def create(checkpoint: str | Path | None = None, **config) -> MAAL:
    """MAAL (Liu et al.): MME encoder, action memory and decoder, KNN on reconstruction errors; trained weights
    from ``checkpoint`` (else untrained, for tests)."""
    net, cfg, ckpt = build_net(MAALNet, MAAL_DEFAULTS, checkpoint, NAME, config)
    extra = ckpt.get("extra") or {}
    knn, phi = extra.get("knn"), extra.get("phi_knn")
    return MAAL(net, cfg, KNNScorer.from_state(knn) if knn else None,
                phi_knn=KNNScorer.from_state(phi) if phi else None)
