"""The panes of one browser tab: ground truth, one per model, differences and argmax, in a grid in one scene.

One camera looks at every pane, and each pane orbits about its own object: on every camera update the panes are
laid out again in the camera's image plane, a grid sized to the canvas the control panel leaves free. Each pane is
a frame (``/panes/<key>``) placed along the ray through its cell, far enough that its object's bounding sphere fits
the cell; turned so the camera sees its object exactly as the centre of the view would (the same direction for all
panes: linked rotation). The object keeps its world orientation; only the pane frames move, never the points.
Recolouring assigns ``handle.colors`` (only colours travel); a new object re-adds the points.

A picture (a 2D sample: its points are its pixels, ``(col + 0.5, row + 0.5, 0)``, y down) is drawn the same way:
one square point per pixel, sized so they tile, coloured by its photo blended with the colour map by the value (0
shows the photo), scaled so its longer side spans the cell and seen face-on, upright (the camera looks along +z with
-y up on screen).
"""
from __future__ import annotations

import functools
import re
import threading
import time
import textwrap
from collections import deque
from dataclasses import dataclass

import numpy as np
import viser
import viser.transforms as tf

from affviz.core import colormaps as cm
from affviz.core.sample import Mesh

from affviz.app import layout as lay
from affviz.app.legends import legend_image

MESH_COLOR = (150, 150, 150)
SURFACE_COLOR = (228, 228, 228)   # the opaque surface that hides an object's far side
SHRINK = 0.012       # ... sits this far (object radius 1) inside the points, so the near ones stay in front of it
FOV = float(np.radians(30.0))     # vertical field of view (viser's default is 75°): panes at the edge look like
D_FIT = 10.0         # the camera's distance to its orbit centre at zoom 1 (panes are placed relative to the camera)
ZOOM = (0.3, 6.0)    # the zoom range the wheel may reach
PRESETS = ("front", "side", "top", "fit")


def _q(wxyz) -> tf.SO3:
    return tf.SO3(np.asarray(wxyz, dtype=np.float64))

@dataclass
class Style:
    colormap: str = "grey-red"
    binarize: bool = False
    threshold: float = 0.5
    point_size: float = 0.025
    show_mesh: bool = True
    hide_far_side: bool = False   # thin walls: an opaque surface just inside the points hides what is behind it


@dataclass
class View:
    """What one pane shows: scores in [0, 1], a signed difference, or precomputed colours (argmax)."""

    key: str
    title: str
    values: np.ndarray | None = None
    kind: str = "scores"          # "scores" | "diff" | "colors"
    colors: np.ndarray | None = None
    caption: str = ""
    query: str = ""                    # the question (or image name) that produced this prediction
    image: np.ndarray | None = None    # the interaction image it answered, shown in the pane
    legend: tuple = ()                 # argmax: ((name, rgb), ...)
    scale: str = ""                    # the colour bar's kind when it is not ``kind``'s (a tinted selection: scores)
    draws_object: bool = True          # False: the pane's frame is left empty for another part to draw in (the
    #                                    lifted 3D interaction, affviz.app.hoi_view); it is never picked or marked


def pane_key(name: str) -> str:
    return re.sub(r"[^a-zA-Z0-9_-]+", "_", name)


def centre_radius(points: np.ndarray) -> tuple[np.ndarray, float]:
    """A sphere around the points: about the centroid or the bounding box's centre, whichever is smaller (the
    smaller the sphere, the larger the object in its pane)."""
    pts = np.asarray(points)
    if not len(pts):
        return np.zeros(3), 1.0
    best = None
    for centre in (pts.mean(axis=0, dtype=np.float64),
                   (pts.min(axis=0).astype(np.float64) + pts.max(axis=0).astype(np.float64)) / 2):
        d = pts - centre
        radius = float(np.sqrt(np.einsum("ij,ij->i", d, d).max()))
        if best is None or radius < best[1]:
            best = (centre, radius)
    assert best is not None  # the loop ran
    return best[0], best[1] or 1.0


def picture_centre_radius(points: np.ndarray) -> tuple[np.ndarray, float]:
    """A picture's frame: the centre of its pixel grid and half its longer side, so that seen face-on it spans its
    cell (its corners lie outside the unit sphere, but a flat picture seen face-on is no wider than its side)."""
    pts = np.asarray(points)
    if not len(pts):
        return np.zeros(3), 1.0
    # per column: numpy's min over axis 0 of an (N, 3) array is ~30x slower than over each contiguous column
    cols = [np.ascontiguousarray(pts[:, k]) for k in range(pts.shape[1])]
    lo = np.array([c.min() for c in cols], dtype=np.float64)
    hi = np.array([c.max() for c in cols], dtype=np.float64)
    return (lo + hi) / 2, float(max(hi[0] - lo[0] + 1.0, hi[1] - lo[1] + 1.0)) / 2   # pixel centres: + 1 pixel


def normalise(points: np.ndarray, *, picture: bool = False) -> tuple[np.ndarray, float]:
    """Centre and scale for display (the stored points are never changed): to the unit sphere, or for a picture
    (``picture``: the points are pixels) so its longer side spans [-1, 1]."""
    if picture:
        centre, radius = picture_centre_radius(points)
        return _picture_scaled(points, centre, radius), radius
    centre, radius = centre_radius(points)
    return ((np.asarray(points) - centre) / radius).astype(np.float32), radius


def _picture_scaled(points: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """A picture's pixel centres for display, (points - centre) / radius, computed in float32 (the same wherever
    it is computed: panes and editor agree): a few ms for 640 x 480 where float64 takes ~25."""
    return (np.asarray(points, dtype=np.float32) - centre.astype(np.float32)) / np.float32(radius)


def blend_photo(photo: np.ndarray, colors: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: the photo's pixels mixed with the overlay ``colors`` by ``weight`` (N,) in [0, 1] (0: the
    photo, 1: the colour map)."""
    w = np.clip(np.asarray(weight, dtype=np.float32), 0.0, 1.0)[:, None]
    out = np.asarray(colors, dtype=np.float32) - photo    # photo + (colors - photo) * w, in place: half the passes
    out *= w
    out += photo
    return np.rint(out, out=out).astype(np.uint8)


def _serialised(method):
    """One drawing call at a time per tab: GUI callbacks (viser's thread pool), answers (the tab's worker) and
    camera updates all draw, and interleaved calls would remove or re-add each other's nodes."""
    @functools.wraps(method)
    def run(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    return run


def _wrap(text: str, chars: int, lines: int) -> str:
    """Wrap a title + caption to a cell's width and the lines reserved for it (the end elided)."""
    out = []
    for para in text.split("\n"):
        out += textwrap.wrap(para, chars) or [""]
    if len(out) > lines:
        out = out[:lines]
        out[-1] = out[-1][: max(chars - 1, 1)].rstrip() + "…"
    return "\n".join(out)


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals, turned to point away from the centre on the whole (meshes differ in winding)."""
    tri = v[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    if np.einsum("ij,ij->", n, v - v.mean(axis=0)) < 0:
        n = -n
    return n


def surface(points: np.ndarray, mesh: tuple[np.ndarray, np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """An opaque surface just inside the shown points, to hide an object's far side (thin walls): the object's mesh
    moved inwards along its normals, or, without a mesh, the convex hull of the points shrunk a little."""
    if mesh is not None:
        v, f = mesh[0].astype(np.float64), mesh[1]
        return (v - SHRINK * _vertex_normals(v, f)).astype(np.float32), f
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(points, dtype=np.float64)
    try:
        hull = ConvexHull(pts)
    except (QhullError, ValueError):
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    used = np.unique(hull.simplices)
    remap = np.full(len(pts), -1)
    remap[used] = np.arange(len(used))
    v, f = pts[used], remap[hull.simplices].astype(np.int32)
    c = v.mean(axis=0)
    return (c + (v - c) * (1.0 - SHRINK)).astype(np.float32), f


class Panes:
    def __init__(self, client: viser.ClientHandle, *, up: str = "+z", front: str = "", view_turn: float = 0.0):
        self.client = client
        self.up = up
        self._axis = {"+z": 2, "-z": 2, "+y": 1, "-y": 1, "+x": 0, "-x": 0}.get(up, 2)
        self.front = front            # the way the objects face ("": the usual front for this up axis)
        self.view_turn = float(view_turn)   # degrees the default view turns from the front towards the side
        self._order: list[str] = []
        self._views: dict[str, View] = {}
        self._points: np.ndarray | None = None
        self._frame: tuple[np.ndarray, float] = (np.zeros(3), 1.0)   # the shown object's centre and radius
        self._mesh: tuple[np.ndarray, np.ndarray] | None = None
        self._surface: tuple[np.ndarray, np.ndarray] | None = None
        self._handles: dict[str, dict] = {}
        self._sample_version = 0
        self._drawn_version: dict[str, int] = {}
        self._framed = False
        self._grid: lay.Grid | None = None
        self._zoom = 1.0
        self._pan = np.zeros(2)               # tan units, from the user's right-drags
        self._look_at: np.ndarray | None = None
        self._placed: dict = {}               # per pane key: its frame's pose and its children's offsets
        self._placed_for: tuple | None = None   # (grid, zoom, pan, fov, order) they were placed for
        self._children_stale = False
        self._object_pose: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.latencies: deque[float] = deque(maxlen=2000)  # ms: a camera message's arrival → its pane poses queued
        self._light: viser.AmbientLightHandle | None = None
        self._marked: int | None = None      # the point the readout's cross is on
        self._photo: np.ndarray | None = None   # a picture's (N, 3) uint8 pixels under the overlay; None in 3D
        self._tile = 0.0                      # a picture's pixel pitch in the drawing frame (its points' size)
        self._framed_picture = False          # whether the camera was last framed for a picture
        self._extent = (1.0, 1.0)             # the object's half width and height on screen (lay.grid's extent)
        self._framed_extent = self._extent    # ... when the camera was last framed
        self._lock = threading.RLock()
        client.camera.on_update(self._on_camera)

    # --- object ------------------------------------------------------------------------------------------
    @_serialised
    def set_object(self, points: np.ndarray, mesh: Mesh | None, *, photo: np.ndarray | None = None) -> None:
        """A new object: its points (as stored) and optional mesh, both shown in the same normalised pose. ``photo``:
        the object is a picture, its points its pixels (row-major) and this (H, W, 3) uint8 its RGB image, drawn
        under every pane's colours."""
        if photo is not None:
            photo = np.asarray(photo)[..., :3].reshape(-1, 3).astype(np.uint8)
            assert len(photo) == len(points), "one RGB pixel per point"
            centre, radius = picture_centre_radius(points)
        else:
            centre, radius = centre_radius(points)  # once: this runs on every sample switch (100k points: ~10 ms)
        self._photo = photo
        self._tile = 1.0 / radius if photo is not None else 0.0   # one pixel, in the normalised frame
        extent = (1.0, 1.0)
        if photo is not None and len(points):   # face-on, the picture is its longer side wide (or high)
            span = np.ptp(np.asarray(points, dtype=np.float64)[:, :2], axis=0) + 1.0
            extent = (float(span[0]) / (2 * radius), float(span[1]) / (2 * radius))
        if extent != self._extent:
            self._extent = extent
            self._grid = None   # laid out again for the new shape at the next draw
        self._frame = (centre, radius)
        self._points = (_picture_scaled(points, centre, radius) if photo is not None else
                        ((np.asarray(points) - centre) / radius).astype(np.float32))
        self._mesh = None
        self._surface = None
        if mesh is not None and len(mesh.faces):
            self._mesh = (((np.asarray(mesh.vertices, np.float64) - centre) / radius).astype(np.float32),
                          np.asarray(mesh.faces, np.int32))
        self._sample_version += 1

    def shown(self, points: np.ndarray) -> np.ndarray:
        """Points in the object's coordinates (as stored) → where the panes draw them (the shown object's frame)."""
        centre, radius = self._frame
        return ((np.asarray(points, dtype=np.float64) - centre) / radius).astype(np.float32)

    @_serialised
    def move_object(self, points: np.ndarray, mesh_vertices: np.ndarray | None = None) -> None:
        """The same object posed anew (an articulated part moved): the points (as stored, same count and order) and
        mesh vertices move in every pane, in the frame the object was first shown in (the camera stays); only the
        positions travel. The far-side surface is dropped (the next draw rebuilds it)."""
        assert self._points is not None and len(points) == len(self._points)  # the object shown
        self._points = self.shown(points)
        if mesh_vertices is not None and self._mesh is not None and mesh_vertices.shape == self._mesh[0].shape:
            self._mesh = (self.shown(mesh_vertices), self._mesh[1])
        self._surface = None
        with self.client.atomic():
            for h in self._handles.values():
                if "points" in h:
                    h["points"].points = self._points
                if "mesh" in h and self._mesh is not None:
                    h["mesh"].vertices = self._mesh[0]
                if "surface" in h:
                    h.pop("surface").remove()
                if "marker" in h and self._marked is not None and self._marked < len(self._points):
                    h["marker"].position = self._points[self._marked].astype(np.float64)

    # --- drawing -----------------------------------------------------------------------------------------
    @property
    def picture(self) -> bool:
        """Whether the shown object is a picture (a 2D sample)."""
        return self._photo is not None

    @property
    def photo(self) -> np.ndarray | None:
        """A picture's (N, 3) uint8 pixels under the overlay, row-major; None in 3D."""
        return self._photo

    @property
    def tile(self) -> float:
        """A picture's pixel pitch in the drawing frame (the size its square points are drawn at); 0 in 3D."""
        return self._tile

    def colors_of(self, view: View, style: Style) -> np.ndarray:
        colors = self._overlay_of(view, style)
        photo = self._photo
        if photo is None or len(photo) != len(colors):
            return colors
        # A picture: its photo shows through where the value is 0 (a difference: where it is 0 either way).
        if view.kind == "colors":
            weight = view.values if view.values is not None else np.ones(len(colors), np.float32)
        else:
            assert view.values is not None  # a "scores" or "diff" view carries them
            weight = np.abs(view.values)
            if view.kind == "scores" and style.binarize:
                weight = (view.values >= style.threshold).astype(np.float32)
        return blend_photo(photo, colors, weight)

    @staticmethod
    def _overlay_of(view: View, style: Style) -> np.ndarray:
        if view.kind == "colors":
            assert view.colors is not None  # a "colors" view carries them
            return view.colors
        assert view.values is not None  # a "scores" or "diff" view carries them
        if view.kind == "diff":
            return cm.diverging(view.values)
        if style.binarize:
            return cm.binarized(view.values, style.threshold, style.colormap)
        return cm.colorize(view.values, style.colormap)

    def _legend_of(self, view: View, style: Style) -> np.ndarray:
        return legend_image(view.scale or view.kind, style.colormap, style.binarize, round(float(style.threshold), 3),
                            tuple(view.legend))

    @_serialised
    def show(self, views: list[View], style: Style) -> None:
        """Draw exactly these panes, in this order (removing others); only colours are resent where possible."""
        if self._points is None:
            return
        scene = self.client.scene
        keys = [v.key for v in views]
        if keys != self._order:
            self._order = keys
            self._relayout()
        self._update_placement()
        with self.client.atomic():
            for gone in [k for k in self._handles if k not in keys]:
                self._handles.pop(gone)["cell"].remove()   # its children go with it
                self._drawn_version.pop(gone, None)
                self._views.pop(gone, None)
            for i, view in enumerate(views):
                self._draw_pane(scene, i, view, style)
        self._views = {v.key: v for v in views}
        self._light_surface(style.hide_far_side)
        self.apply_camera()

    def _light_surface(self, on: bool) -> None:
        """Light the opaque surface evenly from everywhere (the default lights leave its far side black, which
        would read as a dark object); only while it is shown, so the panes look as before otherwise."""
        if on and self._light is None:
            self._light = self.client.scene.add_light_ambient("/panes_light", intensity=2.2)
        elif not on and self._light is not None:
            self._light.remove()
            self._light = None

    def _draw_pane(self, scene, i: int, view: View, style: Style) -> None:
        key = view.key
        base = f"/panes/{key}"
        h = self._handles.setdefault(key, {})
        place = self._placed.get(key, {})
        if "cell" not in h:
            h["cell"] = scene.add_frame(base, show_axes=False, position=place.get("position", (0.0, 0.0, 0.0)),
                                        wxyz=place.get("wxyz", (1.0, 0.0, 0.0, 0.0)))
            h["object"] = scene.add_frame(f"{base}/object", show_axes=False, wxyz=place.get("object", (1, 0, 0, 0)))
        if not view.draws_object:   # an empty frame: what is drawn in it is another part's
            for name in ("points", "mesh", "surface", "marker"):
                if name in h:
                    h.pop(name).remove()
            self._drawn_version.pop(key, None)
        colors = self.colors_of(view, style) if view.draws_object else None
        size = self._tile * 1.04 if self._photo is not None else style.point_size   # pixels: tiled, no gaps
        fresh = self._drawn_version.get(key) != self._sample_version or "points" not in h
        if colors is None:   # (nothing of the object to draw)
            pass
        elif fresh:
            for name in ("points", "mesh", "surface", "marker"):
                if name in h:
                    h.pop(name).remove()
            h["points"] = scene.add_point_cloud(
                f"{base}/object/points", self._points, colors, point_size=size,
                point_shape="square" if self._photo is not None else "circle", point_shading="flat",
                precision="float32")
            if self._mesh is not None:
                h["mesh"] = scene.add_mesh_simple(f"{base}/object/mesh", *self._mesh, color=MESH_COLOR,
                                                  opacity=0.35, visible=style.show_mesh and not style.hide_far_side)
            self._drawn_version[key] = self._sample_version
        else:
            h["points"].colors = colors
            h["points"].point_size = size
            if "mesh" in h:
                h["mesh"].visible = style.show_mesh and not style.hide_far_side
        if style.hide_far_side and "surface" not in h and self._photo is None and view.draws_object:
            if self._surface is None:
                assert self._points is not None  # a sample is shown
                self._surface = surface(self._points, self._mesh)
            if len(self._surface[1]):
                h["surface"] = scene.add_mesh_simple(f"{base}/object/surface", *self._surface, color=SURFACE_COLOR,
                                                     flat_shading=False, side="front")
        elif not style.hide_far_side and "surface" in h:
            h.pop("surface").remove()
        # The title, its caption and the question, wrapped to the cell; the scale under the object.
        assert self._grid is not None  # laid out before anything is drawn
        cell = self._grid.cells[i]
        narrow = lay.thumb_px(cell) + 6 if view.image is not None else 0.0   # keep the text clear of the picture
        chars = max(8, int((cell.x1 - cell.x0 - 2 * narrow - 8) / lay.CHAR_PX))
        parts = [view.title] + ([f"“{view.query}”"] if view.query else []) + ([view.caption] if view.caption else [])
        text = _wrap("\n".join(parts), chars, lay.LABEL_LINES)
        if "label" in h:
            h["label"].text = text
        else:
            h["label"] = scene.add_label(f"{base}/label", text, anchor="bottom-center", font_size_mode="scene",
                                         font_scene_height=place.get("line", 0.1),
                                         position=place.get("label", (0.0, 0.0, 0.0)))
        legend = self._legend_of(view, style)
        if h.get("legend_src") is not legend:
            if "legend" in h:
                h.pop("legend").remove()
            h["legend_src"] = legend
            h["legend"] = scene.add_image(f"{base}/legend", legend, *self._image_size("legend", h, place),
                                          format="png", position=place.get("legend", (0.0, 0.0, 0.0)),
                                          wxyz=place.get("flat", (1.0, 0.0, 0.0, 0.0)), cast_shadow=False,
                                          receive_shadow=False)
        if view.image is not None:
            if h.get("thumb_src") is not view.image:
                if "thumb" in h:
                    h.pop("thumb").remove()
                h["thumb_src"] = view.image
                h["thumb"] = scene.add_image(f"{base}/thumb", view.image, *self._image_size("thumb", h, place),
                                             format="jpeg",
                                             position=place.get("thumb", (0.0, 0.0, 0.0)),
                                             wxyz=place.get("flat", (1.0, 0.0, 0.0, 0.0)), cast_shadow=False,
                                             receive_shadow=False)
        elif "thumb" in h:
            h.pop("thumb").remove()
            h.pop("thumb_src", None)

    @staticmethod
    def _image_size(name: str, h: dict, place: dict) -> tuple[float, float]:
        """World width and height of a pane's legend or thumbnail (their pixel size is fixed at zoom 1)."""
        src = h[f"{name}_src"]
        ih, iw = src.shape[:2]
        if name == "legend":
            lh = place.get("legend_size", (0.1, 0.1))[1]
            lh = min(lh, place.get("legend_max_w", np.inf) * ih / iw)
            return lh * iw / ih, lh
        side = place.get("thumb_side", 0.5)
        return (side, side * ih / iw) if iw >= ih else (side * iw / ih, side)

    # --- where the panes go ------------------------------------------------------------------------------
    def _camera_size(self) -> tuple[int, int, float]:
        cam = self.client.camera
        try:
            return int(cam.image_width) or 1600, int(cam.image_height) or 900, float(cam.fov) or FOV
        except Exception:  # noqa: BLE001 — no camera message yet: a typical laptop window
            return 1600, 900, FOV

    def _relayout(self) -> None:
        w, h, _ = self._camera_size()
        self._grid = lay.grid(len(self._order), w, h, extent=self._extent)
        self._placed_for = None

    @property
    def grid(self) -> lay.Grid | None:
        return self._grid

    def _place(self, width: int, height: int, fov: float) -> None:
        """Each pane's pose in the camera's frame for the current grid, zoom and pan (they change only with those)."""
        g = self._grid
        assert g is not None  # laid out first
        k = np.tan(fov / 2) / (height / 2)                   # tan units per pixel
        gc = lay.to_tan(np.array(g.centre), width, height, fov)
        zoom = lambda t: gc + self._zoom * (t - gc) + self._pan  # noqa: E731 — about the grid's centre
        cells = g.cells
        centres = zoom(lay.to_tan(np.array([[c.cx, c.cy] for c in cells]), width, height, fov))
        halves = np.array([c.size / 2 for c in cells]) * k * self._zoom
        if self._photo is not None:   # flat, parallel to the screen: its half side (1) spans the half cell exactly
            z = 1.0 / np.maximum(halves, 1e-9)
            pos = np.concatenate([centres * z[:, None], z[:, None]], axis=1)
        else:
            pos = lay.place(centres, halves)
        turn = lay.turn_towards(pos / np.linalg.norm(pos, axis=1, keepdims=True))
        if self._photo is not None:   # a picture stays parallel to the screen: a rectangle, not a trapezoid
            turn = np.tile([1.0, 0.0, 0.0, 0.0], (len(pos), 1))
        placed = {}
        for i, key in enumerate(self._order):
            c, z, q = cells[i], pos[i, 2], _q(turn[i])
            back = q.inverse()

            # A pixel of the grid (zoom 1) → the pane frame's coordinates, at the object's depth (this pane's).
            def local(px, py, back=back, z=z, i=i):
                t = zoom(lay.to_tan(np.array([px, py]), width, height, fov))
                return tuple(float(v) for v in back @ (np.array([t[0], t[1], 1.0]) * z - pos[i]))

            unit = k * self._zoom * z                         # world units per grid pixel at this pane's depth
            placed[key] = dict(
                cam_position=pos[i], cam_wxyz=turn[i],
                label=local(c.cx, c.label_y - 9), line=0.85 * lay.LINE_PX * unit,
                legend=local(c.cx, c.legend_y), legend_size=(lay.LEGEND_PX * 0.55 * unit, lay.LEGEND_PX * 0.55 * unit),
                legend_max_w=(c.x1 - c.x0 - 8) * unit,   # a long parts legend shrinks to its cell (no overlap)
                thumb=local(c.x1 - lay.thumb_px(c) / 2 - 4, c.label_y - 0.5 * lay.LABEL_LINES * lay.LINE_PX),
                thumb_side=lay.thumb_px(c) * unit,
                flat=tuple(back.wxyz))
        self._placed = placed

    def _on_camera(self, cam) -> None:
        arrived = cam.update_timestamp
        if self.apply_camera():
            self.latencies.append((time.time() - arrived) * 1e3)

    @_serialised
    def apply_camera(self) -> bool:
        """Move every pane frame for the camera as it is now (its orbit, zoom, pan, canvas size): the frames' poses
        only; points and labels stay where they are in their frames. False when there is nothing to place."""
        if self._grid is None or not self._order:
            return False
        cam = self.client.camera
        try:
            p, q_cam = np.asarray(cam.position), _q(cam.wxyz)
        except Exception:  # noqa: BLE001 — no camera message yet
            return False
        self._update_placement()
        moved_children, self._children_stale = self._children_stale, False
        flat_obj = tuple(q_cam.inverse().wxyz)
        with self.client.atomic():
            for key in self._order:
                h, pl = self._handles.get(key), self._placed.get(key)
                if not h or pl is None:
                    continue
                turn = q_cam @ _q(pl["cam_wxyz"])
                h["cell"].position = tuple(p + q_cam.as_matrix() @ pl["cam_position"])
                h["cell"].wxyz = tuple(turn.wxyz)
                # In its turned frame the object is posed as the camera's inverse: the pane's own ray then sees it
                # exactly as the view's centre sees an unturned object (world pose: turn · obj ≈ identity).
                obj = _q(flat_obj)
                h["object"].wxyz = tuple(obj.wxyz)
                self._object_pose[key] = (np.asarray(h["cell"].position, dtype=np.float64),
                                          (turn @ obj).wxyz)
                if moved_children:
                    h["label"].position = pl["label"]
                    h["label"].font_scene_height = pl["line"]
                    for name in ("legend", "thumb"):
                        if name in h:
                            h[name].position = pl[name]
                            h[name].wxyz = pl["flat"]
                            h[name].render_width, h[name].render_height = self._image_size(name, h, pl)
        return True

    def _update_placement(self) -> bool:
        """Follow the camera's zoom (its distance to the orbit centre), pan (the orbit centre's moves) and canvas
        size; True when the panes' offsets changed."""
        cam = self.client.camera
        try:
            p, q_cam, look = np.asarray(cam.position), _q(cam.wxyz), np.asarray(cam.look_at)
        except Exception:  # noqa: BLE001 — no camera message yet
            p, q_cam, look = np.array([0.0, -D_FIT, 0.0]), _q((1.0, 0.0, 0.0, 0.0)), np.zeros(3)
        width, height, fov = self._camera_size()
        if self._grid is None or (width, height) != (self._grid.width, self._grid.height):
            self._relayout()
        dist = float(np.linalg.norm(look - p)) or D_FIT
        if self._look_at is not None and not np.allclose(look, self._look_at):
            # A right-drag moved the orbit centre: move the grid with it on screen.
            moved = (q_cam.inverse() @ (look - self._look_at))[:2]
            self._pan = np.clip(self._pan - moved / dist, -3.0, 3.0)
        self._look_at = look
        zoom = float(np.clip(D_FIT / dist, *ZOOM))
        state = (self._grid, zoom, tuple(self._pan), fov, tuple(self._order))
        if state == self._placed_for:
            return False
        self._zoom = zoom
        self._place(width, height, fov)
        self._placed_for = state
        self._children_stale = True
        return True

    def object_pose(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """Where pane ``key`` shows its object: (position (3,), wxyz (4,)) of the object's frame in the world
        (T_world_object), as last sent; rays and cameras go through it to the object's shown coordinates."""
        with self._lock:
            return self._object_pose.get(key, (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])))

    def object_node(self, key: str) -> str:
        """The scene name of pane ``key``'s object frame: nodes added under it follow the pane."""
        return f"/panes/{key}/object"

    def screen_boxes(self) -> dict[str, tuple[float, float, float, float]]:
        """Each pane's cell on the canvas now, in pixels (x0, y0, x1, y1), zoom and pan applied."""
        with self._lock:
            g = self._grid
            if g is None:
                return {}
            cx, cy = g.centre
            k, (px, py) = self._zoom, self._pan * (g.height / 2) / np.tan(self._camera_size()[2] / 2)
            z = lambda x, c, o: c + k * (x - c) + o  # noqa: E731
            return {key: (z(c.x0, cx, px), z(c.y0, cy, py), z(c.x1, cx, px), z(c.y1, cy, py))
                    for key, c in zip(self._order, g.cells)}

    # --- the camera ---------------------------------------------------------------------------------------
    def world_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """(up, front): the dataset's up and the way its objects face (towards the default view), unit vectors."""
        return self._up_vector(), self._front_vector()

    def _up_vector(self) -> np.ndarray:
        return np.eye(3)[self._axis] * (-1.0 if self.up.startswith("-") else 1.0)

    def _front_vector(self) -> np.ndarray:
        """The way the objects face: the dataset's ``front`` where it is a level axis, else the usual one (-y for
        z-up and x-up, +z for y-up)."""
        axis = {"x": 0, "y": 1, "z": 2}.get(self.front[1:2])
        if self.front[:1] in "+-" and axis is not None and axis != self._axis:
            return np.eye(3)[axis] * (-1.0 if self.front.startswith("-") else 1.0)
        return {0: np.array([0.0, -1.0, 0.0]), 1: np.array([0.0, 0.0, 1.0]), 2: np.array([0.0, -1.0, 0.0])}[self._axis]

    def _view_direction(self, which: str) -> np.ndarray:
        """Where the camera looks from for a preset (unit vector from the object towards the camera)."""
        up = self._up_vector()
        front = self._front_vector()
        side = np.cross(front, up) * -1.0   # the front turned 90 degrees about up
        if which == "front":
            d = front
        elif which == "side":
            d = side
        elif which == "top":
            d = up + 0.02 * front   # not exactly along up: the orbit needs a defined "up on screen"
        else:                        # the default: from the front (turned view_turn towards the side), a little above
            t = np.radians(self.view_turn)
            d = (front if t == 0.0 else np.cos(t) * front + np.sin(t) * side) + 0.36 * up
        return d / np.linalg.norm(d)

    @_serialised
    def view(self, which: str) -> None:
        """A view preset: "front", "side", "top" (seen from there, zoom 1), or "fit" (zoom 1, no pan, same
        direction). The object's orientation never changes; only the camera moves."""
        cam = self.client.camera
        cam.fov = FOV
        picture = self._photo is not None
        look = np.asarray(cam.look_at, dtype=np.float64) if self._framed and not picture else np.zeros(3)
        if picture:   # every preset: face-on and upright (rows go down the screen: -y is up)
            d, up = np.array([0.0, 0.0, -1.0]), np.array([0.0, -1.0, 0.0])
        elif which == "fit" and self._framed:
            d, up = -np.asarray(_q(cam.wxyz).as_matrix()[:, 2]), self._up_vector()
        else:
            d, up = self._view_direction(which), self._up_vector()
        self._framed = True
        self._framed_picture = picture
        self._framed_extent = self._extent
        self._pan = np.zeros(2)
        cam.min_orbit_distance = D_FIT / ZOOM[1]
        cam.max_orbit_distance = D_FIT / ZOOM[0]
        cam.up_direction = np.asarray(up, dtype=np.float64)
        cam.position = tuple(look + D_FIT * d)   # viser moves look_at with position, so set look_at after it
        cam.look_at = tuple(look)
        self._look_at = look
        self.apply_camera()

    def frame_camera(self) -> None:
        """The first time: the default view. Afterwards the camera stays as the user left it (a new sample is
        seen from the same direction); the grid follows the panes on its own. A picture of another shape than the
        last, or the first after a 3D object, is framed face-on; the first 3D object after a picture gets the
        default view again."""
        picture = self._photo is not None
        if (not self._framed or picture != self._framed_picture
                or (picture and self._extent != self._framed_extent)):
            self.view("default")
        else:
            self.apply_camera()

    # --- reading values under the pointer ------------------------------------------------------------------
    def pick(self, origin, direction, *, tolerance: float) -> tuple[str, int] | None:
        """The pane and point a click ray hits first: (key, point index), or None."""
        with self._lock:
            if self._points is None:
                return None
            best = None
            for key in self._order:
                if not self._views.get(key, View(key, "")).draws_object:   # no object there to pick
                    continue
                pos, wxyz = self.object_pose(key)
                r = _q(wxyz).as_matrix()
                o = r.T @ (np.asarray(origin, dtype=np.float64) - pos)
                d = r.T @ np.asarray(direction, dtype=np.float64)
                d /= np.linalg.norm(d)
                rel = self._points - o
                along = rel @ d
                off = np.einsum("ij,ij->i", rel, rel) - along ** 2
                near = np.flatnonzero((off <= tolerance ** 2) & (along > 0))
                if near.size:   # the nearest along the ray; on a flat picture, the pixel under the ray
                    i = int(near[np.argmin(off[near] if self._photo is not None else along[near])])
                    if best is None or along[i] < best[0]:
                        best = (float(along[i]), key, i)
            return None if best is None else (best[1], best[2])

    @_serialised
    def mark(self, index: int | None) -> None:
        """A cross on point ``index`` in every pane (None: remove it); it moves with the point (posing)."""
        self._marked = index
        for key, h in self._handles.items():
            if "marker" in h:
                h.pop("marker").remove()
            if index is not None and self._points is not None and \
                    self._views.get(key, View(key, "")).draws_object:
                h["marker"] = self.client.scene.add_label(
                    f"/panes/{key}/object/marker", "✚", anchor="center-center", font_size_mode="screen",
                    font_screen_scale=1.4, position=self._points[index].astype(np.float64))

    @property
    def order(self) -> list[str]:
        return list(self._order)

    def pane_handles(self, key: str) -> dict:
        return self._handles.get(key, {})
