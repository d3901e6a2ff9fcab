"""Lifting an interaction image into 3D: a coloured point cloud (xyz + rgb) of what the picture shows.

QueryMe reasons over the interaction image lifted into 3D (person + object as points). :func:`lift` is the one
entry point; it takes the geometry from the first of these that is there:

1. ``depth=``: a :class:`DepthMap` given by the caller;
2. the depth file stored beside the image, ``<image file>.depth.npz`` (``images/x.jpg`` -> ``images/x.jpg.depth.npz``;
   the whole image file name plus ``.depth.npz``, so ``x.jpg`` and ``x.png`` never share one), when ``image_path=``
   is given — the demo's renderer writes one for every interaction image (``affviz build-demo --add-depth``);
3. ``depth_model=``: a :class:`DepthModel`, a ``transformers`` depth-estimation model from a local folder
   (``--depth-model FOLDER``; nothing is downloaded);

and otherwise raises :class:`LiftUnavailable`, whose message lists those choices and the model's 2D-image-features
ablation (``hoi_source="image"``), which needs no 3D at all.

Lifting: every pixel with a valid depth (finite, > 0) is back-projected with the intrinsics ``K`` (OpenCV
convention: x right, y down, z forward; pixel (u, v) = (column, row) has its centre at (u, v)), moved to the world
by ``cam_to_world`` and given the pixel's RGB in [0, 1]. More valid pixels than ``max_points``: a seeded subset
without repetition. The depth is the z-depth (along the optical axis), not the distance along the ray.

The depth file (``docs/formats.md``, "Depth beside an image"): a compressed ``.npz`` whose depth is stored as
``q = 1 + round(log(depth / depth_min) / log_step)`` (uint16, 0 = no geometry), i.e. a constant *relative*
precision (``log_step`` 1e-3: a step of 0.1% of the depth, several times finer than the lateral size of a pixel at
the demo's focal lengths), coded as the zig-zagged mixed second difference of ``q`` split into its high and low
bytes, which deflate compresses ~5x better than ``q`` itself on smooth surfaces (the bundled demo's 519 depth files
take under 5 MB). :func:`read_depth` undoes it with two cumulative sums and checks every key, shape and dtype.

A :class:`DepthModel` predicts depth up to an unknown scale (metric models: in metres). With no intrinsics known,
the camera is a pinhole with a horizontal field of view of :data:`DEFAULT_FOV_DEG` degrees, centred, at the world
origin (identity ``cam_to_world``). Relative models (DPT / MiDaS, Depth Anything "relative") output inverse depth up
to scale and shift: it is normalised to [0, 1] over the image and mapped to depths between 1 and 10 units
(inverse depth ``0.1 + 0.9 d``) — a choice, since the true shift is unknown.
"""
from __future__ import annotations

import io
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from affviz.core.errors import AffvizError, FormatError
from affviz.models.registry import ModelError

DEPTH_SUFFIX = ".depth.npz"
DEFAULT_FOV_DEG = 60.0     # horizontal field of view assumed for a depth model's picture
LOG_STEP = 1e-3            # relative depth step of the stored depth (0.1% of the depth)
FORMAT_VERSION = 1
_KEYS = ("version", "depth_code", "depth_min", "log_step", "K", "cam_to_world")


class LiftUnavailable(AffvizError):
    """An image cannot be lifted to 3D: no depth given, none stored beside it, and no depth model."""


@dataclass
class DepthMap:
    """What an image needs to be lifted: ``depth`` (H, W) float32 z-depth (metres or the model's units; 0, NaN or
    inf = no geometry there), ``K`` (3, 3) pinhole intrinsics (OpenCV convention, see the module doc) and
    ``cam_to_world`` (4, 4), the camera's pose in the world frame the cloud is wanted in."""

    depth: np.ndarray
    K: np.ndarray
    cam_to_world: np.ndarray

    def __post_init__(self):
        self.depth = np.asarray(self.depth, np.float32)
        self.K = np.asarray(self.K, np.float64)
        self.cam_to_world = np.asarray(self.cam_to_world, np.float64)
        if self.depth.ndim != 2 or self.K.shape != (3, 3) or self.cam_to_world.shape != (4, 4):
            raise ValueError(f"DepthMap needs depth (H, W), K (3, 3) and cam_to_world (4, 4); got "
                             f"{self.depth.shape}, {self.K.shape}, {self.cam_to_world.shape}")

    @property
    def size(self) -> tuple[int, int]:
        """(width, height), as PIL's ``Image.size``."""
        return int(self.depth.shape[1]), int(self.depth.shape[0])

    @property
    def valid(self) -> np.ndarray:
        d = self.depth
        return np.isfinite(d) & (d > 0)


def depth_path(image_path: str | Path) -> Path:
    """Where the depth of ``image_path`` is stored: the image's file name plus ``.depth.npz``, beside it."""
    p = Path(image_path)
    return p.with_name(p.name + DEPTH_SUFFIX)


# --- the depth file -----------------------------------------------------------------------------------------
def _zigzag(r: np.ndarray) -> np.ndarray:
    r = r.astype(np.int32)
    return np.where(r >= 0, 2 * r, -2 * r - 1).astype(np.uint16)


def _unzigzag(z: np.ndarray) -> np.ndarray:
    z = z.astype(np.int32)
    return np.where(z % 2 == 0, z // 2, -(z + 1) // 2).astype(np.int16)


def _check_camera(K: np.ndarray, cam_to_world: np.ndarray, file: Path | None) -> None:
    if K.shape != (3, 3) or cam_to_world.shape != (4, 4):
        raise FormatError(f"K must be 3x3 and cam_to_world 4x4, got {K.shape} and {cam_to_world.shape}", file=file,
                          fix="store the pinhole intrinsics and the 4x4 camera-to-world matrix")
    for name, m in (("K", K), ("cam_to_world", cam_to_world)):
        if not np.isfinite(m).all():
            raise FormatError(f"{name} holds NaN or inf", file=file, fix="store finite camera matrices")
    if not np.allclose(cam_to_world[3], [0, 0, 0, 1]):
        raise FormatError(f"the last row of cam_to_world must be 0 0 0 1, got {cam_to_world[3].tolist()}", file=file)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise FormatError(f"the focal lengths in K must be positive, got {K[0, 0]} and {K[1, 1]}", file=file)


def encode_depth(depth_map: DepthMap, *, log_step: float = LOG_STEP) -> dict[str, np.ndarray]:
    """The arrays of a depth file (see the module doc)."""
    d = np.asarray(depth_map.depth, np.float64)
    if d.ndim != 2:
        raise FormatError(f"depth must be an (H, W) array, got shape {d.shape}")
    K = np.asarray(depth_map.K, np.float64)
    T = np.asarray(depth_map.cam_to_world, np.float64)
    _check_camera(K, T, None)
    valid = np.isfinite(d) & (d > 0)
    q = np.zeros(d.shape, np.int64)
    lo = float(d[valid].min()) if valid.any() else 1.0
    if valid.any():
        q[valid] = 1 + np.round(np.log(d[valid] / lo) / log_step).astype(np.int64)
    if q.max(initial=0) > 65535:
        raise FormatError(f"the depth range {lo:g} .. {float(d[valid].max()):g} is too wide for log_step {log_step}",
                          fix="pass a larger log_step")
    # the mixed second difference, wrapped to 16 bits: two cumulative sums modulo 2**16 give q back exactly
    res = np.diff(np.diff(q, axis=0, prepend=0), axis=1, prepend=0)
    wrapped = ((res + 32768) % 65536 - 32768).astype(np.int16)
    z = _zigzag(wrapped)
    code = np.stack([(z >> 8).astype(np.uint8), (z & 0xFF).astype(np.uint8)])
    return {"version": np.array(FORMAT_VERSION, np.int32), "depth_code": code,
            "depth_min": np.array(lo, np.float64), "log_step": np.array(log_step, np.float64),
            "K": K, "cam_to_world": T}


def write_depth(path: str | Path, depth_map: DepthMap, *, log_step: float = LOG_STEP) -> None:
    """Write ``depth_map`` to ``path`` (usually :func:`depth_path` of the image), atomically: a temp file in the
    same folder, then ``os.replace``, so a reader never sees half a file."""
    from affviz.store.atomic import write_bytes

    write_bytes(Path(path), depth_file_bytes(depth_map, log_step=log_step))


def depth_file_bytes(depth_map: DepthMap, *, log_step: float = LOG_STEP) -> bytes:
    """The bytes of a depth file: a deflated ``.npz`` like ``np.savez_compressed``'s, but with fixed member dates
    (numpy stamps the time), so the same depth always gives the same bytes (the demo's builds are reproducible)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, arr in encode_depth(depth_map, log_step=log_step).items():
            member = io.BytesIO()
            np.save(member, arr, allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, member.getvalue())
    return buf.getvalue()


def read_depth(path: str | Path, *, image_size: tuple[int, int] | None = None) -> DepthMap:
    """Read a depth file. ``image_size`` ((width, height), as ``Image.size``): the image it belongs to, whose size
    it must have. Any missing key, wrong shape or dtype, non-finite camera or size mismatch raises a
    :class:`FormatError` naming the file."""
    path = Path(path)
    fix = ("rebuild it (affviz build-demo --add-depth DEMO for the demo) or write it with "
           "affviz.models.lifting.write_depth")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise FormatError("the depth file does not exist", file=path, fix=fix) from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise FormatError(f"not a readable .npz depth file ({type(exc).__name__}: {exc})", file=path,
                          fix=fix) from exc
    if not isinstance(arrays, dict):
        raise FormatError("not an .npz archive", file=path, fix=fix)
    missing = [k for k in _KEYS if k not in arrays]
    if missing:
        raise FormatError(f"the depth file lacks {', '.join(missing)} (has {', '.join(sorted(arrays)) or 'nothing'})",
                          file=path, fix=fix)
    if int(arrays["version"]) != FORMAT_VERSION:
        raise FormatError(f"depth file version {int(arrays['version'])}, this affviz reads {FORMAT_VERSION}",
                          file=path, fix=fix)
    code = arrays["depth_code"]
    if code.dtype != np.uint8 or code.ndim != 3 or code.shape[0] != 2:
        raise FormatError(f"depth_code must be uint8 of shape (2, H, W), got {code.dtype} {code.shape}",
                          file=path, fix=fix)
    lo, step = arrays["depth_min"], arrays["log_step"]
    for name, v in (("depth_min", lo), ("log_step", step)):
        if v.shape != () or v.dtype.kind != "f" or not np.isfinite(v) or float(v) <= 0:
            raise FormatError(f"{name} must be a positive finite float scalar, got {v.dtype} {v.shape} {v!r}",
                              file=path, fix=fix)
    K, T = arrays["K"], arrays["cam_to_world"]
    for name, v in (("K", K), ("cam_to_world", T)):
        if v.dtype.kind != "f":
            raise FormatError(f"{name} must be a float array, got {v.dtype}", file=path, fix=fix)
    _check_camera(K, T, path)
    H, W = code.shape[1:]
    if image_size is not None and tuple(image_size) != (W, H):
        raise FormatError(f"the depth map is {W}x{H} pixels but its image is {image_size[0]}x{image_size[1]} "
                          "(width x height)", file=path, fix="store the depth at the image's size")
    z = (code[0].astype(np.uint16) << 8) | code[1].astype(np.uint16)
    res = _unzigzag(z).view(np.uint16)
    q = np.cumsum(np.cumsum(res, axis=0, dtype=np.uint16), axis=1, dtype=np.uint16).astype(np.float64)
    depth = np.where(q > 0, float(lo) * np.exp((q - 1) * float(step)), 0.0).astype(np.float32)
    return DepthMap(depth, K.astype(np.float64), T.astype(np.float64))


# --- a depth model from the user's disk ---------------------------------------------------------------------
def pinhole(width: int, height: int, fov_deg: float = DEFAULT_FOV_DEG) -> np.ndarray:
    """Intrinsics of a centred pinhole with horizontal field of view ``fov_deg`` (square pixels)."""
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


class DepthModel:
    """A ``transformers`` depth-estimation model (DPT, GLPN, Depth Anything, ...) loaded from a local folder with
    ``config.json``, its weights and ``preprocessor_config.json``; never downloaded. ``predict(image)`` gives a
    :class:`DepthMap` at the image's size (see the module doc for units and the assumed camera)."""

    def __init__(self, folder: str | Path, *, fov_deg: float = DEFAULT_FOV_DEG, device: str = "cpu"):
        from affviz.models.text_encoder import offline

        offline()
        self.folder = Path(folder)
        self.fov_deg = float(fov_deg)
        fix = ("give --depth-model a folder saved by a transformers depth-estimation model's save_pretrained "
               "(config.json, model.safetensors or pytorch_model.bin) plus its image processor's "
               "(preprocessor_config.json)")
        if not self.folder.is_dir():
            raise ModelError("the depth model folder does not exist" if not self.folder.exists()
                             else "the depth model must be a folder, not a file", file=self.folder, fix=fix)
        missing = [n for n in ("config.json", "preprocessor_config.json") if not (self.folder / n).is_file()]
        if not any((self.folder / n).is_file() for n in ("model.safetensors", "pytorch_model.bin")) and not any(
                self.folder.glob("model-*.safetensors")):
            missing.append("the weights (model.safetensors or pytorch_model.bin)")
        if missing:
            raise ModelError(f"the depth model folder lacks {', '.join(missing)}", file=self.folder, fix=fix)
        try:
            config = json.loads((self.folder / "config.json").read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ModelError(f"config.json is not readable JSON ({exc})", file=self.folder / "config.json",
                             fix=fix) from exc
        try:
            from transformers import AutoImageProcessor, AutoModelForDepthEstimation
        except ImportError as exc:
            raise ModelError("the 'transformers' package is not installed", fix="pip install transformers") from exc
        try:
            self.processor = AutoImageProcessor.from_pretrained(str(self.folder), local_files_only=True)
            self.model = AutoModelForDepthEstimation.from_pretrained(str(self.folder), local_files_only=True)
        except Exception as exc:  # transformers raises many kinds (ValueError, OSError, KeyError) for a bad folder
            raise ModelError(f"not a loadable depth-estimation model ({type(exc).__name__}: {str(exc)[:300]})",
                             file=self.folder, fix=fix) from exc
        self.model.eval().to(device)
        self.device = device
        kind = str(config.get("model_type", ""))
        # DPT (MiDaS) and relative Depth Anything predict inverse depth; GLPN, ZoeDepth and metric ones depth
        self.inverse = kind in ("dpt", "depth_anything", "prompt_depth_anything") and \
            config.get("depth_estimation_type", "relative") != "metric"

    def predict(self, image: Any) -> DepthMap:
        import torch
        import torch.nn.functional as F

        rgb = _as_rgb_uint8(image)
        H, W = rgb.shape[:2]
        inputs = self.processor(images=rgb, return_tensors="pt")
        with torch.no_grad():
            out = self.model(pixel_values=inputs["pixel_values"].to(self.device)).predicted_depth
        pred = F.interpolate(out.reshape(1, 1, *out.shape[-2:]).float(), size=(H, W), mode="bilinear",
                             align_corners=False)[0, 0].cpu().numpy().astype(np.float64)
        if self.inverse:
            lo, hi = float(np.nanmin(pred)), float(np.nanmax(pred))
            d = (pred - lo) / (hi - lo) if hi > lo else np.zeros_like(pred)
            depth = 1.0 / (0.1 + 0.9 * d)
        else:
            depth = np.where(pred > 0, pred, 0.0)
        return DepthMap(depth.astype(np.float32), pinhole(W, H, self.fov_deg), np.eye(4))


# --- lifting ------------------------------------------------------------------------------------------------
def _as_rgb_uint8(image: Any) -> np.ndarray:
    """(H, W, 3) uint8 from a PIL image, an (H, W, 3) uint8 array or an (H, W, 3) float array in [0, 1]."""
    if hasattr(image, "convert"):
        return np.asarray(image.convert("RGB"), np.uint8)
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"the image must be (H, W, 3) RGB, got shape {a.shape}")
    if a.dtype == np.uint8:
        return a
    return (np.clip(a.astype(np.float64), 0, 1) * 255 + 0.5).astype(np.uint8)


def backproject(depth_map: DepthMap, rgb: np.ndarray) -> np.ndarray:
    """(N, 6) float32 xyz (world) + rgb (in [0, 1]) of every pixel with valid depth, in row-major order."""
    v, u = np.nonzero(depth_map.valid)
    z = depth_map.depth[v, u].astype(np.float64)
    K = np.asarray(depth_map.K, np.float64)
    T = np.asarray(depth_map.cam_to_world, np.float64)
    # general pinhole (skew allowed): solve K [x y 1]^T = [u v 1]^T per pixel
    ray = np.linalg.solve(K, np.stack([u, v, np.ones_like(u)]).astype(np.float64)).T
    cam = ray / ray[:, 2:3] * z[:, None]
    xyz = cam @ T[:3, :3].T + T[:3, 3]
    colour = rgb[v, u].astype(np.float64) / 255.0
    return np.concatenate([xyz, colour], 1).astype(np.float32)


def lift(image: Any, *, depth: DepthMap | None = None, depth_model: DepthModel | None = None,
         image_path: str | Path | None = None, max_points: int = 4096, seed: int = 0) -> np.ndarray:
    """The interaction ``image`` (PIL image, RGB array, or a path to the image file) as an (N', 6) float32 cloud:
    xyz in the depth's world frame, rgb in [0, 1]; N' <= ``max_points`` (a seeded subset, without repetition,
    when more pixels have depth). Geometry from ``depth``, else the file beside ``image_path``
    (:func:`depth_path`), else ``depth_model``; else :class:`LiftUnavailable`."""
    if isinstance(image, (str, Path)):
        image_path = image_path or image
        from PIL import Image

        with Image.open(image) as im:
            image = im.convert("RGB")
    rgb = _as_rgb_uint8(image)
    size = (rgb.shape[1], rgb.shape[0])
    if depth is None and image_path is not None and depth_path(image_path).exists():
        depth = read_depth(depth_path(image_path), image_size=size)
    if depth is None and depth_model is not None:
        depth = depth_model.predict(rgb)
    if depth is None:
        name = str(image_path) if image_path is not None else "this image (given without its path)"
        where = depth_path(image_path) if image_path is not None else "<image file>.depth.npz"
        raise LiftUnavailable(
            f"cannot lift {name} to 3D: no depth map was given, none is stored beside it ({where}) and no depth "
            "model was given", file=image_path,
            fix=f"(1) store a depth map beside the image: affviz.models.lifting.write_depth('{where}', "
                "DepthMap(depth, K, cam_to_world)) (for the demo: affviz build-demo --add-depth DEMO_FOLDER); "
                "(2) give a monocular depth model folder with --depth-model FOLDER (a transformers "
                "depth-estimation model saved with save_pretrained); or (3) use the model's 2D-image-features "
                "ablation, hoi_source=\"image\", which needs no 3D")
    if depth.size != size:
        raise FormatError(f"the depth map is {depth.size[0]}x{depth.size[1]} pixels but the image is "
                          f"{size[0]}x{size[1]} (width x height)", file=image_path,
                          fix="give a depth map of the image's size")
    cloud = backproject(depth, rgb)
    if len(cloud) > max_points:
        keep = np.random.default_rng(seed).choice(len(cloud), size=max_points, replace=False)
        cloud = cloud[np.sort(keep)]
    return cloud
