"""The 3D interaction of one tab: the interaction image lifted into a point cloud (person + object), shown in a pane
beside the object's, with the anchors a model selected in it.

QueryMe (issue 16) reads an interaction image as a 3D scene: the image lifted with its depth
(:func:`affviz.models.lifting.lift`), in which its Adaptive Spatial Attention selects salient anchors. Ask →
"Show the 3D interaction" (under the interaction image; offered only while a 3D object with an interaction image is
shown) makes that scene visible:

- Where: a pane of its own right after the ground truth's (``/panes/hoi``). The panes' grid places it beside the
  object, one cell over — never over the object or another pane, never off the canvas — and it orbits with the others
  (the panes' linked rotation). Its object frame holds no object (:attr:`~affviz.app.panes.View.draws_object` is
  False); this module draws the cloud in it, scaled to the unit sphere (the size every pane shows its object at, so
  both read alike). Its orientation: a cloud lifted with the depth stored beside its image is in that depth's world
  frame, which for the demo's renders is the object's own frame (the renderer stores its camera there) — the scene
  stands as the object does, kept as it is; any other cloud (a depth model's: identity camera pose) is in camera
  coordinates (x right, y down, z forward, OpenCV's), turned so the default view sees it as the photo's camera did,
  image up along the dataset's up (:func:`camera_to_world`).
- What: the cloud in its own colours (at 80%, so that a white object shows on the white page), and the anchors on
  top as larger magenta points. The first ticked model (Ask → Models answering) that offers
  ``interaction(*, image, image_path, seed)`` gives both (its own cloud, which its anchor indices index); with none,
  the cloud alone from ``lift`` (the depth stored beside the dataset's image). The pane's caption, its legend and the
  line under the toggle say which.
- When: lifting and a model's anchors run on the tab's executor, cached per (image, model, seed): toggling, or coming
  back to an image, draws at once. A failure (no depth stored beside the image, an upload and no depth model, a model
  returning something else than the contract) is the pane's caption and the line under the toggle, and a message
  once; the server keeps serving.

Scene nodes: ``/panes/hoi/object/cloud`` and ``/panes/hoi/object/anchors``, replaced when the image or the model
changes and removed while lifting the new one; the pane takes them with it when it goes (the toggle off, a sample
without an interaction image).

Threads: :meth:`HoiView.views` and :meth:`HoiView.draw` run where the tab draws (its draw lock held: viser's callback
threads or the tab's executor); the lifting job runs on the tab's executor and redraws when its image is still the
one shown. The cache is guarded by the view's lock.
"""
from __future__ import annotations

import hashlib
import threading
import traceback
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from affviz.app.panel_host import PanelHost
from affviz.app.panes import View, centre_radius
from affviz.app.text import md_escape
from affviz.core.errors import AffvizError

if TYPE_CHECKING:
    import viser

    from affviz.app.server import App

__all__ = ["HoiHost", "HoiView", "Lifted", "HOI_KEY", "TOGGLE", "camera_to_world", "place_cloud", "prepare"]

HOI_KEY = "hoi"                       # the pane's key: its nodes are /panes/hoi/...
TOGGLE = "Show the 3D interaction"
TITLE = "3D interaction"
ANCHOR_COLOR = (255, 0, 255)          # magenta: on no colour map's path and rare in photos
CLOUD_COLOR = (150, 150, 150)         # the legend's swatch for the cloud alone
CLOUD_SIZE = 0.028                    # world units in the pane's frame (the cloud spans the unit sphere) at
#                                       MAX_POINTS points; a sparser cloud, larger points (up to 1.6x): still a surface
ANCHOR_SIZE = 0.075                   # at least; and 2.2x the cloud's points, so anchors stand out of any cloud
SHADE = 0.8                           # the cloud's colours are drawn at 80%: a white object shows on the white page
MAX_POINTS = 4096                     # lift's default: the cloud QueryMe reads
SEED = 0
CACHE_SIZE = 8                        # (image, model) pairs kept: a few images back and forth stay instant
LIFTING = "lifting the image …"


@dataclass(frozen=True)
class Lifted:
    """A lifted interaction ready to draw: ``points`` (N, 3) float32 in the pane's frame (unit sphere), ``colors``
    (N, 3) uint8, ``anchors`` (M,) indices into them or None, and ``model``: whose cloud and anchors (None: ``lift``
    alone)."""

    points: np.ndarray
    colors: np.ndarray
    anchors: np.ndarray | None
    model: str | None


def camera_to_world(up: np.ndarray, front: np.ndarray) -> np.ndarray:
    """(3, 3) rotation from a photo's camera (x right, y down, z forward) to the panes' world: the camera stands on
    the objects' ``front`` looking back at them, image up along ``up`` (so the default view sees the photo's view)."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    front = np.asarray(front, np.float64) / np.linalg.norm(front)
    right = np.cross(up, front)   # the default view's right on screen
    return np.stack([right, -up, -front], axis=1)


def place_cloud(xyz: np.ndarray, *, up: np.ndarray, front: np.ndarray, camera_frame: bool) -> np.ndarray:
    """The lifted points (N, 3) → the pane's frame: turned when they are in camera coordinates
    (:func:`camera_to_world`), then centred and scaled to the unit sphere, as the panes show every object
    (:func:`~affviz.app.panes.centre_radius`)."""
    turned = np.asarray(xyz, np.float64)
    if camera_frame:
        turned = turned @ camera_to_world(up, front).T
    centre, radius = centre_radius(turned)
    return ((turned - centre) / radius).astype(np.float32)


def prepare(cloud: object, anchors: object, *, who: str, up: np.ndarray, front: np.ndarray,
            camera_frame: bool = False, model: str | None = None) -> Lifted:
    """Check what ``who`` returned — a cloud (N, 6) xyz + rgb in [0, 1] and anchor indices (M,) into it, or None —
    and make it drawable (:func:`place_cloud`); AffvizError naming ``who`` and the problem when it is not that."""
    fix = "interaction() must return (cloud (N, 6) float: xyz + rgb in [0, 1], anchor indices (M,) or None)"
    try:
        arr = np.asarray(cloud, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise AffvizError(f"{who} returned a cloud that is not an array of numbers ({exc})", fix=fix) from exc
    if arr.ndim != 2 or arr.shape[1] != 6 or not len(arr):
        raise AffvizError(f"{who} returned a cloud of shape {arr.shape}, not (N, 6) with N > 0", fix=fix)
    if not np.isfinite(arr).all():
        raise AffvizError(f"{who} returned a cloud with NaN or infinite values", fix=fix)
    rgb = arr[:, 3:]
    if rgb.min() < -1e-3 or rgb.max() > 1 + 1e-3:
        raise AffvizError(f"{who} returned colours in [{rgb.min():.3g}, {rgb.max():.3g}], not in [0, 1]", fix=fix)
    idx = None
    if anchors is not None:
        a = np.asarray(anchors)
        if a.ndim != 1 or not (np.issubdtype(a.dtype, np.integer) or a.size == 0):
            raise AffvizError(f"{who} returned anchors of shape {a.shape} and type {a.dtype}, not (M,) integers",
                              fix=fix)
        idx = a.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(arr)):
            raise AffvizError(f"{who} returned anchor indices in [{idx.min()}, {idx.max()}], outside the cloud's "
                              f"{len(arr)} points", fix=fix)
    colors = np.rint(np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8)
    return Lifted(place_cloud(arr[:, :3], up=up, front=front, camera_frame=camera_frame), colors, idx, model)


class HoiHost(PanelHost, Protocol):
    """What the 3D interaction may read and call on its tab, besides :class:`~affviz.app.panel_host.PanelHost`'s."""

    @property
    def app(self) -> App:
        """The server's shared state: the model slots."""

    def interaction_image(self) -> tuple[np.ndarray | None, Path | None]:
        """The Ask folder's interaction image, (H, W, 3) uint8, and its file in the dataset (None for an upload:
        nothing is stored beside it); (None, None) without one."""

    def active_models(self) -> list[str]:
        """The ticked models (Ask → Models answering), in the app's order."""

    def pane_node(self, key: str) -> str:
        """The scene name of pane ``key``'s object frame."""

    def pane_frame(self, key: str) -> viser.FrameHandle | None:
        """Pane ``key``'s object frame as drawn now; None while the pane is not drawn."""

    def world_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """(up, front): the dataset's up and the way its objects face."""


Key = tuple[str, str, str, int]   # (image digest, its file, model or "", seed)


class HoiView:
    """The toggle, its status line, the pane and its two clouds, and the cache. Created by the tab, which puts the
    widgets in ``folder`` at ``order`` (just under the interaction image), adds :meth:`views` to its panes (after the
    ground truth) and calls :meth:`draw` after drawing them."""

    def __init__(self, host: HoiHost, *, folder, order: float):
        self.host = host
        gui = host.client.gui
        with folder:
            self.toggle = gui.add_checkbox(TOGGLE, False, visible=False, order=order,
                                           hint="the interaction image lifted to 3D (person + object) in a pane "
                                                "beside the object, with the anchors a model selects in it")
            self.status = gui.add_markdown("", visible=False, order=order + 1e-3)
        self.toggle.on_update(host.guarded(lambda _: self.host.redraw()))
        self._lock = threading.Lock()
        self._cache: OrderedDict[Key, Lifted | str] = OrderedDict()   # a failure is its message
        self._pending: set[Key] = set()
        self._told: set[Key] = set()          # failures already said in a message
        self._digest: tuple[np.ndarray, str] | None = None   # (the image array, its digest): hashed once per image
        self._frame: object = None            # the pane frame our nodes hang under
        self._drawn: Key | None = None
        self._shown: tuple[Key, Lifted | str | None] | None = None   # what the last views() put in the pane
        self._nodes: dict[str, viser.PointCloudHandle] = {}
        self.computed = 0                     # lifting jobs run (the tests count them: cached means none)

    # --- what is asked -----------------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return bool(self.toggle.value) and bool(self.toggle.visible)

    def image_shown(self) -> None:
        """The interaction image (or the sample) changed: the toggle is offered only with an image on a 3D object;
        a pane that is on follows. Runs where the Ask folder loads the image (viser's callback threads, the tab's
        executor)."""
        image, _ = self.host.interaction_image()
        sample = self.host.sample
        offer = image is not None and sample is not None and not sample.is_image
        if self.toggle.visible != offer:
            self.toggle.visible = offer
        if not offer:
            self.status.visible = False
        if self.toggle.value:
            self.host.redraw()

    def _model(self) -> str | None:
        """The first ticked model that shows the interaction it reads (loaded, without error)."""
        for name in self.host.active_models():
            slot = self.host.app.models.get(name)
            if slot is not None and slot.loaded and slot.error is None and slot.offers_interaction:
                return name
        return None

    def _key(self) -> tuple[Key, np.ndarray, Path | None, str | None] | None:
        """What the pane should show now: (cache key, image, its file, model); None when it should not show."""
        if not self.enabled:
            return None
        image, path = self.host.interaction_image()
        if image is None:
            return None
        if self._digest is None or self._digest[0] is not image:
            data = np.ascontiguousarray(image)
            self._digest = (image, hashlib.blake2b(data.tobytes() + str(data.shape).encode(),
                                                   digest_size=16).hexdigest())
        model = self._model()
        return (self._digest[1], str(path or ""), model or "", SEED), image, path, model

    def cached(self, key: Key) -> Lifted | str | None:
        with self._lock:
            return self._cache.get(key)

    # --- the pane ------------------------------------------------------------------------------------------
    def views(self) -> list[View]:
        """The pane, when on: its caption says what it shows (or why not); a lifting not yet asked starts here."""
        want = self._key()
        self._shown = None
        if want is None:
            self.status.visible = False
            return []
        key, image, path, model = want
        got = self.cached(key)
        self._shown = (key, got)   # draw() draws this, even if the lifting ends in between (the caption agrees)
        legend: tuple[tuple[str, tuple[int, int, int]], ...]
        if got is None:
            self._start(key, image, path, model)
            caption, legend = LIFTING, ()
        elif isinstance(got, str):
            caption, legend = f"⚠ {got}", ()
        elif got.anchors is not None:
            caption = f"anchors: {got.model} · {len(got.anchors)} of {len(got.points)} points"
            legend = ((f"anchors ({got.model})", ANCHOR_COLOR),)
        else:
            caption = (f"{len(got.points)} points lifted from depth · "
                       + (f"{got.model} selects no anchors" if got.model else "no ticked model selects anchors"))
            legend = (("lifted image", CLOUD_COLOR),)
        self.status.content = md_escape(caption)
        self.status.visible = True
        return [View(HOI_KEY, TITLE, kind="colors", caption=caption, legend=legend, draws_object=False)]

    def draw(self) -> None:
        """Put the clouds :meth:`views` captioned in the pane's frame (after the panes are drawn; the tab's draw lock
        held): nothing is resent while they are drawn already; those of another image or model are replaced."""
        frame = self.host.pane_frame(HOI_KEY)
        if frame is not self._frame:   # the pane went (or came anew): our nodes went with its frame
            self._nodes, self._drawn, self._frame = {}, None, frame
        if frame is None:
            return
        key, got = self._shown if self._shown is not None else (None, None)
        if key is not None and self._drawn == key and isinstance(got, Lifted):
            return
        self._remove()
        if not isinstance(got, Lifted):   # lifting, or failed: the caption says so
            return
        scene, node = self.host.client.scene, self.host.pane_node(HOI_KEY)
        shaded = np.rint(got.colors * SHADE).astype(np.uint8)
        size = CLOUD_SIZE * float(np.clip(np.sqrt(MAX_POINTS / len(got.points)), 1.0, 1.6))
        self._nodes["cloud"] = scene.add_point_cloud(f"{node}/cloud", got.points, shaded, point_size=size,
                                                     point_shape="circle", point_shading="flat", precision="float32")
        if got.anchors is not None and len(got.anchors):
            pts = got.points[got.anchors]
            self._nodes["anchors"] = scene.add_point_cloud(
                f"{node}/anchors", pts, np.tile(np.array(ANCHOR_COLOR, np.uint8), (len(pts), 1)),
                point_size=max(ANCHOR_SIZE, 2.2 * size), point_shape="circle", point_shading="flat",
                precision="float32")
        self._drawn = key

    def _remove(self) -> None:
        for h in self._nodes.values():
            h.remove()
        self._nodes, self._drawn = {}, None

    @property
    def nodes(self) -> dict[str, viser.PointCloudHandle]:
        """The clouds drawn now: "cloud" and, with anchors, "anchors"."""
        return dict(self._nodes)

    # --- lifting -------------------------------------------------------------------------------------------
    def _start(self, key: Key, image: np.ndarray, path: Path | None, model: str | None) -> None:
        with self._lock:
            if key in self._pending or key in self._cache:
                return
            self._pending.add(key)
        self.host.executor.submit(self._lift, key, image, path, model)

    def _lift(self, key: Key, image: np.ndarray, path: Path | None, model: str | None) -> None:
        """Runs on the tab's executor: lift the image (the model's way, or ``lift``'s), keep the result or the
        failure's message, and redraw when the image is still the one asked."""
        up, front = self.host.world_axes()
        result: Lifted | str
        try:
            from affviz.models.lifting import depth_path, lift

            self.computed += 1
            # With the depth stored beside the image, the cloud is in that depth's world (the demo: the object's
            # frame); else in the camera's (a depth model's)
            camera_frame = path is None or not depth_path(path).is_file()
            if model is not None:
                cloud, anchors = self.host.app.models[model].interaction(image, image_path=path, seed=SEED)
                result = prepare(cloud, anchors, who=f"model {model!r}", up=up, front=front,
                                 camera_frame=camera_frame, model=model)
            else:
                result = prepare(lift(image, image_path=path, max_points=MAX_POINTS, seed=SEED), None, who="lift",
                                 up=up, front=front, camera_frame=camera_frame)
        except AffvizError as exc:
            result = self.host.app.public(exc)
        except Exception as exc:  # noqa: BLE001 — a bug in a model or in lifting: said, and the server keeps serving
            traceback.print_exc()
            result = self.host.app.public(f"{type(exc).__name__}: {exc}")
        with self._lock:
            self._cache[key] = result
            self._cache.move_to_end(key)
            while len(self._cache) > CACHE_SIZE:
                self._cache.popitem(last=False)
            self._pending.discard(key)
            tell = isinstance(result, str) and key not in self._told
            if tell:
                self._told.add(key)
        if tell:
            self.host.notify("Cannot show the 3D interaction", str(result), error=True)
        want = self._key()
        if want is not None and want[0] == key:
            self.host.redraw()
