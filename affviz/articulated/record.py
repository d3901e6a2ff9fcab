"""Recording Where2Act trials on an articulated dataset: ``affviz simulate D --primitive pulling``.

**The trial recipe** follows Where2Act's data collection (Mo et al., ICCV 2021; its released ``collect_data.py``),
which MAAL §5 adopts through AdaAfford. Trial ``k`` of primitive ``P`` on object ``O`` draws, from its own random
stream (``trial_rng``: numpy's PCG64 seeded by the run's seed, O, P and k):

1. a joint state: with probability 1/2 every movable joint at its lower limit (closed), else each one closed with
   probability 1/2 and otherwise uniform within its limits (Where2Act's ``closed`` / ``random-closed-middle``
   states, half and half); a continuous joint, not closed, uniform in [-pi, pi). (Where2Act then lets the object
   settle before acting; here the joints are damped and start at rest.)
2. a point uniform by area on the surface of the movable parts (links some joint moves; ``driving_joint``) posed at
   that state, and *exposed*: Where2Act picks a pixel of a movable part in a depth image rendered from a random
   camera (so its points are uniform per pixel of one view, not per area), so it never acts on a hidden surface (a
   closed drawer's inside). Without a renderer, a point counts as
   exposed on a side when a ray from it along that side's normal leaves the object (``ray_hits``); up to
   ``CANDIDATES`` points are drawn and the first exposed one is taken (on a side drawn at random if both are: a
   free-standing panel), else the first (its trial is then likely invalid — recorded as such);
3. a gripper direction uniform on the hemisphere facing that side — its dot product with the side's normal is
   negative, so the gripper comes from outside (Where2Act flips a random direction the same way against the
   rendered normal) — and an up vector uniform among those perpendicular to it (Where2Act orthogonalises a random
   vector the same way; the sim module maps its frame names onto ours).

It runs in ``ArticulationSim`` (a fresh SAPIEN scene per trial: PhysX keeps contact state between trials, so a reused
scene makes trial k depend on the trials before it — measured 1.5e-4 rad apart — and a resumed or parallel run would
not equal an unstopped one).

**The record**: ``D/<object_id>/interactions/<primitive>.jsonl``, one line per trial, ``Interaction.to_dict()`` plus
``"trial"`` (k) and ``"seed"`` (the run's seed): with the object and primitive they say how to redraw the trial. Each
line is written whole and fsync'd before the next trial is counted; one process (the parent) writes every file, the
``--workers`` processes only simulate and send back results, which the parent writes in trial order — so no two
processes append to one file and no lock is needed. A line torn by a killed run is skipped on read with a
``TornLineWarning`` naming the file (``affviz.articulated.dataset.read_jsonl``), its bytes are kept, and the next
append starts on a fresh line. **Resuming**: a run records the trial indices ``range(trials)`` not yet in the file,
so a stopped run, run again, ends with the same records as one that was never stopped.

**A failing trial** (SAPIEN raises, a point the simulator refuses): the object and trial are named on stderr, nothing
is recorded for it, the run goes on and ends with exit status 1; running again retries exactly those trials.
"""
from __future__ import annotations

import itertools
import math
import multiprocessing
import os
import sys
import time
import zlib
from collections import deque
from collections.abc import Callable, Generator, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from affviz.articulated.dataset import ArticulatedDataset, LinkMeshes, driving_joint, ray_hits
from affviz.articulated.partnet import ArticulatedObject, read_partnet
from affviz.articulated.sim import PRIMITIVES, ArticulationSim
from affviz.core.errors import AffvizError, WriteError
from affviz.store.atomic import fsync_dir

__all__ = ["InteractionLog", "SimulateReport", "Trial", "check_primitive", "sample_trial", "simulate", "trial_rng"]


def check_primitive(primitive: str) -> None:
    if primitive not in PRIMITIVES:
        raise AffvizError(f"no primitive {primitive!r}", fix=f"use one of {', '.join(PRIMITIVES)}")


CANDIDATES = 32    # points drawn per trial until one is exposed (step 2 of the recipe)


@dataclass(frozen=True)
class Trial:
    """What trial ``trial`` of a run seeded ``seed`` does: the action and the joint state it starts from."""

    object_id: str
    primitive: str
    trial: int
    seed: int
    qpos: dict[str, float]
    point: tuple[float, float, float]
    direction: tuple[float, float, float]
    up: tuple[float, float, float]
    target_link: str


def trial_rng(object_id: str, primitive: str, trial: int, seed: int) -> np.random.Generator:
    """The random stream of one trial: the same on every machine and in every process, whatever ran before."""
    return np.random.default_rng(np.random.SeedSequence(
        [seed, zlib.crc32(object_id.encode()), zlib.crc32(primitive.encode()), trial]))


def sample_trial(obj: ArticulatedObject, meshes: LinkMeshes, primitive: str, trial: int, *, seed: int) -> Trial:
    """Draw trial ``trial`` by the recipe of the module docstring."""
    rng = trial_rng(obj.id, primitive, trial, seed)
    qpos: dict[str, float] = {}
    all_closed = rng.random() < 0.5
    for j in obj.movable_joints:
        closed = rng.random() < 0.5 or all_closed
        if j.limit_lower is None or j.limit_upper is None:
            qpos[j.name] = 0.0 if closed else float(rng.uniform(-math.pi, math.pi))
        else:
            qpos[j.name] = float(j.limit_lower) if closed else float(rng.uniform(j.limit_lower, j.limit_upper))
    movable = [name for name in meshes.meshes if driving_joint(obj, name) is not None]
    if not movable:
        raise AffvizError("has no movable part with a surface to act on", file=obj.urdf,
                          fix="only objects with a revolute, prismatic or continuous joint can be simulated")
    s = meshes.sample(qpos, CANDIDATES, seed=int(rng.integers(2**63)), links=movable)
    v, f, _ = meshes.posed(qpos)
    pick, outward = 0, s.normals[0]      # none exposed: the first candidate, as its triangle faces (likely invalid)
    for i in range(CANDIDATES):
        # The side a camera outside could see: a ray from the point along it leaves the object. Either side of a
        # thin panel may be; PartNet meshes are not consistently wound, so the triangle's own normal is no guide.
        sides = [sign for sign in (1.0, -1.0)
                 if not ray_hits(v, f, s.points[i] + sign * 1e-6 * s.normals[i], sign * s.normals[i])]
        if sides:
            pick, outward = i, sides[int(rng.integers(len(sides)))] * s.normals[i]
            break
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    if d @ outward > 0:
        d = -d
    u = rng.normal(size=3)
    u -= (u @ d) * d
    u /= np.linalg.norm(u)
    return Trial(obj.id, primitive, trial, seed, qpos, _t3(s.points[pick]), _t3(d), _t3(u), str(s.links[pick]))


class InteractionLog:
    """Appends records to one interactions file, each line whole and fsync'd before ``append`` returns. Opening
    starts a fresh line when the file ends in a torn one (its bytes are kept; readers skip them)."""

    def __init__(self, path: Path):
        self.path = path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            created = not path.exists()
            self.fd = os.open(path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
            size = os.fstat(self.fd).st_size
            self.fresh_line = size > 0 and os.pread(self.fd, 1, size - 1) != b"\n"
            if created:
                fsync_dir(path.parent)
        except OSError as exc:
            raise WriteError(f"cannot open for appending: {exc.strerror or exc}", file=path) from exc

    def append(self, record: dict) -> None:
        import json

        data = json.dumps(record, separators=(",", ":")).encode() + b"\n"
        if self.fresh_line:
            data = b"\n" + data
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self.fd, view):]
            os.fsync(self.fd)
        except OSError as exc:
            raise WriteError(f"cannot append a record: {exc.strerror or exc}", file=self.path,
                             fix="free some space and run again: the records before this one are kept") from exc
        self.fresh_line = False

    def close(self) -> None:
        os.close(self.fd)

    def __enter__(self) -> InteractionLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class SimulateReport:
    """What a ``simulate`` call did. ``failed``: (object id, trial, message) of trials that raised."""

    primitive: str
    recorded: int = 0
    successes: int = 0
    already: int = 0
    seconds: float = 0.0
    failed: list[tuple[str, int, str]] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)

    @property
    def trials_per_second(self) -> float:
        return self.recorded / self.seconds if self.seconds > 0 else 0.0


# One task: (object folder, primitive, trial, seed, ArticulationSim options); one result: (record or None, error).
_Task = tuple[str, str, int, int, dict]
_LOADED: dict[str, tuple[ArticulatedObject, LinkMeshes] | Exception] = {}


def _run_trial(task: _Task) -> tuple[dict | None, str | None]:
    """Draw and simulate one trial (in a worker process, or in the caller's with one worker)."""
    folder, primitive, trial, seed, options = task
    try:
        if folder not in _LOADED:
            try:
                obj = read_partnet(folder)
                _LOADED[folder] = (obj, LinkMeshes(obj))
            except Exception as exc:  # noqa: BLE001  # kept, so each of its trials names the same cause quickly
                _LOADED[folder] = exc
        loaded = _LOADED[folder]
        if isinstance(loaded, Exception):
            raise loaded
        obj, meshes = loaded
        t = sample_trial(obj, meshes, primitive, trial, seed=seed)
        r = ArticulationSim(obj, **options).interact(t.point, t.direction, t.up, primitive, qpos=t.qpos,
                                                     target_link=t.target_link)
        return {**r.to_dict(), "trial": trial, "seed": seed}, None
    except Exception as exc:  # noqa: BLE001  # one trial's failure, whatever SAPIEN raises, must not end the run
        return None, str(exc) if isinstance(exc, AffvizError) else f"{type(exc).__name__}: {exc}"


def _pending(done: Sequence[dict], trials: int) -> list[int]:
    """The trial indices of ``range(trials)`` a file of ``done`` records still lacks (records without a trial
    index, written by other code, count towards the total)."""
    have = {r["trial"] for r in done if isinstance(r.get("trial"), int)}
    todo = [k for k in range(trials) if k not in have]
    return todo[:max(0, trials - len(done))]


def simulate(dataset: ArticulatedDataset | str | os.PathLike, primitive: str, *, trials: int, workers: int = 1,
             seed: int = 0, objects: Iterable[str] | None = None, move_steps: int = 300, settle_steps: int = 100,
             progress: bool = True, say: Callable[[str], None] | None = None) -> SimulateReport:
    """Record ``trials`` trials of ``primitive`` per object (all, or ``objects``), resuming what is recorded.

    ``workers``: processes that simulate (spawned; the caller's process writes). ``move_steps`` / ``settle_steps``:
    ``ArticulationSim``'s (fewer: faster, coarser). ``say``: where warnings go (default: stderr, above the bar).
    Raises ``AffvizError`` before anything is written for an unknown primitive, object, or an object that does not
    read; a failing trial is reported in ``SimulateReport.failed`` and the run goes on.
    """
    check_primitive(primitive)
    if trials < 0 or workers < 1 or seed < 0:
        raise AffvizError(f"trials={trials}, workers={workers}, seed={seed}: trials and seed must be >= 0 and "
                          "workers >= 1")
    ds = dataset if isinstance(dataset, ArticulatedDataset) else ArticulatedDataset(dataset)
    ids = list(dict.fromkeys(objects)) if objects is not None else list(ds.ids)   # once each
    for object_id in ids:
        ds.object(object_id)     # a bad folder stops the run here, before anything is written
    options = {"move_steps": move_steps, "settle_steps": settle_steps}
    _LOADED.clear()   # the files may have changed since an earlier call in this process
    with _RunLock(ds.folder, primitive):   # taken before the records are counted: a second run cannot plan the same
        return _record(ds, ids, primitive, trials=trials, workers=workers, seed=seed, options=options,
                       progress=progress, say=say)


class _RunLock:
    """One ``simulate`` of a primitive at a time per dataset (``D/.affviz/simulate-<primitive>.lock``, flock): two
    runs would both record the trials they found missing."""

    def __init__(self, folder: Path, primitive: str):
        self.path = folder / ".affviz" / f"simulate-{primitive}.lock"

    def __enter__(self) -> _RunLock:
        import fcntl

        try:
            self.path.parent.mkdir(exist_ok=True)
            self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise WriteError(f"cannot create the run's lock file: {exc.strerror or exc}", file=self.path,
                             fix="make the dataset folder writable") from exc
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            raise AffvizError(f"another `affviz simulate --primitive {self.path.stem[len('simulate-'):]}` is "
                              "recording into this dataset", file=self.path,
                              fix="wait for it to end (or stop it; what it recorded is kept), then run again") from None
        return self

    def __exit__(self, *exc: object) -> None:
        os.close(self.fd)   # closing releases the lock


def _record(ds: ArticulatedDataset, ids: list[str], primitive: str, *, trials: int, workers: int, seed: int,
            options: dict, progress: bool, say: Callable[[str], None] | None) -> SimulateReport:
    """``simulate`` once its input is checked and the run's lock is held."""
    from tqdm import tqdm

    report = SimulateReport(primitive)
    plan: list[tuple[str, list[int]]] = []
    for object_id in ids:
        done = ds.records(object_id, primitive)
        todo = _pending(done, trials)
        report.already += len(done)
        if todo:
            plan.append((object_id, todo))
    total = sum(len(todo) for _, todo in plan)
    bar = tqdm(total=total, desc=f"simulate {primitive}", unit="trial", file=sys.stderr, dynamic_ncols=True,
               disable=not progress or not total)
    say = say or (lambda msg: bar.write(msg, file=sys.stderr))
    tasks = [(str(ds.object_folder(o)), primitive, k, seed, options) for o, todo in plan for k in todo]
    owner = [(o, k) for o, todo in plan for k in todo]
    failures_shown: set[str] = set()
    start = time.perf_counter()
    logs: dict[str, InteractionLog] = {}
    results = _results(tasks, workers)
    try:
        for object_id, k in owner:
            try:
                record, error = next(results)
            except BrokenProcessPool as exc:
                raise AffvizError(f"a simulation worker died (a crash inside SAPIEN?) running object {object_id} "
                                  f"trial {k} or one after it; the {report.recorded} trials recorded are kept",
                                  fix="run again to resume; with --workers 1 the crash shows its own message") from exc
            if record is not None:
                if object_id not in logs:
                    logs[object_id] = InteractionLog(ds.interactions_file(object_id, primitive))
                    report.files.append(logs[object_id].path)
                logs[object_id].append(record)
                report.recorded += 1
                report.successes += bool(record["success"])
            else:
                report.failed.append((object_id, k, error or "?"))
                if object_id not in failures_shown:   # one message per object: a broken object fails every trial
                    failures_shown.add(object_id)
                    say(f"affviz: warning: object {object_id} trial {k} failed, nothing recorded for it: {error} "
                        "(running `affviz simulate` again retries the failed trials; further failures of this "
                        "object are counted at the end)")
            bar.update(1)
            bar.set_postfix(success=report.successes, failed=len(report.failed), refresh=False)
    except KeyboardInterrupt:
        say(f"affviz: stopped; the {report.recorded} trials recorded are kept — run the same command to resume")
        raise
    finally:
        report.seconds = time.perf_counter() - start
        results.close()   # stops the workers
        bar.close()
        for log in logs.values():
            log.close()
    return report


def _results(tasks: list[_Task], workers: int,
             run: Callable[[_Task], tuple[dict | None, str | None]] = _run_trial,
             ) -> Generator[tuple[dict | None, str | None], None, None]:
    """Each task's result, in task order. A worker that dies (a segfault in the engine) raises
    ``BrokenProcessPool`` at its task instead of hanging the run; the results before it come first."""
    if workers == 1 or len(tasks) <= 1:
        yield from map(run, tasks)
        return
    ctx = multiprocessing.get_context("spawn")   # no fork: SAPIEN's PhysX state must not be copied into children
    with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=ctx) as pool:
        todo = iter(tasks)
        # A few tasks per worker in flight, not all of them: a long run would hold a future per trial.
        pending = deque(pool.submit(run, t) for t in itertools.islice(todo, 4 * workers))
        try:
            while pending:
                result = pending.popleft().result()
                for t in itertools.islice(todo, 1):
                    pending.append(pool.submit(run, t))
                yield result
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


def _t3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
