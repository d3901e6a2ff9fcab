"""An articulated dataset: a folder of PartNet-Mobility object folders, what was recorded on them, and their surfaces.

Layout (the issue 13 data contract)::

    D/<object_id>/mobility.urdf, textured_objs/, semantics.txt, meta.json   one object (articulated.partnet)
    D/<object_id>/interactions/<primitive>.jsonl                             recorded trials (articulated.record)
    D/<object_id>/actionability/<primitive>.npz                              ground truth (articulated.actionability)
    D/split.json   {"train": [ids], "test": [ids]}   train vs test categories, as MAAL's tables; absent: all "test"

``surface(object_id, qpos=, n=, seed=)`` samples points on the object's link meshes (each link's ``<visual>``
meshes; its ``<collision>`` ones where it has no visual), posed by ``ArticulatedObject.link_poses(qpos)``, uniformly by
area with ``affviz.core.surface.sample_surface``: the same object, joint state, ``n`` and seed give the same points on
every machine. numpy, trimesh and the standard library only: opening a dataset loads no physics.
"""
from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from affviz.articulated.partnet import ArticulatedObject, Joint, Shape, is_partnet_folder, read_partnet, rpy_matrix
from affviz.core.errors import AffvizError, FormatError
from affviz.core.surface import sample_surface

if TYPE_CHECKING:
    from affviz.articulated.sim import Interaction

__all__ = ["SPLIT", "ArticulatedDataset", "LinkMeshes", "SurfaceSample", "TornLineWarning", "driving_joint",
           "ray_hits", "read_jsonl"]

SPLIT = "split.json"
SPLITS = ("train", "test")
INTERACTIONS = "interactions"
ACTIONABILITY = "actionability"


class TornLineWarning(UserWarning):
    """A line of an interactions file that is not a whole JSON object (a run killed while writing it); skipped."""


@dataclass(frozen=True)
class SurfaceSample:
    """Points on an object's surface: ``points`` (N, 3) float64, object frame; ``links`` (N,) str, the link each
    lies on; ``normals`` (N, 3) the unit normal of its triangle (as the mesh winds it: outward for closed meshes)."""

    points: np.ndarray
    links: np.ndarray
    normals: np.ndarray


def driving_joint(obj: ArticulatedObject, link: str) -> Joint | None:
    """The joint that moves ``link``: the first movable joint on the way to the root (a handle fixed to a drawer moves
    with the drawer's joint), or None for a part no joint moves. The same rule as ``ArticulationSim.interact``."""
    joint = obj.joint_to(link)
    while joint is not None and not joint.movable:
        joint = obj.joint_to(joint.parent)
    return joint


class LinkMeshes:
    """Each link's surface as one triangle mesh in the link's frame, loaded once; ``sample`` poses and samples them."""

    def __init__(self, obj: ArticulatedObject):
        self.obj = obj
        self.meshes: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for lk in obj.links:
            shapes = lk.visuals or lk.collisions
            parts = [_shape_mesh(s, obj, lk.name) for s in shapes]
            if parts:
                v = np.concatenate([p[0] for p in parts])
                offsets = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
                f = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
                if len(f):
                    self.meshes[lk.name] = (v, f)

    def posed(self, qpos: Mapping[str, float] | None,
              links: list[str] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The links (all, or ``links``) as one mesh at ``qpos``: vertices (V, 3), faces (F, 3) and each face's link
        name (F,)."""
        names = [name for name in self.meshes if links is None or name in links]
        if not names:
            raise AffvizError("has no link surface to sample" + (f" among {', '.join(links)}" if links else ""),
                              file=self.obj.urdf, fix="give its links <visual> or <collision> meshes")
        poses = self.obj.link_poses(qpos)
        vs, fs, owner, offset = [], [], [], 0
        for i, name in enumerate(names):
            v, f = self.meshes[name]
            vs.append(v @ poses[name][:3, :3].T + poses[name][:3, 3])
            fs.append(f + offset)
            owner.append(np.full(len(f), i))
            offset += len(v)
        return np.concatenate(vs), np.concatenate(fs), np.asarray(names)[np.concatenate(owner)]

    def sample(self, qpos: Mapping[str, float] | None, n: int, *, seed: int,
               links: list[str] | None = None) -> SurfaceSample:
        """``n`` points on the links (all, or ``links``) at ``qpos``, uniform by area; deterministic for a seed."""
        v, f, face_link = self.posed(qpos, links)
        try:
            points, face = sample_surface(v, f, n, seed=seed)
        except ValueError as exc:
            raise AffvizError(f"cannot sample its surface: {exc}", file=self.obj.urdf) from exc
        tri = v[f[face]]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        return SurfaceSample(points, face_link[face], normal)


def ray_hits(vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, direction: np.ndarray, *,
             t_min: float = 1e-5) -> bool:
    """Whether the ray ``origin + t * direction`` (t > ``t_min``) meets a triangle (Moller-Trumbore, all at once)."""
    tri = vertices[faces]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - tri[:, 0]
    u = inv * np.einsum("ij,ij->i", s, h)
    q = np.cross(s, e1)
    w = inv * (q @ direction)
    t = inv * np.einsum("ij,ij->i", e2, q)
    return bool(np.any(ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > t_min)))


def _shape_mesh(s: Shape, obj: ArticulatedObject, link: str) -> tuple[np.ndarray, np.ndarray]:
    """The shape's triangles in its link's frame (scale, then the shape's origin)."""
    import trimesh

    if s.kind == "mesh":
        try:
            loaded = trimesh.load(s.path, force="mesh")
        except Exception as exc:  # trimesh raises many kinds on a bad file; each means "unreadable"
            raise FormatError(f"cannot read the mesh {s.filename}: {exc}", file=obj.urdf, entry=f"link {link!r}",
                              fix="replace it with a readable OBJ/STL/PLY") from exc
        if not isinstance(loaded, trimesh.Trimesh):   # nothing in it: no surface to sample
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
        v = np.asarray(loaded.vertices, dtype=np.float64) * np.asarray(s.size, dtype=np.float64)
        f = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
    else:
        if s.kind == "box":
            mesh = trimesh.creation.box(extents=s.size)
        elif s.kind == "cylinder":
            mesh = trimesh.creation.cylinder(radius=s.size[0], height=s.size[1])
        else:
            mesh = trimesh.creation.icosphere(radius=s.size[0])
        v, f = np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)
    return v @ rpy_matrix(s.rpy).T + np.asarray(s.xyz), f


class ArticulatedDataset:
    """The objects of an articulated dataset folder (module docstring), read lazily and kept once read.

    ``ids``: the object folders (those holding a mobility.urdf), sorted. ``split(object_id)``: "train" or "test".
    Raises ``FormatError`` naming the folder or split.json when there is nothing to open or the split is unusable.
    """

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FormatError("is not a folder", file=self.folder,
                              fix="point at an articulated dataset: a folder of PartNet-Mobility object folders")
        if is_partnet_folder(self.folder):
            raise FormatError("is one object's folder, not a dataset of them", file=self.folder,
                              fix=f"point at its parent ({self.folder.resolve().parent}), or put it in a folder")
        self.ids = sorted(p.name for p in self.folder.iterdir() if p.is_dir() and is_partnet_folder(p))
        if not self.ids:
            raise FormatError("holds no object folder (a folder with mobility.urdf)", file=self.folder,
                              fix="an articulated dataset is D/<object_id>/mobility.urdf, textured_objs/, ...")
        self.splits = self._read_split()
        self._objects: dict[str, ArticulatedObject] = {}
        self._meshes: dict[str, LinkMeshes] = {}

    def __len__(self) -> int:
        return len(self.ids)

    def __iter__(self) -> Iterator[str]:
        return iter(self.ids)

    def __contains__(self, object_id: object) -> bool:
        return object_id in self.ids

    def __repr__(self) -> str:
        return f"ArticulatedDataset({str(self.folder)!r}, {len(self)} objects)"

    def object(self, object_id: str) -> ArticulatedObject:
        """The object, read on first use (``read_partnet``'s ``FormatError`` names its file)."""
        if object_id not in self._objects:
            self._objects[object_id] = read_partnet(self.object_folder(object_id))
        return self._objects[object_id]

    def object_folder(self, object_id: str) -> Path:
        if object_id not in self.ids:
            raise AffvizError(f"no object {object_id!r}", file=self.folder,
                              fix=f"objects: {', '.join(self.ids[:20])}{' ...' if len(self.ids) > 20 else ''}")
        return self.folder / object_id

    def split(self, object_id: str) -> str:
        return next((s for s in SPLITS if object_id in self.splits[s]), "test")

    def link_meshes(self, object_id: str) -> LinkMeshes:
        if object_id not in self._meshes:
            self._meshes[object_id] = LinkMeshes(self.object(object_id))
        return self._meshes[object_id]

    def surface(self, object_id: str, qpos: Mapping[str, float] | None = None, n: int = 10000,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points on the object at joint state ``qpos`` (joint name → rad or m; missing joints at 0) and each
        point's link name: points (n, 3) float32 in the object's frame, links (n,) str. Deterministic for a seed."""
        s = self.link_meshes(object_id).sample(qpos, n, seed=seed)
        return s.points.astype(np.float32), s.links

    # --- what was recorded on an object ----------------------------------------------------------------------------
    def interactions_file(self, object_id: str, primitive: str) -> Path:
        return self.object_folder(object_id) / INTERACTIONS / f"{primitive}.jsonl"

    def actionability_file(self, object_id: str, primitive: str) -> Path:
        return self.object_folder(object_id) / ACTIONABILITY / f"{primitive}.npz"

    def records(self, object_id: str, primitive: str) -> list[dict]:
        """The recorded trials as JSON objects (``Interaction.to_dict()`` plus ``trial`` and ``seed``), in file order;
        a torn line is skipped with a ``TornLineWarning`` naming the file. No file: no records."""
        return read_jsonl(self.interactions_file(object_id, primitive))

    def samples(self, object_id: str, primitive: str, *, n: int = 10000, seed: int = 0,
                valid_only: bool = True) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]]:
        """The recorded trials as training samples (the team's contract): ``(points (n, 3) float32 at the trial's
        joint state, point (3,), direction (3,), up (3,), success)``, float32 vectors, in file order. The points are
        ``surface(object_id, qpos, n, seed)``: the same draws on every trial, posed. ``valid_only``: skip the trials
        Where2Act discards (the gripper started inside the object)."""
        for r in self.records(object_id, primitive):
            if valid_only and not r.get("valid"):
                continue
            points, _ = self.surface(object_id, dict(zip(r["joint_names"], r["qpos_before"])), n=n, seed=seed)
            yield (points, np.asarray(r["point"], np.float32), np.asarray(r["direction"], np.float32),
                   np.asarray(r["up"], np.float32), bool(r["success"]))

    def interactions(self, object_id: str, primitive: str) -> list[Interaction]:
        """``records`` as ``Interaction`` objects (this imports SAPIEN, through affviz.articulated.sim)."""
        from affviz.articulated.sim import Interaction

        path = self.interactions_file(object_id, primitive)
        out = []
        for i, r in enumerate(self.records(object_id, primitive)):
            try:
                out.append(Interaction.from_dict(r))
            except (KeyError, TypeError) as exc:
                raise FormatError(f"record {i} is not an interaction ({exc!r} missing or wrong)", file=path,
                                  fix="it was not written by affviz simulate; move it aside") from exc
        return out

    def _read_split(self) -> dict[str, list[str]]:
        path = self.folder / SPLIT
        if not path.exists():
            return {"train": [], "test": list(self.ids)}
        try:
            split = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise FormatError(f"not valid JSON ({exc.msg})", file=path, entry=f"line {exc.lineno}") from exc
        except (OSError, UnicodeDecodeError) as exc:
            raise FormatError(f"cannot read: {exc}", file=path) from exc
        fix = 'write it as {"train": [object ids], "test": [object ids]}'
        if not isinstance(split, dict) or set(split) - set(SPLITS):
            raise FormatError("is not an object with the keys train and test", file=path, fix=fix)
        out: dict[str, list[str]] = {}
        for s in SPLITS:
            ids = split.get(s, [])
            if not isinstance(ids, list) or not all(isinstance(i, (str, int)) for i in ids):
                raise FormatError(f"{s!r} is not a list of object ids", file=path, entry=s, fix=fix)
            ids = [str(i) for i in ids]
            missing = [i for i in ids if i not in self.ids]
            if missing:
                raise FormatError(f"names object {missing[0]!r}, which has no folder here", file=path, entry=s,
                                  fix="remove it from the split, or add its folder")
            out[s] = ids
        both = set(out["train"]) & set(out["test"])
        if both:
            raise FormatError(f"object {sorted(both)[0]!r} is in both train and test", file=path)
        listed = set(out["train"]) | set(out["test"])
        out["test"] += [i for i in self.ids if i not in listed]   # unlisted objects are test, as with no split.json
        return out


def read_jsonl(path: Path) -> list[dict]:
    """The JSON objects of a JSON-lines file, one per line. A line that is not a whole JSON object — the last line
    of a run killed while writing it, and nothing else if only affviz writes the file — is skipped with a
    ``TornLineWarning`` naming the file and line (its bytes stay in the file). A missing file holds no records."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    except OSError as exc:
        raise FormatError(f"cannot read: {exc.strerror or exc}", file=path) from exc
    out = []
    lines = data.split(b"\n")
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            rec = None
        if not isinstance(rec, dict):
            last = n == len(lines)    # no newline after it: it was being written when the run stopped
            why = ("a run was stopped while writing it; the next `affviz simulate` runs its trial again" if last else
                   "most likely the torn end of a stopped run, whose trial was recorded again after it")
            warnings.warn(f"{path}: line {n} is {'a torn last line' if last else 'not a whole JSON object'} "
                          f"({len(line)} bytes), skipped — {why}", TornLineWarning, stacklevel=2)
            continue
        out.append(rec)
    return out

