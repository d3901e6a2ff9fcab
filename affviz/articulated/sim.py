"""One Where2Act interaction at a time: a flying two-finger gripper acts on an articulated object in SAPIEN.

Physics only, on the CPU: ``sapien.Scene(systems=[sapien.physx.PhysxCpuSystem()])`` with no render system (SAPIEN's
renderer needs a Vulkan device), so the URDF's visuals are dropped before the articulation is built; its collisions,
one convex hull per ``<collision>`` mesh (``mobility_vhacd.urdf``, the convex-decomposed copy Where2Act's data ships,
is used when the folder has one), are what the gripper touches. The object's root is fixed at the origin: points and
directions are in the object's frame (the frame of ``ArticulatedObject.link_poses``).

**The gripper** is built here from boxes, not the Franka hand of ``pybullet_data`` (a 100 MB wheel for two meshes,
and its hand is part of the whole arm's URDF): a palm 20 cm wide and two 5 cm fingers whose tips are 11.2 cm from the
palm's back — the Franka hand's proportions. It flies: three prismatic joints along its own axes, PD-driven and
without gravity, carry it, so it pushes and pulls with finite forces; its fingers are PD-driven prismatic joints.
Its frame: ``direction`` (the approach, from palm to fingertips, into the surface), ``up`` (the axis the fingers close
along) and ``left = up × direction``. Where2Act's code calls ``direction`` *up* and ``left`` *forward*; its 6-D pose
(up, forward) is our (direction, left).

**The six primitives**, as Where2Act (Mo et al., ICCV 2021) defines them in its released data generator; MAAL uses
them unchanged (§5: "training data generation, gripper data processing, simulator settings, etc. follow [AdaAfford]",
which follows Where2Act) and gives no numbers of its own. The palm starts 15 cm before the point along ``-direction``:

- ``pushing``: closed gripper; move to 10 cm before the point (fingertips 1.2 cm past it).
- ``pushing-up`` / ``pushing-left``: closed gripper; move to 11 cm before the point, then 5 cm along ``up`` / ``left``.
- ``pulling``: open gripper; move to 10 cm before the point, close the fingers, move back 5 cm (along ``-direction``).
- ``pulling-up`` / ``pulling-left``: open gripper; approach and close as for pulling, then move 5 cm along ``up`` /
  ``left``.

**Success** (MAAL §3: the part motion x_h "indicates whether the action is successfully manipulated"; the
thresholds are the defaults of Where2Act's ``check_success``: abs_thres 0.01, rel_thres 0.5, dp_thres 0.5): the
interaction is *valid* — the gripper touches nothing at its start pose, and for the pushing primitives its first
contact is a finger on the target part (not the palm, not another part) — and the target part's joint moves by more
than ``ABS_MOTION`` = 0.01 (rad or m) or by more than ``REL_MOTION`` = 0.5 of its range, and, for every primitive but
pushing, the touched point (carried by the part) moves in the intended direction: the cosine between its motion and
``-direction`` (pulling), ``up`` (…-up) or ``left`` (…-left) exceeds ``DIRECTION_COS`` = 0.5. Pushing has no
direction test in Where2Act. The target part is the link under the point (nearest collision surface) unless named;
its joint is the first movable one on the way to the root (a handle fixed to a drawer moves with the drawer's joint);
a point on a part no joint moves never succeeds.

Where2Act steps 1/500 s with 2000 steps per move and 2000 to settle; this module keeps the step but moves in 300
steps and settles in 100 (8 cm/s), so one interaction is 400 (pushing) to 1000 (pulling) steps. Object joints are
damped (10, no stiffness) and every surface has friction 4, restitution 0.01, as in Where2Act.
"""
from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from numpy.typing import ArrayLike

from affviz.articulated.partnet import ArticulatedObject, read_partnet
from affviz.core.errors import AffvizError, FormatError

with warnings.catch_warnings():   # physics only: SAPIEN's renderer, and so Vulkan, is never used
    warnings.filterwarnings("ignore", message="Failed to find system libvulkan")
    import sapien  # type: ignore[import-untyped]  # sapien 3.0.3 ships no py.typed

__all__ = ["ABS_MOTION", "DIRECTION_COS", "PRIMITIVES", "REL_MOTION", "ArticulationSim", "Interaction", "Trace",
           "where2act_success"]

PRIMITIVES = ("pushing", "pushing-up", "pushing-left", "pulling", "pulling-up", "pulling-left")
ABS_MOTION = 0.01
REL_MOTION = 0.5
DIRECTION_COS = 0.5

# Gripper distances (metres), as Where2Act's: palm start / final distance before the point, the length of a move.
START_DIST = 0.15
FINAL_DIST = 0.10
FINAL_DIST_SIDEWAYS = 0.11   # pushing-up / pushing-left stop 1 cm shorter
MOVE = 0.05
# Gripper shape: palm depth along the approach, fingers' length, half the opening; tips at PALM + FINGER.
PALM = 0.06
FINGER = 0.052
OPEN = 0.04
POINT_TOLERANCE = 0.02       # a point farther than this from every part is not on the object


@dataclass(frozen=True)
class Interaction:
    """One simulated trial, plain data (``to_dict`` / ``from_dict`` round-trip through JSON unchanged).

    ``point``, ``direction``, ``up``: the action, object frame. ``target_link`` / ``target_joint``: the part acted
    on and the joint that moves it (None where no joint does). ``joint_names`` / ``qpos_before`` / ``qpos_after``:
    every movable joint's value (rad, m) before and after. ``part_motion``: the target joint's change.
    ``touch_before`` / ``touch_after``: the point, carried by the target part. ``valid``: Where2Act's contact rule
    held. ``success``: ``where2act_success`` of all that. ``steps``: physics steps run, of ``timestep`` seconds."""

    object_id: str
    primitive: str
    point: tuple[float, float, float]
    direction: tuple[float, float, float]
    up: tuple[float, float, float]
    target_link: str
    target_joint: str | None
    joint_names: tuple[str, ...]
    qpos_before: tuple[float, ...]
    qpos_after: tuple[float, ...]
    part_motion: float
    touch_before: tuple[float, float, float]
    touch_after: tuple[float, float, float]
    valid: bool
    success: bool
    steps: int
    timestep: float

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> Interaction:
        tuples = {"point", "direction", "up", "joint_names", "qpos_before", "qpos_after", "touch_before",
                  "touch_after"}
        kwargs: dict[str, Any] = {f.name: tuple(d[f.name]) if f.name in tuples else d[f.name] for f in fields(cls)}
        return cls(**kwargs)


@dataclass
class Trace:
    """The motion of one interaction (:meth:`ArticulationSim.interact_traced`), every ``every`` physics steps: the
    step numbers (0 = the start state; the last is the end state), every movable joint's value (``joint_names``
    order, rad or m) and the gripper's fingertips (the middle between its finger tips, object frame, metres)."""

    every: int
    joint_names: tuple[str, ...]
    steps: list[int]
    qpos: list[tuple[float, ...]]
    tips: list[tuple[float, float, float]]


def where2act_success(primitive: str, *, valid: bool, part_motion: float, joint_range: float | None,
                      touch_motion: ArrayLike, direction: ArrayLike, up: ArrayLike) -> bool:
    """Where2Act's success rule (module docstring): valid, the joint moved more than ``ABS_MOTION`` or ``REL_MOTION``
    of ``joint_range``, and (but for pushing) the touched point moved within ~60° of the intended direction."""
    _check_primitive(primitive)
    if not valid:
        return False
    moved = abs(part_motion)
    if not (moved > ABS_MOTION or (joint_range is not None and moved / (joint_range + 1e-8) > REL_MOTION)):
        return False
    if primitive == "pushing":
        return True
    d, u = np.asarray(direction, float), np.asarray(up, float)
    intended = -d if primitive == "pulling" else u if primitive.endswith("-up") else np.cross(u, d)
    m = np.asarray(touch_motion, float)
    norm = float(np.linalg.norm(m))
    return norm > 0 and float(intended @ m) / (norm * float(np.linalg.norm(intended))) > DIRECTION_COS


def _check_primitive(primitive: str) -> None:
    if primitive not in PRIMITIVES:
        raise AffvizError(f"no primitive {primitive!r}", fix=f"use one of {', '.join(PRIMITIVES)}")


class ArticulationSim:
    """A SAPIEN scene holding one articulated object, where ``interact`` runs one primitive at a time.

    ``obj``: an ``ArticulatedObject`` or its folder. Loading takes a few milliseconds per mesh; each interaction
    builds a fresh gripper and resets the object, so trials are independent and reproducible.
    """

    def __init__(self, obj: ArticulatedObject | str | os.PathLike, *, timestep: float = 1 / 500,
                 move_steps: int = 300, settle_steps: int = 100, friction: float = 4.0, joint_damping: float = 10.0):
        self.obj = obj if isinstance(obj, ArticulatedObject) else read_partnet(obj)
        self.timestep, self.move_steps, self.settle_steps = timestep, move_steps, settle_steps
        self.scene = sapien.Scene(systems=[sapien.physx.PhysxCpuSystem()])
        self.scene.set_timestep(timestep)
        self.material = sapien.physx.PhysxMaterial(friction, friction, 0.01)
        urdf = self.obj.folder / "mobility_vhacd.urdf"
        urdf = urdf if urdf.is_file() else self.obj.urdf
        loader = self.scene.create_urdf_loader()
        loader.set_material(friction, friction, 0.01)
        try:
            builder = loader.load_file_as_articulation_builder(str(urdf))
            for lb in builder.link_builders:
                lb.visual_records = []   # no render system: a visual would ask for a Vulkan device
            self.articulation = builder.build(fix_root_link=True)
        except Exception as exc:  # SAPIEN's loader raises bare Exception, RuntimeError, AssertionError
            raise FormatError(f"SAPIEN cannot load it: {exc}", file=urdf,
                              fix="check that every collision mesh is a readable OBJ/STL/PLY") from exc
        self._links = {lk.name: lk for lk in self.articulation.get_links()}
        if urdf == self.obj.urdf:
            self._check_collisions(urdf)
        self.joints = list(self.articulation.get_active_joints())
        self.joint_names = tuple(j.name for j in self.joints)
        for j in self.joints:
            j.set_drive_property(0.0, joint_damping)
        self._hulls = {name: self._hull(lk) for name, lk in self._links.items()}
        self.gripper: sapien.physx.PhysxArticulation | None = None
        self._reset(None)   # also brings the links' poses up to date (they are stale until a qpos is set)

    # --- the public call ---------------------------------------------------------------------------------------
    def interact(self, point: ArrayLike, direction: ArrayLike, up: ArrayLike, primitive: str, *,
                 qpos: Mapping[str, float] | None = None, target_link: str | None = None) -> Interaction:
        """Run ``primitive`` at ``point`` with the gripper approaching along ``direction`` and closing along ``up``
        (``up`` is made perpendicular to ``direction``). ``qpos``: joint name → value to start from (others at their
        lower limit: closed). ``target_link``: the part acted on; by default the link whose surface is nearest the
        point."""
        return self._interact(point, direction, up, primitive, qpos=qpos, target_link=target_link, trace=None)

    def interact_traced(self, point: ArrayLike, direction: ArrayLike, up: ArrayLike, primitive: str, *,
                        qpos: Mapping[str, float] | None = None, target_link: str | None = None,
                        every: int = 20) -> tuple[Interaction, Trace]:
        """:meth:`interact`, and the motion as it went (to animate it): the joint state and the gripper's fingertips
        every ``every`` physics steps, from the start state to the end state. Reading the state does not change the
        physics: the ``Interaction`` is the one ``interact`` returns for the same arguments."""
        if every < 1:
            raise AffvizError(f"every={every}: record at least every step (every >= 1)", entry=self.obj.id)
        trace = Trace(every=int(every), joint_names=self.joint_names, steps=[], qpos=[], tips=[])
        return self._interact(point, direction, up, primitive, qpos=qpos, target_link=target_link,
                              trace=trace), trace

    def _interact(self, point: ArrayLike, direction: ArrayLike, up: ArrayLike, primitive: str, *,
                  qpos: Mapping[str, float] | None, target_link: str | None, trace: Trace | None) -> Interaction:
        _check_primitive(primitive)
        p = np.asarray(point, float).reshape(3)
        d, u = _frame(direction, up, self.obj.id)
        start = self._reset(qpos)
        link = target_link or self.link_at(p)
        if link not in self._links:
            raise AffvizError(f"no link {link!r}", entry=self.obj.id, fix=f"use one of {', '.join(self._links)}")
        joint = self.obj.joint_to(link)
        while joint is not None and not joint.movable:   # a part fixed to a moving part moves with its joint
            joint = self.obj.joint_to(joint.parent)
        if joint is not None and joint.name not in self.joint_names:
            joint = None
        link_pose = self._links[link].entity_pose.to_transformation_matrix()
        local = np.linalg.inv(link_pose) @ np.append(p, 1.0)

        steps, valid = self._run(p, d, u, primitive, strict=primitive.startswith("pushing"),
                                 target=self._rigid_group(link), trace=trace)

        end = np.asarray(self.articulation.get_qpos(), float)
        touch_after = (self._links[link].entity_pose.to_transformation_matrix() @ local)[:3]
        motion, success = 0.0, False
        if joint is not None:
            i = self.joint_names.index(joint.name)
            motion = float(end[i] - start[i])
            success = where2act_success(primitive, valid=valid, part_motion=motion, joint_range=joint.range,
                                        touch_motion=touch_after - p, direction=d, up=u)
        return Interaction(object_id=self.obj.id, primitive=primitive, point=_t3(p), direction=_t3(d), up=_t3(u),
                           target_link=link, target_joint=joint.name if joint is not None else None,
                           joint_names=self.joint_names, qpos_before=tuple(float(v) for v in start),
                           qpos_after=tuple(float(v) for v in end), part_motion=motion, touch_before=_t3(p),
                           touch_after=_t3(touch_after), valid=valid, success=bool(success), steps=steps,
                           timestep=self.timestep)

    def link_at(self, point: ArrayLike) -> str:
        """The link whose collision surface, at the current joint values, is nearest ``point`` (object frame)."""
        p = np.asarray(point, float).reshape(1, 3)
        best, best_d = None, math.inf
        for name, hull in self._hulls.items():
            if hull is None:
                continue
            pose = self._links[name].entity_pose.to_transformation_matrix()
            q = (np.linalg.inv(pose) @ np.append(p[0], 1.0))[:3].reshape(1, 3)
            dist = float(trimesh.proximity.closest_point_naive(hull, q)[1][0])
            if dist < best_d:
                best, best_d = name, dist
        if best is None or best_d > POINT_TOLERANCE:
            raise AffvizError(f"the point {_t3(p[0])} is {best_d:.3f} m from every part's surface", entry=self.obj.id,
                              fix="pick a point on the object (object frame), or pass target_link=")
        return best

    # --- internals -----------------------------------------------------------------------------------------------
    def _rigid_group(self, link: str) -> frozenset[str]:
        """``link`` and every link fixed to it: what a finger may touch first and still be on the target part."""
        group, todo = {link}, [link]
        while todo:
            here = todo.pop()
            for j in self.obj.joints:
                if not j.movable and here in (j.parent, j.child):
                    other = j.child if here == j.parent else j.parent
                    if other not in group:
                        group.add(other)
                        todo.append(other)
        return frozenset(group)

    def _check_collisions(self, urdf: os.PathLike) -> None:
        """SAPIEN skips a collision mesh it cannot cook (it only logs), which would let the gripper pass through
        the part: refuse the object instead, naming the meshes."""
        for lk in self.obj.links:
            built = len(self._links[lk.name].collision_shapes)
            if built >= len(lk.collisions):
                continue
            bad = [f"{s.filename} ({why})" for s in lk.collisions if s.path is not None
                   for why in [_mesh_problem(s.path)] if why]
            raise FormatError(f"SAPIEN made only {built} of its {len(lk.collisions)} collision shapes"
                              + (f"; {', '.join(bad)}" if bad else ""), file=urdf, entry=f"link {lk.name!r}",
                              fix="replace the mesh with a closed one (at least 4 vertices not in a plane)")

    @staticmethod
    def _hull(link: sapien.physx.PhysxArticulationLinkComponent) -> trimesh.Trimesh | None:
        """The link's collision shapes as one mesh in the link's frame (what ``link_at`` measures to)."""
        parts = []
        for shape in link.collision_shapes:
            if not hasattr(shape, "get_triangles"):
                continue   # a primitive shape (box, sphere): measured by PhysX only; rare in PartNet-Mobility
            v = np.asarray(shape.get_vertices(), float) * np.asarray(shape.get_scale(), float)
            m = trimesh.Trimesh(v, np.asarray(shape.get_triangles()), process=False)
            m.apply_transform(shape.get_local_pose().to_transformation_matrix())
            parts.append(m)
        mesh = trimesh.util.concatenate(parts) if parts else None
        return mesh if isinstance(mesh, trimesh.Trimesh) else None

    def _reset(self, qpos: Mapping[str, float] | None) -> np.ndarray:
        limits = np.asarray(self.articulation.get_qlimits(), float).reshape(-1, 2)
        q = np.where(np.isfinite(limits[:, 0]), limits[:, 0], 0.0)
        for name, value in (qpos or {}).items():
            if name not in self.joint_names:
                raise AffvizError(f"qpos names joint {name!r}, not a movable joint of the object", entry=self.obj.id,
                                  fix=f"movable joints: {', '.join(self.joint_names)}")
            i = self.joint_names.index(name)
            if not limits[i, 0] - 1e-6 <= value <= limits[i, 1] + 1e-6:
                raise AffvizError(f"qpos {name}={value:g} is outside its limits [{limits[i, 0]:g}, {limits[i, 1]:g}]",
                                  entry=self.obj.id)
            q[i] = value
        self.articulation.set_qpos(q)
        self.articulation.set_qvel(np.zeros_like(q))
        for j, v in zip(self.joints, q):
            j.set_drive_target(float(v))
        return np.asarray(self.articulation.get_qpos(), float)

    def _build_gripper(self, frame: np.ndarray) -> sapien.physx.PhysxArticulation:
        """Root fixed at ``frame`` (columns left, up, direction; origin the point); x, y, z prismatic joints move
        the palm along left, up and direction; two fingers close along up."""
        if self.gripper is not None:
            self.scene.remove_articulation(self.gripper)
        b = self.scene.create_articulation_builder()
        b.set_initial_pose(sapien.Pose(frame.astype(np.float32)))
        parent = b.create_link_builder()
        parent.set_name("gripper_root")
        parent.set_mass_and_inertia(0.1, sapien.Pose(), [1e-4] * 3)
        to_axis = {"x": np.eye(4), "y": _rot(2, math.pi / 2), "z": _rot(1, -math.pi / 2)}  # joint x onto that axis
        for axis, rot in to_axis.items():
            lb = b.create_link_builder(parent)
            lb.set_name(f"gripper_{axis}")
            lb.set_joint_name(f"gripper_{axis}")
            frame_j = sapien.Pose(rot.astype(np.float32))
            lb.set_joint_properties("prismatic", [[-1.0, 1.0]], frame_j, frame_j)
            lb.set_mass_and_inertia(0.1, sapien.Pose(), [1e-4] * 3)
            parent = lb
        palm = b.create_link_builder(parent)
        palm.set_name("gripper_palm")
        palm.set_joint_properties("fixed", [], sapien.Pose(), sapien.Pose())
        palm.add_box_collision(sapien.Pose([0, 0, PALM / 2]), (0.02, 0.1, PALM / 2), self.material, density=1000)
        for side, sign in (("left", 1.0), ("right", -1.0)):
            f = b.create_link_builder(palm)
            f.set_name(f"gripper_finger_{side}")
            f.set_joint_name(f"gripper_finger_{side}")
            turn = sapien.Pose(_rot(2, sign * math.pi / 2).astype(np.float32))
            f.set_joint_properties("prismatic", [[0.0, OPEN]], turn, turn)
            f.add_box_collision(sapien.Pose([0, sign * 0.005, PALM + FINGER / 2]), (0.01, 0.005, FINGER / 2),
                                self.material, density=5000)
        g = b.build(fix_root_link=True)
        for lk in g.get_links():
            lk.disable_gravity = True
        return g

    def _run(self, p: np.ndarray, d: np.ndarray, u: np.ndarray, primitive: str, *, strict: bool,
             target: frozenset[str], trace: Trace | None = None) -> tuple[int, bool]:
        frame = np.eye(4)
        frame[:3, :3] = np.stack([np.cross(u, d), u, d], axis=1)
        frame[:3, 3] = p
        g = self.gripper = self._build_gripper(frame)
        slide = {j.name: j for j in g.get_active_joints()}
        axes = [slide["gripper_x"], slide["gripper_y"], slide["gripper_z"]]
        fingers = [slide["gripper_finger_left"], slide["gripper_finger_right"]]
        for j in axes:
            j.set_drive_property(1e4, 300.0, 200.0)
        for j in fingers:
            j.set_drive_property(1e3, 50.0, 30.0)
        opening = OPEN if primitive.startswith("pulling") else 0.0
        q0 = np.array([0.0, 0.0, -START_DIST, opening, opening])
        names = [j.name for j in g.get_active_joints()]
        order = [names.index(n) for n in ("gripper_x", "gripper_y", "gripper_z", "gripper_finger_left",
                                          "gripper_finger_right")]
        q = np.zeros(len(names))
        q[order] = q0
        g.set_qpos(q)
        g.set_qvel(np.zeros(len(names)))
        for j, v in zip(axes + fingers, q0):
            j.set_drive_target(float(v))

        gripper_links = {lk.name for lk in g.get_links()}
        contact = _ContactCheck(strict=strict, target=target, gripper=gripper_links)
        steps = 0
        palm = next(lk for lk in g.get_links() if lk.name == "gripper_palm")

        def record() -> None:   # (only reads the state: the physics is the same with or without a trace)
            if trace is not None and (not trace.steps or trace.steps[-1] != steps):
                trace.steps.append(steps)
                trace.qpos.append(tuple(float(v) for v in self.articulation.get_qpos()))
                trace.tips.append(_t3(np.asarray(palm.get_entity_pose().p, float) + (PALM + FINGER) * d))

        record()

        def run(n: int, start: np.ndarray | None = None, end: np.ndarray | None = None) -> None:
            nonlocal steps
            for i in range(n):
                if start is not None and end is not None:
                    t = min(1.0, (i + 1) / self.move_steps)
                    for j, v in zip(axes, start + t * (end - start)):
                        j.set_drive_target(float(v))
                try:
                    self.scene.step()
                except RuntimeError as exc:
                    raise AffvizError(f"SAPIEN failed at step {steps}: {exc}", entry=self.obj.id,
                                      fix="nothing was recorded for this trial; report the object and action") from exc
                steps += 1
                if contact.active:
                    contact.check(self.scene.get_contacts())
                if trace is not None and steps % trace.every == 0:
                    record()

        here = np.array([0.0, 0.0, -START_DIST])
        final = np.array([0.0, 0.0, -(FINAL_DIST_SIDEWAYS if primitive in ("pushing-up", "pushing-left")
                                       else FINAL_DIST)])
        run(self.move_steps + self.settle_steps, here, final)
        if primitive.startswith("pulling"):
            for j in fingers:
                j.set_drive_target(0.0)
            run(self.settle_steps * 2)
        if primitive.endswith(("-up", "-left")):
            side = np.array([0.0, MOVE, 0.0]) if primitive.endswith("-up") else np.array([MOVE, 0.0, 0.0])
            run(self.move_steps + self.settle_steps, final, final + side)
        elif primitive == "pulling":
            run(self.move_steps + self.settle_steps, final, here)
        record()   # the end state is the last frame
        return steps, contact.valid


class _ContactCheck:
    """Where2Act's contact rule, checked each step until the first contact that settles it: at the start pose the
    gripper touches nothing; with ``strict`` (the pushing primitives) the first contact must be a finger on the target
    part — the palm, or a finger on another part, first makes the trial invalid."""

    def __init__(self, *, strict: bool, target: frozenset[str], gripper: set[str]):
        self.strict, self.target, self.gripper = strict, target, gripper
        self.active, self.valid, self.first = True, True, True

    def check(self, contacts: list) -> None:
        for c in contacts:
            if not any(abs(float(np.dot(pt.impulse, pt.impulse))) > 1e-8 for pt in c.points):
                continue
            a, b = (body.entity.name for body in c.bodies)
            if (a in self.gripper) == (b in self.gripper):
                continue   # object on object, or gripper on itself
            mine, other = (a, b) if a in self.gripper else (b, a)
            if self.first:
                self.valid = self.active = False
                return
            if not self.strict or (mine.startswith("gripper_finger") and other in self.target):
                self.active = False     # settled: a valid first contact
                return
            self.valid = self.active = False
            return
        self.first = False


def _mesh_problem(path: Path) -> str | None:
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # noqa: BLE001  # trimesh raises many kinds on a bad file; each means "unreadable"
        return f"unreadable: {exc}"
    if len(getattr(mesh, "vertices", ())) < 4:
        return "fewer than 4 vertices"
    return None


def _frame(direction: ArrayLike, up: ArrayLike, where: str) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(direction, float).reshape(3)
    u = np.asarray(up, float).reshape(3)
    nd = float(np.linalg.norm(d))
    if not np.isfinite(nd) or nd < 1e-9:
        raise AffvizError(f"the gripper direction {tuple(d)} is not a direction", entry=where)
    d = d / nd
    u = u - (u @ d) * d
    nu = float(np.linalg.norm(u))
    if not np.isfinite(nu) or nu < 1e-6:
        raise AffvizError("the gripper's up vector is parallel to its direction", entry=where,
                          fix="give an up vector perpendicular to the direction (the axis the fingers close along)")
    return d, u / nu


def _rot(axis: int, angle: float) -> np.ndarray:
    t = np.eye(4)
    c, s = math.cos(angle), math.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    t[i, i], t[i, j], t[j, i], t[j, j] = c, -s, s, c
    return t


def _t3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
