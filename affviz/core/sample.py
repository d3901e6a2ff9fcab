"""The data model shared by every format: samples, interaction images, meshes and evaluation tasks."""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

Box = tuple[float, float, float, float]  # x1, y1, x2, y2 in the image's own pixels


@dataclass
class Mesh:
    """A triangle mesh kept for display. ``vertices`` (V, 3) float32, ``faces`` (F, 3) int."""

    vertices: np.ndarray
    faces: np.ndarray
    path: Path | None = None


@dataclass
class InteractionImage:
    """An image of a person (or hand) interacting with an object, with optional subject/object boxes."""

    path: Path
    affordance: str                      # canonical name
    object_class: str | None = None
    subject_box: Box | None = None
    object_box: Box | None = None
    box_file: Path | None = None
    meta: dict[str, Any] = field(default_factory=dict)


@functools.lru_cache(maxsize=8)
def _pixel_points(height: int, width: int) -> np.ndarray:
    grid = np.zeros((height, width, 3), np.float32)
    grid[..., 0] = np.arange(width, dtype=np.float32)[None, :] + 0.5
    grid[..., 1] = np.arange(height, dtype=np.float32)[:, None] + 0.5
    pts = grid.reshape(-1, 3)
    pts.setflags(write=False)
    return pts


@dataclass
class ImageGrid:
    """The picture a 2D sample is (UMD, IIT-AFF): its points are the pixels, row-major, so label index
    ``row * width + col`` is pixel (row, col), and every tool that works on points (panes, metrics, the editor, the
    journal) works on images unchanged. ``path``: the RGB file; ``depth``: a depth image beside it, if any."""

    path: Path
    height: int
    width: int
    depth: Path | None = None

    @property
    def num_pixels(self) -> int:
        return self.height * self.width

    def points(self) -> np.ndarray:
        """(H*W, 3) float32 pixel centres ``(col + 0.5, row + 0.5, 0)``: x right, y down, in pixels. Read-only and
        shared between the images of one size (a dataset's are mostly one size)."""
        return _pixel_points(self.height, self.width)

    def as_mask(self, values: np.ndarray) -> np.ndarray:
        """A per-pixel label array (H*W,) as the (H, W) mask it is."""
        return np.asarray(values).reshape(self.height, self.width)

    def read_rgb(self) -> np.ndarray:
        """The picture, (H, W, 3) uint8, checked against the grid's size: FormatError naming the file when it is not
        an image (or too large, :func:`affviz.core.images.read_image`) or not ``width x height`` pixels."""
        from affviz.core.errors import FormatError
        from affviz.core.images import read_image

        rgb = read_image(self.path)
        if rgb.shape[:2] != (self.height, self.width):
            raise FormatError(f"the image is {rgb.shape[1]} x {rgb.shape[0]} pixels, its labels {self.width} x "
                              f"{self.height}", file=self.path, fix="the mask must have one value per pixel")
        return rgb


@dataclass
class Sample:
    """One object (or one image: ``grid`` set): points as stored, soft per-point labels per canonical affordance,
    questions, images.

    ``points`` (N, 3) float32, never normalised. ``labels[aff]`` (N,) float32 in [0, 1]. A 2D sample's points are
    its pixels (:class:`ImageGrid`), N = H * W, and its questions are the instructions given for it.
    """

    id: str
    object_class: str
    split: str
    points: np.ndarray
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    questions: dict[str, list[str]] = field(default_factory=dict)
    images: list[InteractionImage] = field(default_factory=list)
    mesh: Mesh | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    grid: ImageGrid | None = None

    @property
    def is_image(self) -> bool:
        return self.grid is not None

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def labelled_affordances(self, threshold: float = 0.5) -> list[str]:
        """Affordances with at least one point at or above ``threshold`` (the field binarises at 0.5)."""
        return [a for a, v in self.labels.items() if np.any(v >= threshold)]


@dataclass(frozen=True)
class Task:
    """A unit the field evaluates on: (sample, affordance, query). The query is a question, an image, or both.

    ``id`` is stable across runs and names the task in prediction folders.
    """

    id: str
    sample_id: str
    affordance: str
    split: str
    question: str | None = None
    image: InteractionImage | None = None
    knowledge: dict[str, Any] | None = None   # PIADv2: {"human": [3 phrases], "object": sentence}
