"""``iagnet``: a faithful CPU port of IAG-Net (Yang et al., ICCV 2023; PIAD) that loads the reference checkpoints.

Read from ``yyvhang/IAGNet``: ``model/IAGNet.py`` (network), ``model/pointnet2_utils.py`` (PointNet++, here the
vectorised :mod:`affviz.models.pointnet2` with the same names), ``data_utils/dataset_PIAD.py`` and
``utils/get_box.py`` (test-time image, box and point preprocessing), ``inference.py`` and ``evalization.py`` (eval
mode, no grad, ``seed_torch(42)``, one pass). Our own code; state-dict names and shapes equal the reference's, so
``torch.load(ckpt)['model']`` loads strictly (:func:`affviz.models.checkpoints.read_checkpoint`).

Network (``IAG``): ``img_encoder.model`` ResNet-18 -> layer4 map F_I (B, 512, 7, 7); boxes (224-pixel space) times
``7 / 224``; object feature ``F_i`` = roi_align(F_I, object box with **x2 + 0.5**, 4x4, sampling 4), subject feature
``F_s`` = roi_align(F_I, subject box, 4x4, sampling 4), scene feature ``F_e`` = roi_align(F_I with both boxes' cells
zeroed, [0, 0, 6, 6], 4x4, **default sampling** -> ceil(6 / 4) = 2 samples per axis); ``point_encoder`` sa1..sa3
-> (B, 512, 64); ``JRA`` (shared ``to_common`` conv MLP on the 16 object tokens and the 64 point tokens, affinity
x 512^-0.5, softmax over points for the image side and over image tokens for the point side, ``i_atten`` /
``p_atten`` / ``joint_atten`` 4-head self-attention scaled by 1/sqrt(512) — the hidden size, not the head size —
with residual + LayerNorm) -> F_j (B, 64 + 16, 512); ``ARM`` (``proj_q`` queries F_j against subject and scene
tokens, x 512^-0.5, one shared LayerNorm, concat, Conv1d 1024 -> 512 + BN + ReLU); ``decoder``: F_j's first 64
tokens (not the ARM output) go into fp3, then fp2, fp1; the mean of the ARM's 64 point tokens multiplies every
point feature; ``out_head`` (Linear 512 -> 64, BN, ReLU, Linear 64 -> 1), sigmoid; ``cls_head`` on the two pooled
ARM halves -> 17 affordance logits (ending in a BatchNorm1d).

Traps reproduced (or avoided, where the reference is wrong on other devices):

- The reference scales the caller's box tensors **in place** (``sub_box[:, :] = sub_box * scale``) and builds its
  ROI tensors on a hard-coded ``cuda:0`` (or ``cuda:local_rank``); here boxes are copied and every tensor lives on
  the input's device.
- Box cells for the masks are ``int(v + 0.5)`` on the scaled boxes (Python ``int``: truncation toward zero; a
  negative index keeps Python's slicing meaning, as in the reference).
- The dataset (``get_crop`` / ``get_resize_box``) turns the LabelMe corners into ``np.int32`` (truncation), then
  scales them **inside the int32 array** (``224 / W``, ``224 / H``), truncating again: boxes reach the network as
  whole 224-pixel numbers. A missing subject box becomes [0, 0, 0, 0]; a missing object box crashes the
  reference (here: an AffvizError).
- The image is resized to 224 x 224 with PIL's default filter (bicubic) without keeping the aspect ratio, then
  ``ToTensor`` + ImageNet mean/std. Points: ``pc_normalize`` (centroid, largest distance) in float64 (the reference
  parses the txt into float64), then ``.float()``.
- Farthest point sampling starts at ``torch.randint(0, N, (B,))`` once per SA layer (sa1, sa2, sa3), the only random
  draws of a forward pass: ``predict(..., seed=s)`` draws them from ``torch.Generator().manual_seed(s)``, so a
  batch-size-1 output equals the reference's after ``torch.manual_seed(s)``. (``evalization.py`` seeds 42, but its
  shuffled DataLoader draws from the same generator before the first batch and it runs batches of 16 — the draws are
  per batch — so its per-sample starts cannot be reproduced from the seed alone.)
- The reference decoder multiplies by ``F_pa_pool.expand(-1, -1, 2048)``: it only runs on 2048 points; ``predict``
  resamples other clouds to 2048 (seeded) and carries the scores back to every point.
"""
from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from affviz.core.affordances import canonical
from affviz.core.errors import AffvizError
from affviz.models.pointnet2 import FeaturePropagation, PointNet2Encoder, StartIndex
from affviz.models.reference import N_POINTS, build_random, fps_generator, fps_starts, reference_points
from affviz.models.registry import ModelError, register_model
from affviz.models.resnet import ImgEncoder
from affviz.models.roi import roi_align

__all__ = ["IAGNet", "IAGNetModel", "create", "PIAD_AFFORDANCES", "reference_image", "reference_boxes", "IMAGE_SIZE"]

NAME = "iagnet"
IMAGE_SIZE = 224
# dataset_PIAD.py's affordance_label_list: the order of the 17 cls_head logits and of the txt score columns.
PIAD_AFFORDANCES = ("grasp", "contain", "lift", "open", "lay", "sit", "support", "wrapgrasp", "pour", "move",
                    "display", "push", "listen", "wear", "press", "cut", "stab")
_MEAN = torch.tensor([0.485, 0.456, 0.406])
_STD = torch.tensor([0.229, 0.224, 0.225])


class _SwapAxes(nn.Module):
    """The references' ``SwapAxes`` (holds no weights; keeps the Sequential indices of the state dict)."""

    def forward(self, x: Tensor) -> Tensor:
        return x.transpose(1, 2)


# ------------------------------------------------------------------------------------------------ network parts
class InherentRelation(nn.Module):
    """``Inherent_relation``: multi-head self-attention, logits / sqrt(hidden_size) (not head_dim), out + x -> LN."""

    def __init__(self, hidden: int, heads: int):
        super().__init__()
        if hidden % heads:
            raise ValueError(f"hidden size {hidden} is not a multiple of {heads} heads")
        self.hidden, self.heads = hidden, heads
        self.query = nn.Linear(hidden, hidden)
        self.key = nn.Linear(hidden, hidden)
        self.value = nn.Linear(hidden, hidden)
        self.ln = nn.LayerNorm(hidden)

    def forward(self, x: Tensor) -> Tensor:
        B, L, C = x.shape
        h, d = self.heads, C // self.heads
        q = self.query(x).view(B, L, h, d).transpose(1, 2)
        k = self.key(x).view(B, L, h, d).transpose(1, 2)
        v = self.value(x).view(B, L, h, d).transpose(1, 2)
        w = torch.softmax(torch.matmul(q, k.transpose(-2, -1)) / (self.hidden ** 0.5), dim=-1)
        out = torch.matmul(w, v).transpose(1, 2).reshape(B, L, C)
        return self.ln(out + x)


class JointRegionAlignment(nn.Module):
    """``Joint_Region_Alignment`` (state dict ``JRA.*``)."""

    def __init__(self, emb_dim: int = 512, heads: int = 4):
        super().__init__()
        self.emb_dim = emb_dim
        self.scale = emb_dim ** -0.5
        self.to_common = nn.Sequential(nn.Conv1d(emb_dim, 2 * emb_dim, 1), nn.BatchNorm1d(2 * emb_dim), nn.ReLU(),
                                       nn.Conv1d(2 * emb_dim, emb_dim, 1), nn.BatchNorm1d(emb_dim), nn.ReLU())
        self.i_atten = InherentRelation(emb_dim, heads)
        self.p_atten = InherentRelation(emb_dim, heads)
        self.joint_atten = InherentRelation(emb_dim, heads)

    def forward(self, f_i: Tensor, f_p: Tensor) -> Tensor:
        """f_i (B, C, h, w) object ROI map, f_p (B, C, N_p) -> F_j (B, N_p + h*w, C) (points first)."""
        B = f_p.shape[0]
        i = self.to_common(f_i.reshape(B, self.emb_dim, -1))
        p = self.to_common(f_p)
        phi = torch.bmm(p.transpose(1, 2), i) * self.scale  # (B, N_p, N_i)
        i_enh = torch.bmm(p, torch.softmax(phi, dim=1))  # (B, C, N_i): softmax over the points
        p_enh = torch.bmm(i, torch.softmax(phi, dim=-1).transpose(1, 2))  # (B, C, N_p): over the image tokens
        i_ = self.i_atten(i_enh.transpose(1, 2))
        p_ = self.p_atten(p_enh.transpose(1, 2))
        return self.joint_atten(torch.cat([p_, i_], 1))


class IAGCrossAttention(nn.Module):
    """IAG-Net's ``Cross_Attention`` (``ARM.cross_atten``): queries F_j against subject and scene tokens."""

    def __init__(self, emb_dim: int = 512, proj_dim: int = 512):
        super().__init__()
        self.proj_q = nn.Linear(emb_dim, proj_dim)
        self.proj_sk = nn.Linear(emb_dim, proj_dim)
        self.proj_sv = nn.Linear(emb_dim, proj_dim)
        self.proj_ek = nn.Linear(emb_dim, proj_dim)
        self.proj_ev = nn.Linear(emb_dim, proj_dim)
        self.scale = proj_dim ** -0.5
        self.layernorm = nn.LayerNorm(emb_dim)  # one LayerNorm shared by both outputs

    def forward(self, obj: Tensor, sub: Tensor, scene: Tensor) -> tuple[Tensor, Tensor]:
        q = self.proj_q(obj)
        a1 = torch.softmax(torch.bmm(q, self.proj_sk(sub).transpose(1, 2)) * self.scale, dim=-1)
        a2 = torch.softmax(torch.bmm(q, self.proj_ek(scene).transpose(1, 2)) * self.scale, dim=-1)
        i1 = torch.bmm(a1, self.proj_sv(sub))
        i2 = torch.bmm(a2, self.proj_ev(scene))
        return self.layernorm(obj + i1), self.layernorm(obj + i2)


class AffordanceRevealedModule(nn.Module):
    """``Affordance_Revealed_Module`` (state dict ``ARM.*``)."""

    def __init__(self, emb_dim: int = 512, proj_dim: int = 512):
        super().__init__()
        self.cross_atten = IAGCrossAttention(emb_dim, proj_dim)
        self.fusion = nn.Sequential(nn.Conv1d(2 * emb_dim, emb_dim, 1), nn.BatchNorm1d(emb_dim), nn.ReLU())

    def forward(self, f_j: Tensor, f_s: Tensor, f_e: Tensor) -> Tensor:
        """f_j (B, L, C), f_s / f_e (B, C, 4, 4) -> (B, L, C)."""
        B, _, C = f_j.shape
        t1, t2 = self.cross_atten(f_j, f_s.reshape(B, C, -1).transpose(1, 2), f_e.reshape(B, C, -1).transpose(1, 2))
        joint = torch.cat([t1.transpose(1, 2), t2.transpose(1, 2)], 1)  # (B, 2C, L)
        return self.fusion(joint).transpose(1, 2)


class IAGDecoder(nn.Module):
    """IAG-Net's ``Decoder`` (state dict ``decoder.{fp3,fp2,fp1,out_head,cls_head}``)."""

    def __init__(self, *, emb_dim: int = 512, n_p: int = 64, num_affordance: int = 17, extra_channels: int = 0):
        super().__init__()
        self.n_p = n_p
        self.fp3 = FeaturePropagation(512 + emb_dim, [768, 512])
        self.fp2 = FeaturePropagation(832, [768, 512])
        self.fp1 = FeaturePropagation(518 + extra_channels, [512, 512])
        self.out_head = nn.Sequential(nn.Linear(emb_dim, emb_dim // 8), _SwapAxes(), nn.BatchNorm1d(emb_dim // 8),
                                      nn.ReLU(), _SwapAxes(), nn.Linear(emb_dim // 8, 1))
        self.cls_head = nn.Sequential(nn.Linear(2 * emb_dim, emb_dim // 2), nn.BatchNorm1d(emb_dim // 2), nn.ReLU(),
                                      nn.Linear(emb_dim // 2, num_affordance), nn.BatchNorm1d(num_affordance))

    def forward(self, f_j: Tensor, affordance: Tensor, levels) -> tuple[Tensor, Tensor]:
        """-> per-point probabilities (B, N) and affordance logits (B, num_affordance)."""
        l0, l1, l2, l3 = levels
        p_align = f_j[:, :self.n_p]  # the JRA's point tokens feed fp3 (not the ARM's)
        f_pa, f_ia = affordance[:, :self.n_p], affordance[:, self.n_p:]
        up = self.fp3(l2.xyz, l3.xyz, l2.points, p_align.transpose(1, 2))
        up = self.fp2(l1.xyz, l2.xyz, l1.points, up)
        up = self.fp1(l0.xyz, l1.xyz, torch.cat([l0.xyz, l0.points], 1), up)  # (B, 512, N)
        pa_pool = F.adaptive_avg_pool1d(f_pa.transpose(1, 2), 1)  # (B, C, 1): the reference's AdaptiveAvgPool1d
        ia_pool = F.adaptive_avg_pool1d(f_ia.transpose(1, 2), 1)
        logits = self.cls_head(torch.cat([pa_pool, ia_pool], 1).flatten(1))
        scores = self.out_head((up * pa_pool).transpose(1, 2))  # (B, N, 1); broadcasting = the reference's expand
        return torch.sigmoid(scores).squeeze(-1), logits


class IAGNet(nn.Module):
    """IAG-Net with the reference's state-dict names (``img_encoder``, ``point_encoder``, ``JRA``, ``ARM``,
    ``decoder``). ``forward(img, xyz, sub_box, obj_box)`` -> (probabilities (B, N), affordance logits (B, 17))."""

    def __init__(self, *, n_p: int = 64, emb_dim: int = 512, proj_dim: int = 512, num_heads: int = 4,
                 num_affordance: int = 17, normal_channel: bool = False):
        super().__init__()
        if emb_dim != 512:
            raise ValueError("IAG-Net's emb_dim must be 512 (the ResNet-18 and PointNet++ widths)")
        self.n_p = n_p
        self.emb_dim = emb_dim
        self.normal_channel = normal_channel
        self.img_encoder = ImgEncoder()
        self.point_encoder = PointNet2Encoder(n_p=n_p, normal_channel=normal_channel)
        self.JRA = JointRegionAlignment(emb_dim, num_heads)
        self.ARM = AffordanceRevealedModule(emb_dim, proj_dim)
        self.decoder = IAGDecoder(emb_dim=emb_dim, n_p=n_p, num_affordance=num_affordance,
                                  extra_channels=3 if normal_channel else 0)

    def region_features(self, img: Tensor, f_img: Tensor, sub_box: Tensor, obj_box: Tensor):
        """``get_mask_feature`` + the scene ROI: object (B, C, 4, 4), subject (B, C, 4, 4), scene (B, C, 4, 4).

        Boxes (B, 4) [x1, y1, x2, y2] in the input image's pixels; never modified (scaled copies are used)."""
        B, _, h, w = f_img.shape
        device = f_img.device
        scale = h / img.shape[2]  # 7 / 224, as the reference (from the heights)
        sub = sub_box.detach().to(device=device, dtype=f_img.dtype) * scale  # a copy: the reference scales in place
        obj = obj_box.detach().to(device=device, dtype=f_img.dtype) * scale
        keep = torch.ones(B, 1, h, w, dtype=f_img.dtype, device=device)
        for i, (s, o) in enumerate(zip((sub + 0.5).tolist(), (obj + 0.5).tolist())):
            # int() truncates toward zero, slices keep Python's meaning of negative indices: as the reference.
            keep[i, :, int(o[1]):int(o[3]), int(o[0]):int(o[2])] = 0
            keep[i, :, int(s[1]):int(s[3]), int(s[0]):int(s[2])] = 0
        idx = torch.arange(B, dtype=f_img.dtype, device=device).unsqueeze(1)
        obj_rois = torch.cat([idx, obj[:, :2], obj[:, 2:3] + 0.5, obj[:, 3:4]], 1)  # object box x2 + 0.5
        sub_rois = torch.cat([idx, sub], 1)
        scene_rois = torch.cat([idx, torch.tensor([[0.0, 0.0, 6.0, 6.0]], dtype=f_img.dtype,
                                                  device=device).expand(B, 4)], 1)
        f_obj = roi_align(f_img, obj_rois, (4, 4), sampling_ratio=4)
        f_sub = roi_align(f_img, sub_rois, (4, 4), sampling_ratio=4)
        f_scene = roi_align(f_img * keep, scene_rois, (4, 4))  # default sampling_ratio=-1 (adaptive: 2)
        return f_obj, f_sub, f_scene

    def forward(self, img: Tensor, xyz: Tensor, sub_box: Tensor, obj_box: Tensor, *,
                start_index: StartIndex | Sequence[StartIndex] = None,
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """img (B, 3, 224, 224) normalised, xyz (B, 3, N) normalised, boxes (B, 4) in 224-pixel space ->
        (B, N) probabilities, (B, num_affordance) logits. FPS starts: ``start_index`` or drawn from ``generator``
        (None: the global generator, as the reference)."""
        return self.forward_features(img, self.img_encoder(img), xyz, sub_box, obj_box, start_index=start_index,
                                     generator=generator)

    def forward_features(self, img: Tensor, f_img: Tensor, xyz: Tensor, sub_box: Tensor, obj_box: Tensor, *,
                         start_index: StartIndex | Sequence[StartIndex] = None,
                         generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """:meth:`forward` after the image encoder: ``f_img`` (B, 512, 7, 7) is ``img_encoder(img)`` (a batch
        path encodes each image alone and stacks the maps)."""
        f_obj, f_sub, f_scene = self.region_features(img, f_img, sub_box, obj_box)
        levels = self.point_encoder(xyz, start_index=start_index, generator=generator)
        f_j = self.JRA(f_obj, levels[-1].points)
        affordance = self.ARM(f_j, f_sub, f_scene)
        return self.decoder(f_j, affordance, levels)


# -------------------------------------------------------------------------------------------- preprocessing
def reference_image(image) -> Tensor:
    """(H, W, 3) RGB -> (3, 224, 224) float32 as the PIAD / PIADv2 loaders: PIL ``resize((224, 224))`` (its default
    filter, bicubic; aspect not kept), ``ToTensor`` (/ 255), ImageNet mean/std."""
    from PIL import Image

    from affviz.models.image_encoder import as_rgb

    rgb = as_rgb(image)
    im = Image.fromarray(rgb)
    if im.size != (IMAGE_SIZE, IMAGE_SIZE):
        im = im.resize((IMAGE_SIZE, IMAGE_SIZE), Image.Resampling.BICUBIC)
    x = torch.from_numpy(np.array(im, dtype=np.uint8)).permute(2, 0, 1).float().div(255)
    return x.sub_(_MEAN.view(3, 1, 1)).div_(_STD.view(3, 1, 1))


def _finite_box(name: str, box) -> list[float]:
    try:
        vals = [float(v) for v in box]
    except (TypeError, ValueError):
        raise AffvizError(f"the {name} box must be [x1, y1, x2, y2] numbers, got {box!r}") from None
    if len(vals) != 4 or not np.isfinite(vals).all():
        raise AffvizError(f"the {name} box must be 4 finite numbers [x1, y1, x2, y2], got {box!r}")
    return vals


def reference_boxes(boxes: Mapping | None, width: int, height: int) -> tuple[Tensor, Tensor]:
    """{"subject": box, "object": box} in the image's pixels -> (subject, object) (4,) float32 in 224-pixel space,
    as ``get_crop`` + ``get_resize_box``: corners to ``np.int32`` (truncation), scaled inside the int32 array
    (truncation again). A missing subject box is [0, 0, 0, 0] (the reference's own fallback); the object box is
    required."""
    boxes = dict(boxes or {})
    unknown = set(boxes) - {"subject", "object"}
    if unknown:
        raise AffvizError(f"unknown box names {sorted(unknown)}",
                          fix="give boxes={'subject': [x1, y1, x2, y2], 'object': [x1, y1, x2, y2]} in image pixels")
    if boxes.get("object") is None:
        raise AffvizError("IAG-Net needs the object box of the interaction image (the reference cannot run "
                          "without one)", fix="give boxes={'object': [x1, y1, x2, y2], 'subject': [...]} in the "
                                              "image's pixels (PIAD's LabelMe json)")
    sx, sy = IMAGE_SIZE / width, IMAGE_SIZE / height
    out = []
    for name in ("subject", "object"):
        b = boxes.get(name)
        arr = np.array(_finite_box(name, b) if b is not None else [0.0, 0.0, 0.0, 0.0], np.int32)
        arr[0], arr[2] = arr[0] * sx, arr[2] * sx  # assignment into int32: truncation, as the reference
        arr[1], arr[3] = arr[1] * sy, arr[3] * sy
        out.append(torch.tensor(arr).float())
    return out[0], out[1]


# --------------------------------------------------------------------------------------- the GroundingModel
def _infer_config(state: Mapping[str, Tensor]) -> dict:
    """num_affordance and normal_channel from a reference state dict (get_IAGNet: 17; the class default: 18)."""
    cfg = {}
    w = state.get("decoder.cls_head.3.weight")
    if isinstance(w, Tensor) and w.dim() == 2:
        cfg["num_affordance"] = int(w.shape[0])
    w = state.get("point_encoder.sa1.conv_blocks.0.0.weight")
    if isinstance(w, Tensor) and w.dim() == 4:
        cfg["normal_channel"] = int(w.shape[1]) == 9
    return cfg


class IAGNetModel:
    """The ``iagnet`` GroundingModel (``inputs = {"image", "boxes"}``): an :class:`IAGNet` in eval mode."""

    inputs = frozenset({"image", "boxes"})

    def __init__(self, net: IAGNet, *, name: str = NAME, checkpoint: str | Path | None = None):
        if net.normal_channel:
            raise ModelError("this IAG-Net checkpoint expects normals (normal_channel=True); affviz points are xyz "
                             "only", file=checkpoint)
        self.name = name
        self.net = net.eval().requires_grad_(False)
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        cls_out = net.decoder.cls_head[3]
        assert isinstance(cls_out, nn.Linear)
        n_aff = cls_out.out_features
        self.affordances = [canonical(a) or a for a in PIAD_AFFORDANCES] if n_aff == len(PIAD_AFFORDANCES) else \
            [f"class {i}" for i in range(n_aff)]
        self._lock = threading.Lock()  # one forward at a time

    @classmethod
    def from_checkpoint(cls, path: str | Path, **config) -> IAGNetModel:
        """Load a reference checkpoint (``{'model': state_dict, ...}``; ``module.`` stripped) strictly."""
        from affviz.models.checkpoints import load_weights, read_checkpoint

        state = read_checkpoint(path)
        net = load_weights(IAGNet(**{**_infer_config(state), **config}), state, file=path, model="IAG-Net")
        return cls(net, checkpoint=path)

    @classmethod
    def random(cls, seed: int = 0, **config) -> IAGNetModel:
        """A port with random weights (tests, benchmarks): same code path, meaningless scores."""
        return cls(build_random(IAGNet, seed, **config), name=f"{NAME}[random]")

    def _inputs(self, points, image, boxes, seed):
        if image is None:
            raise AffvizError("IAG-Net needs an interaction image",
                              fix="pass image=(H, W, 3) uint8 RGB and boxes={'subject': ..., 'object': ...}")
        from affviz.models.image_encoder import as_rgb

        rgb = as_rgb(image)
        sub, obj = reference_boxes(boxes, rgb.shape[1], rgb.shape[0])
        img = reference_image(rgb)[None]
        xyz, idx, n = reference_points(points, seed=seed, dtype=np.float64)
        return img, xyz, sub[None], obj[None], idx, n

    @torch.no_grad()
    def _run(self, points, image, boxes, seed):
        img, xyz, sub, obj, idx, n = self._inputs(points, image, boxes, seed)
        device = self.net.decoder.out_head[0].weight.device  # wherever the caller moved the network
        with self._lock:
            probs, logits = self.net(img.to(device), xyz.to(device), sub.to(device), obj.to(device),
                                     generator=fps_generator(seed))
        return probs[0].cpu().numpy().astype(np.float32), logits[0].cpu(), idx, n

    def predict(self, points: np.ndarray, *, text=None, image=None, boxes=None, knowledge=None,
                seed: int = 0) -> np.ndarray:
        """points (N, 3) as stored + image (H, W, 3) + boxes {"subject", "object"} in its pixels -> (N,) float32."""
        from affviz.models.grounding import spread_scores

        scores, _, idx, n = self._run(points, image, boxes, seed)
        return spread_scores(scores, points, idx, n)

    @torch.no_grad()
    def predict_batch(self, points: list[np.ndarray], queries: list[dict], seeds: list[int]) -> list[np.ndarray]:
        """``predict`` of each item: each image through ResNet-18 alone, then ROI pooling, the point encoder (the
        starts each seed draws alone: :func:`affviz.models.reference.fps_starts`), JRA, ARM and the decoder once on
        the stacked batch."""
        from affviz.models.grounding import spread_scores

        items = [self._inputs(p, q.get("image"), q.get("boxes"), s) for p, q, s in zip(points, queries, seeds)]
        device = next(self.net.decoder.parameters()).device  # wherever the caller moved the network
        enc = self.net.point_encoder
        starts = fps_starts(seeds, (N_POINTS, enc.sa1.npoint, enc.sa2.npoint))

        def stack(k: int) -> Tensor:
            return torch.cat([it[k] for it in items]).to(device)

        img = stack(0)
        with self._lock:
            f_img = torch.cat([self.net.img_encoder(img[b:b + 1]) for b in range(len(items))])
            probs, _ = self.net.forward_features(img, f_img, stack(1), stack(2), stack(3),
                                                 start_index=[s.to(device) for s in starts])
        scores = probs.cpu().numpy().astype(np.float32)
        return [spread_scores(scores[b], points[b], it[4], it[5]) for b, it in enumerate(items)]

    def predict_affordance(self, points: np.ndarray, *, image, boxes=None, seed: int = 0) -> dict[str, float]:
        """Softmax of the 17 ``cls_head`` logits (the affordance the image shows), highest first."""
        _, logits, _, _ = self._run(points, image, boxes, seed)
        prob = torch.softmax(logits, 0).tolist()
        return dict(sorted(zip(self.affordances, prob), key=lambda kv: -kv[1]))


_OPTIONS = ("n_p", "proj_dim", "num_heads", "num_affordance")


@register_model(NAME)
def create(checkpoint: str | Path | None = None, **kwargs) -> IAGNetModel:
    """IAG-Net (PIAD; image + subject/object boxes), a port of yyvhang/IAGNet; needs its checkpoint (IAG_Seen.pt)."""
    unknown = sorted(set(kwargs) - set(_OPTIONS))
    if unknown:
        raise ModelError(f"iagnet does not take {', '.join(unknown)}",
                         fix=f"options: checkpoint, {', '.join(_OPTIONS)} (the reference's constructor arguments)")
    if checkpoint is None:
        raise ModelError("iagnet is a port of the reference IAG-Net and needs its trained weights",
                         fix="give the checkpoint: --model iagnet=PATH/TO/IAG_Seen.pt (published with "
                             "yyvhang/IAGNet), or create_model('iagnet', checkpoint=PATH)")
    return IAGNetModel.from_checkpoint(checkpoint, **kwargs)
