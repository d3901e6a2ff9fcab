"""What every 2D grounding model shares (``default-2d``, ``iagnet-2d``): the two ways it is asked, one mask answers
both.

A 2D model (``is_2d = True``) grounds an instruction on a picture: subclasses give ``name`` and
``predict_mask(rgb, question) -> (H, W)`` float32 in [0, 1]. The viewer and ``affviz eval --task 2d`` call
``predict(sample, question)`` on a sample whose points are its pixels; the GroundingModel form ``predict(points,
text=..., image=...)`` reads each point as a pixel position (x, y) in ``image``.
"""
from __future__ import annotations

import numpy as np

from affviz.core.errors import AffvizError
from affviz.core.sample import Sample

__all__ = ["PictureModel", "sample_picture", "mask_at"]


def sample_picture(sample: object, who: str) -> np.ndarray:
    """The (H, W, 3) uint8 picture of a 2D sample (:meth:`ImageGrid.read_rgb`); AffvizError naming the sample for
    anything else."""
    if not isinstance(sample, Sample):
        raise AffvizError(f"{who} grounds 2D samples; got a {type(sample).__name__}",
                          fix="pass a Sample with grid set (an image of a UMD / IIT-AFF dataset)")
    if sample.grid is None:
        raise AffvizError(f"sample {sample.id!r} is not an image (no grid): {who} grounds 2D samples only",
                          entry=sample.id, fix="use a 3D model (default-text, default-image) for 3D objects")
    return sample.grid.read_rgb()


def mask_at(mask: np.ndarray, points: object, who: str) -> np.ndarray:
    """(N,) float32: the value of the pixel each point (x, y, ...) falls in, clamped to the mask."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise AffvizError(f"{who} reads points as (N, 2+) pixel positions; got shape {pts.shape}")
    h, w = mask.shape
    cols = np.clip(np.floor(np.nan_to_num(pts[:, 0])), 0, w - 1).astype(np.int64)
    rows = np.clip(np.floor(np.nan_to_num(pts[:, 1])), 0, h - 1).astype(np.int64)
    return np.ascontiguousarray(mask[rows, cols], dtype=np.float32)


class PictureModel:
    """Base of a 2D grounding model (module docstring)."""

    name: str = "picture-model"
    inputs = frozenset({"text", "image"})
    is_2d = True

    def predict_mask(self, image: np.ndarray, question: str) -> np.ndarray:
        """(H, W) float32 in [0, 1] for one RGB image (H, W, 3) and one instruction."""
        raise NotImplementedError

    def predict(self, sample_or_points: object, question: str | None = None, *, text: str | None = None,
                image: np.ndarray | None = None, **_ignored: object) -> np.ndarray:
        """``predict(sample, question)``: a 2D sample -> (H*W,) float32 in [0, 1], row-major as its pixels;
        ``predict(points, text=..., image=...)``: (N,), each point's pixel value in ``image``."""
        q = question if question is not None else text
        if not isinstance(q, str) or not q.strip():
            raise AffvizError(f"{self.name} needs an instruction", fix="pass the instruction, e.g. 'Use the knife to "
                                                                     "cut'")
        if isinstance(sample_or_points, Sample):
            return self.predict_mask(sample_picture(sample_or_points, self.name), q).reshape(-1).astype(np.float32)
        if image is None:
            from affviz.models.base import MissingInput

            raise MissingInput(f"{self.name} needs the image the points are pixels of", input="image")
        from affviz.models.image_encoder import as_rgb

        return mask_at(self.predict_mask(as_rgb(image), q), sample_or_points, self.name)
