"""Interaction images for the demo dataset: a small numpy + PIL software renderer.

``render_interaction(vertices, faces, contact, affordance, *, view, size=224, seed=0)`` returns
``(image, subject_box, object_box)``: an RGB ``size`` x ``size`` picture of a person (or a hand) using the object at
the affordance region, the box around the drawn agent (the "subject", the part that is visible) and the box around the
object's pixels, both ``(x1, y1, x2, y2)`` in pixels of the returned image (``x2``/``y2`` exclusive, floats).

``with_depth=True`` adds a fourth value: the picture's depth (z-depth of the object, props and agent per output
pixel, 0 elsewhere) with the camera's intrinsics ``K`` and ``cam_to_world`` in the frame of the given ``vertices``
(undoing any re-posing of the object), which the demo stores beside each image to lift it to 3D
(:mod:`affviz.models.lifting`); the picture itself is the same.

Coordinates are metres, z up, real-world scale; ``contact`` holds the points whose label for ``affordance`` is
>= 0.5. Everything is deterministic for the same inputs (seeded ``numpy.random.Generator``s, no global state).

How a picture is made
---------------------
* **Renderer**: perspective camera (30 degree field of view, framed on the object plus the agent's hand/body), a
  z-buffered scanline rasteriser vectorised over the pixel spans of chunks of triangles, smooth crease-angle normals
  (winding-agnostic), two-sided Lambert + ambient light, drawn at 2x and box-filtered down (anti-aliasing). The agent
  is a set of shaded capsules/spheres (rounded limbs, phalanges, head) rasterised into the same depth buffer, so the
  object hides the fingers that go behind a handle and the agent hides the object where it is in front; it gets a
  dark outline (silhouette and depth jumps between its parts). Background: a floor plane under the object with a soft
  contact shadow, fading into a wall gradient, or a studio gradient for head-and-shoulders pictures. The object is a
  neutral grey/beige; object, wall, floor, light direction, skin tone, clothes and handedness vary with ``seed``.
* **Viewpoint**: ``view`` indexes a short list of diverse good viewpoints (azimuth x elevation; the ranges depend on
  the affordance, e.g. 3/4 front views of a chair for ``sit``, high views into a vessel for ``contain``), ranked by
  how much of the contact region passes a depth test from there (coarse cells covered + spread of the projected
  visible contact points; for grips also how far the region sticks out beside the object, so a mug handle is seen in
  profile). Hand placements are then scored against the same depth map: fingers and palm visible, forearm clear of
  the object and not pointing at the camera, reaching toward the nearest image border, not covering the object.
* **Cues** (what is drawn at the contact region; the object may be re-posed for the action):
  - ``grasp``/``wrap_grasp``/``lift``/``move``/``hold`` and handle ``open``/``pull``: a hand closes around the region
    (fingers fitted joint by joint to hug the part, curling behind it where they are hidden by it; thumb closing over
    them on thin bars), a forearm in a sleeve reaching in from the image border. The grip axis is the direction the
    surface normals around the chosen spot are perpendicular to (handle bars, necks, legs, lid edges), or the
    vertical axis when the region goes all round the object as a tube (bodies of mugs, bottles, vases: then the palm
    is behind and the fingers cross the front; wider than 15 cm: two hands, one on each side). ``pull``/``open``
    hook the fingers behind the most protruding part (the handle) with the palm on its outer side; ``lift`` comes
    from above and raises the object off the floor; a small cap/lid on top (bottles, kettles) gets a twisting grip
    plus a second hand holding the body.
  - ``press``: a pointing index finger touching the region, the other fingers curled. ``push`` (and ``support`` on
    tables/tops): a flat palm on it.
  - objects taller than 1.3 m (doors): a whole standing person beside the action point, using the arm nearer to it,
    seen from the side the arm is on (hook on the handle, palm on the panel, finger on a button).
  - ``cut``/``stab``: the label is on the blade, so the knife is stood on its edge (tip down for ``stab``) on a
    cutting board and the blade sinks into a loaf/carrot/cucumber (``cut``) or an apple (``stab``); the hand holds
    the handle end (the end away from the labelled part), and is the subject box. ``beat``: the hand on the handle
    end, and a ball against a flat striking face (rackets) or a nail in a wooden block under a compact head
    (hammers, which are laid horizontal, head down).
  - ``pour``: vessels are tilted toward the region (spout off the axis ~40 degrees, open rims ~62, small mouths such
    as a bottle's ~105), a liquid stream falls from the region's lowest point into a cup (which does not count as
    object or subject); the hand holds the handle (the outermost body point opposite the spout, when it sticks out)
    or the body. Fixed or tall things (faucets, showers) stay put: water falls from the spout's far end onto a cupped
    hand.
  - ``contain``: open vessels get liquid (small ones, also held by a hand from behind), fruit (bowls) or paper balls
    plus a ball being dropped in by a hand (bins, big vases); small closed ones (bottles, kettles) are held; other
    closed things (bags, suitcases) get a ball pushed in at the top by a hand.
  - ``sit``: a seated person (thick rounded limbs, head with hair, eyes, nose, ears) on the seat, facing away from
    the backrest, scaled to the seat height (children's chairs); ``support`` on a chair's back: the same person
    leaning back into it; a large horizontal region below 0.65 m (a bed): lying on it; otherwise a flat palm.
  - ``wear``: a head with face, neck and shoulders under the hat, the crown's lower edge at the forehead, facing the
    visor if there is one; objects with no closed crown over the middle (headphones lying flat), and ``listen``
    (two opposite contact clusters), are re-posed so the two ends sit on the ears.
  - ``display``: a head and shoulders facing the screen at a viewing distance that grows with the screen size, seen
    from behind-and-beside it.
  - anything else: a grip if the region is small, a flat palm if it is large.

Known limits: the agent is stylised (no clothes folds, no facial expressions); hands are real-sized, so they dwarf
espresso cups; a cavity behind a closed door (``contain`` of an oven) gets a hand holding a ball up beside it.
``render_debug`` returns the same picture with its masks, background layer and camera (for tests and tuning).
``render_object`` draws the object alone as staged for the same picture, with the triangle and barycentric point
each anti-aliasing sample shows (the demo's 2D set, ``affviz.demo.build2d``, turns them into part masks).

Modules
-------
``scene`` (what a planner builds), ``planners`` (the table: affordance -> planner), the planners by what they
stage: ``hand_actions`` (grips, caps, pressing, a flat palm, a person at a door), ``body_actions`` (sitting,
leaning back, lying), ``head_actions`` (hats, headphones, screens), ``tool_actions`` (knives, hammers, rackets),
``vessel_actions`` (pouring, containing); what they use: ``viewpoint`` (choosing the view), ``placement`` (where a
hand acts and how it is placed), ``hand`` and ``person`` (the agent's capsules); drawing: ``compose`` (framing,
background, shading, outlines), ``raster`` (triangles, capsules, splats), ``camera``, ``meshes``, ``look`` (the
seeded colours), ``geometry``.
"""
from __future__ import annotations

import zlib

import numpy as np

from .compose import compose, coverage_box
from .geometry import UP
from .look import Look
from .meshes import Mesh
from .planners import planner_for
from .scene import Scene

__all__ = ["render_interaction", "render_debug", "render_object"]


def _scene(vertices, faces, contact, affordance, view, seed):
    V = np.asarray(vertices, np.float64).reshape(-1, 3)
    F = np.asarray(faces, np.int64).reshape(-1, 3)
    P = np.asarray(contact, np.float64).reshape(-1, 3)
    if len(V) == 0 or len(F) == 0:
        raise ValueError("render_interaction needs a non-empty mesh")
    mesh = Mesh(V, F)
    if len(P) == 0:      # nothing labelled: act at the point nearest the top centre
        P = mesh.samples[np.argsort(np.linalg.norm(mesh.samples - (mesh.centre + UP * mesh.height / 2), axis=1))[:16]]
    # the look depends on the seed only; the staging also on the view and the affordance
    look = Look.draw(np.random.default_rng([int(seed) & 0xFFFFFFFF, 11]))
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(view) & 0xFFFFFFFF,
                                 zlib.crc32(str(affordance).encode())])
    return Scene(mesh, P, str(affordance), rng, look, int(view))


def _rigid_fit(source, target):
    """(R, t) with target ~ source @ R.T + t (least squares; the planners move the object rigidly)."""
    cs, ct = source.mean(0), target.mean(0)
    u, _, vt = np.linalg.svd((source - cs).T @ (target - ct))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    R = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return R, ct - R @ cs


def _camera_in_object_frame(cam, vertices, scene_vertices):
    """OpenCV-style intrinsics ``K`` (pixel (u, v) = (column, row) has its centre at (u, v); x right, y down,
    z forward) and the 4x4 camera-to-world matrix, world being the frame of the given ``vertices`` (the object as
    stored), not the frame the planner may have re-posed it into."""
    K = np.array([[cam.focal, 0, cam.cx - 0.5], [0, cam.focal, cam.cy - 0.5], [0, 0, 1]])
    to_scene = np.eye(4)
    to_scene[:3, :3] = (np.diag([1.0, -1.0, 1.0]) @ cam.rotation).T   # camera (right, down, forward) -> scene
    to_scene[:3, 3] = cam.eye
    R, t = _rigid_fit(np.asarray(vertices, np.float64).reshape(-1, 3), scene_vertices)
    scene_to_object = np.eye(4)
    scene_to_object[:3, :3], scene_to_object[:3, 3] = R.T, -R.T @ t
    return K, scene_to_object @ to_scene


def render_debug(vertices, faces, contact, affordance, *, view, size=224, seed=0, agent=True, depth=False):
    """Like :func:`render_interaction` but returns a dict with the image, boxes, coverage masks ``obj_cov`` /
    ``agent_cov`` (fraction of each output pixel), the ``background`` layer, the camera and the projected contact
    points ``contact_px`` of the (possibly re-posed) object. ``agent=False`` draws the same scene without the agent.
    ``depth``: also ``depth`` ((size, size) float32 z-depth in metres, 0 = nothing drawn there), ``K`` and
    ``cam_to_world`` (see :func:`_camera_in_object_frame`), the camera in the frame of the given ``vertices``."""
    scene = _scene(vertices, faces, contact, affordance, view, seed)
    planner_for(scene.affordance)(scene)
    if not agent:
        scene.capsules.rows = [c for c in scene.capsules.rows if not c.agent]
    res = compose(scene, size, layers=True, depth=depth)
    if depth:
        res["K"], res["cam_to_world"] = _camera_in_object_frame(res["cam"], vertices, scene.mesh.vertices)
    res["object_box"] = coverage_box(res["obj_cov"]) or (0.0, 0.0, float(size), float(size))
    sb = coverage_box(res["agent_cov"])
    if sb is None:     # no agent drawn: the box of the contact points
        px = res["cam"].pixels(scene.contact)
        sb = (float(np.clip(px[:, 0].min(), 0, size)), float(np.clip(px[:, 1].min(), 0, size)),
              float(np.clip(px[:, 0].max() + 1, 0, size)), float(np.clip(px[:, 1].max() + 1, 0, size)))
    res["subject_box"] = sb
    res["contact_px"] = res["cam"].pixels(scene.contact)
    res["contact_visible"] = (scene.visible(scene.contact) if scene.view_camera is not None
                              else np.ones(len(scene.contact), bool))
    return res


def render_object(vertices, faces, contact, affordance, *, view, size=224, seed=0):
    """The object alone, staged and seen as in :func:`render_interaction` (same viewpoint, pose, look and floor)
    but without the agent or props, framed on the object; for 2D part masks. Returns a dict with ``image`` (PIL
    RGB), ``obj_cov`` and, per 2x sample (``(2 size, 2 size)``, the anti-aliasing grid: output pixel (r, c) is
    samples [2r:2r+2, 2c:2c+2]), ``sample_corners`` (the indices into ``vertices`` of the object triangle the
    sample shows, -1 where it shows no object) and ``sample_bary`` (the hit point's barycentrics in it), so the
    hit point is ``bary @ vertices[corners]`` in the frame of the given ``vertices`` even when the object was
    re-posed for the action."""
    scene = _scene(vertices, faces, contact, affordance, view, seed)
    planner_for(scene.affordance)(scene)
    scene.capsules.rows = []
    scene.props = []
    scene.frame_points = []
    res = compose(scene, size, surface=True)
    face = res.pop("sample_face")
    corners = np.where((face >= 0)[..., None], scene.mesh.faces[np.maximum(face, 0)], -1)
    return {"image": res["image"].convert("RGB"), "obj_cov": res["obj_cov"], "sample_corners": corners,
            "sample_bary": res.pop("sample_bary")}


def render_interaction(vertices, faces, contact, affordance: str, *, view: int, size: int = 224, seed: int = 0,
                       with_depth: bool = False):
    """Render an interaction image; returns ``(PIL RGB image, subject_box, object_box)`` (see the module doc).

    ``with_depth``: ``(image, subject_box, object_box, depth)`` with ``depth`` a dict of ``depth`` ((size, size)
    float32 z-depth in metres, 0 = nothing drawn), ``K`` (3, 3) and ``cam_to_world`` (4, 4) in the frame of the
    given ``vertices``; the image is the same as without it."""
    r = render_debug(vertices, faces, contact, affordance, view=view, size=size, seed=seed, depth=with_depth)
    out = r["image"].convert("RGB"), r["subject_box"], r["object_box"]
    if with_depth:
        return (*out, {"depth": r["depth"], "K": r["K"], "cam_to_world": r["cam_to_world"]})
    return out
