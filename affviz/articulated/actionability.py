"""Ground-truth actionability from recorded trials: a soft per-point label in [0, 1] per primitive (issue 13, #3).

Where2Act defines a point's actionability as the expected success of the actions its proposal network would try
there. A ground truth cannot use a network, so this is the expected success of the actions the *recording recipe*
tries (affviz.articulated.record: random joint state, random direction on the hemisphere facing the surface, random
up), estimated from the recorded trials near the point:

    a(p) = sum_i w_i * success_i / (sum_i w_i + PRIOR),    w_i = exp(-|p - x_i|^2 / (2 sigma^2)) for |p - x_i| < radius

over the *valid* trials i (Where2Act discards trials whose gripper starts inside the object: they say nothing about
the action) on the same moving part, with ``sigma = radius / 2`` and ``PRIOR`` = 1 pseudo-trial that failed, so a
point with little evidence stays near 0 (most random actions fail: Where2Act reports ~1% for pulling). Distances are
measured in the moving part's own frame (the child link of the joint that moves it), so trials at any joint state
count: the drawer's handle is the same handle, open or closed — the label is marginal over the recipe's joint
states. Points on parts no joint moves are 0 (nothing there can succeed, by the success rule), as are points with no
trial within ``radius``.

``write_actionability`` stores the label beside the object, atomically, with the points it refers to:
``D/<object_id>/actionability/<primitive>.npz`` holding ``points`` (N, 3) float32, ``links`` (N,) str, ``values``
(N,) float32, ``joint_names`` / ``qpos`` (the joint state of the points), ``radius`` and ``trials`` (valid trials
used). ``read_actionability`` reads it back; ``stored_labels`` reads every primitive's (the channels a viewer
shows, named ``pulling``, ``pushing`` ...). numpy and scipy only: no physics.
"""
from __future__ import annotations

import io
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from affviz.articulated.dataset import ArticulatedDataset, driving_joint
from affviz.core.errors import AffvizError, FormatError
from affviz.store.atomic import replace_file

__all__ = ["PRIOR", "RADIUS", "ActionabilityMap", "actionability", "read_actionability", "stored_labels",
           "write_actionability"]

RADIUS = 0.05      # metres: about a gripper finger's width on each side of the point
PRIOR = 1.0


@dataclass(frozen=True)
class ActionabilityMap:
    """A stored label: ``values[i]`` is the actionability of ``points[i]`` (on link ``links[i]``) at ``qpos``."""

    primitive: str
    points: np.ndarray
    links: np.ndarray
    values: np.ndarray
    qpos: dict[str, float]
    radius: float
    trials: int
    path: Path


def actionability(dataset: ArticulatedDataset, object_id: str, primitive: str, points: ArrayLike, *,
                  links: ArrayLike | None = None, qpos: Mapping[str, float] | None = None, radius: float = RADIUS,
                  prior: float = PRIOR) -> np.ndarray:
    """The per-point actionability (module docstring) of ``points`` (N, 3), object frame, at joint state ``qpos``
    (joint name → value; missing joints at 0, as ``link_poses``), from the recorded ``primitive`` trials. ``links``
    (N,): each point's link (default: the link of the nearest surface point). Returns (N,) float32 in [0, 1].
    Raises ``AffvizError`` naming the file when nothing is recorded."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    obj = dataset.object(object_id)
    path = dataset.interactions_file(object_id, primitive)
    records = [r for r in dataset.records(object_id, primitive) if r.get("valid")]
    if not records:
        raise AffvizError(f"no valid {primitive} trial is recorded for object {object_id}", file=path,
                          fix=f"run `affviz simulate {dataset.folder} --primitive {primitive}` first")
    names = _links_of(dataset, object_id, pts, qpos) if links is None else np.asarray(links).astype(str)
    if names.shape != (len(pts),):
        raise AffvizError(f"links has shape {names.shape}, expected ({len(pts)},): one link name per point")

    from scipy.spatial import cKDTree

    # Trials and query points in the frame of the part that moves them: part -> (local points, successes).
    trials: dict[str, tuple[list[np.ndarray], list[float]]] = {}
    for i, r in enumerate(records):
        try:
            j = driving_joint(obj, r["target_link"])
            state = dict(zip(r["joint_names"], r["qpos_before"]))
            pose = obj.link_poses(state)[j.child] if j is not None else None
            point = np.asarray(r["point"], float)
        except (KeyError, TypeError, ValueError) as exc:
            raise FormatError(f"a record does not fit object {object_id}: {exc}", file=path,
                              entry=f"valid record {i}") from exc
        if j is None or pose is None:
            continue
        local = np.linalg.inv(pose) @ np.append(point, 1.0)
        trials.setdefault(j.child, ([], []))[0].append(local[:3])
        trials[j.child][1].append(1.0 if r["success"] else 0.0)

    out = np.zeros(len(pts))
    poses = obj.link_poses(qpos)
    part_of = {lk.name: (j.child if (j := driving_joint(obj, lk.name)) is not None else None) for lk in obj.links}
    unknown = sorted(set(names) - set(part_of))
    if unknown:
        raise AffvizError(f"links names {unknown[0]!r}, not a link of object {object_id}")
    part = np.array([part_of[n] or "" for n in names])
    sigma2 = (radius / 2) ** 2
    for child, (xs, ss) in trials.items():
        mine = np.flatnonzero(part == child)
        if not len(mine):
            continue
        inv = np.linalg.inv(poses[child])
        local = pts[mine] @ inv[:3, :3].T + inv[:3, 3]
        at, success = np.asarray(xs), np.asarray(ss)
        for k, near in enumerate(cKDTree(at).query_ball_point(local, r=radius)):
            if near:
                w = np.exp(-np.sum((at[near] - local[k]) ** 2, axis=1) / (2 * sigma2))
                out[mine[k]] = float(w @ success[near]) / (float(w.sum()) + prior)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def _links_of(dataset: ArticulatedDataset, object_id: str, pts: np.ndarray,
              qpos: Mapping[str, float] | None) -> np.ndarray:
    from scipy.spatial import cKDTree

    s = dataset.link_meshes(object_id).sample(qpos, 20000, seed=0)
    return s.links[cKDTree(s.points).query(pts)[1]]


def write_actionability(dataset: ArticulatedDataset, object_id: str, primitive: str, *, n: int = 10000,
                        seed: int = 0, qpos: Mapping[str, float] | None = None,
                        radius: float = RADIUS) -> ActionabilityMap:
    """Sample ``n`` surface points at ``qpos`` (``ArticulatedDataset.surface``), label them and write the label to
    ``D/<object_id>/actionability/<primitive>.npz`` atomically (a crash leaves the old file or the new one)."""
    obj = dataset.object(object_id)
    state = {j.name: float((qpos or {}).get(j.name, 0.0)) for j in obj.movable_joints}
    points, links = dataset.surface(object_id, state, n=n, seed=seed)
    values = actionability(dataset, object_id, primitive, points, links=links, qpos=state, radius=radius)
    used = sum(1 for r in dataset.records(object_id, primitive) if r.get("valid"))
    path = dataset.actionability_file(object_id, primitive)
    buf = io.BytesIO()
    np.savez_compressed(buf, points=points, links=links.astype(str), values=values,
             joint_names=np.array(list(state), dtype=str), qpos=np.array(list(state.values()), dtype=np.float64),
             radius=np.float64(radius), trials=np.int64(used))
    path.parent.mkdir(parents=True, exist_ok=True)
    replace_file(path, lambda f: f.write(buf.getvalue()))
    return ActionabilityMap(primitive, points, links, values, state, radius, used, path)


def read_actionability(dataset: ArticulatedDataset, object_id: str, primitive: str) -> ActionabilityMap:
    """The label ``write_actionability`` stored. Raises ``FormatError`` naming the file when it is missing or
    unusable."""
    path = dataset.actionability_file(object_id, primitive)
    if not path.is_file():
        raise FormatError("no such file", file=path,
                          fix=f"run `affviz simulate {dataset.folder} --primitive {primitive}`, which writes it")
    try:
        with np.load(path, allow_pickle=False) as z:
            m = ActionabilityMap(primitive, z["points"], z["links"], z["values"],
                                 dict(zip(z["joint_names"].tolist(), z["qpos"].tolist())), float(z["radius"]),
                                 int(z["trials"]), path)
    except (OSError, ValueError, KeyError) as exc:
        raise FormatError(f"not an actionability label: {exc}", file=path,
                          fix="write it again with affviz.articulated.actionability.write_actionability") from exc
    if m.points.shape != (len(m.values), 3) or m.links.shape != m.values.shape:
        raise FormatError(f"{len(m.values)} values for {len(m.points)} points and {len(m.links)} links", file=path)
    return m


def stored_labels(dataset: ArticulatedDataset, object_id: str) -> dict[str, ActionabilityMap]:
    """Every label stored for the object, by primitive: the channels a viewer shows (``pulling``, ``pushing`` ...),
    each with the points it refers to."""
    folder = dataset.actionability_file(object_id, "x").parent
    names = sorted(p.stem for p in folder.glob("*.npz")) if folder.is_dir() else []
    return {name: read_actionability(dataset, object_id, name) for name in names}
