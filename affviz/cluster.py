"""``affviz eval / predict --ray``: the tasks run on a Ray cluster, the tables and prediction folders are made here.

:class:`RayRunner` is a runner of :func:`affviz.evaluation.run_tasks` (``runner(tasks, seeds)`` yields ``(task id,
prediction, reason)`` as answers arrive). It sends the task ids through Ray Data's ``map_batches`` to a fixed pool of
actors (:class:`TaskWorker`): each opens the dataset and builds the model once, from the same spec the command line
got, then answers batches of tasks with the very ``run_tasks`` a local run uses — so a task's prediction is the same
float32 array, made with the same seeds and the same batch path, wherever it ran. The driver reads the samples again
for the metrics (``run_tasks`` does that), writes the files and prints the tables, so the outputs are those of a local
run.

Where things must be: the dataset, checkpoints, prediction folders and model option files are opened by the workers
by path, so they must be reachable at the same path on every machine (shared storage); affviz and its dependencies
must be installed on every machine. A worker starts in the driver's working folder when it has one at that path, so
relative paths and ``module:factory`` models in the spec resolve as they do here.

Failures: a worker process that dies (killed, out of memory, its machine gone) is restarted by Ray and its batch is
run again — Ray Data's actor pools restart actors and retry their tasks without limit by default (``max_restarts``
and ``max_task_retries`` of -1), which ``affviz`` keeps. Answers are deduplicated by task id, so a batch run twice
counts once. A task the model cannot answer comes back with its reason, as locally.

Resuming: ``predict --ray`` skips the tasks already in its folder (``save_predictions``' own resume). ``eval --ray``
keeps each answer in a resume folder (:func:`resume_folder`, keyed by everything that decides the answers) while it
runs, and a rerun of the same command answers those tasks from it; the folder is removed once the table is made.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

from affviz.core.errors import AffvizError
from affviz.core.sample import Task
from affviz.paths import user_cache

LOCAL = "local"     # ``--ray`` without an address: start a cluster on this machine
RESUME_KEY = "affviz-ray-run.json"


def _ray():
    try:
        import ray
        import ray.data
    except ImportError:
        raise AffvizError("--ray needs Ray (with Ray Data), which is not installed",
                          fix="pip install 'affviz[cluster]' (or pip install 'ray[data]') on every machine") from None
    return ray


def connect(address: str | None, *, workers: int | None = None) -> bool:
    """Connect this process to a Ray cluster: ``address`` None or ``"local"`` starts one on this machine with
    ``workers`` CPUs (default: all of them); ``"auto"``, ``HOST:PORT`` or ``ray://HOST:PORT`` joins a running one.
    Already connected (a test's cluster, a second model): nothing changes. True when this call started or joined it,
    so the caller should :func:`disconnect` when done."""
    ray = _ray()
    if ray.is_initialized():
        return False
    import logging

    if workers is not None and workers < 1:
        raise AffvizError(f"--workers must be at least 1, got {workers}")
    kwargs: dict = {"logging_level": logging.WARNING, "include_dashboard": False}
    if address in (None, LOCAL):
        kwargs.update(address="local", num_cpus=workers or os.cpu_count() or 1)
    else:
        check_reachable(address)
        kwargs.update(address=address)
    try:
        ray.init(**kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise AffvizError(f"cannot reach the Ray cluster at {address!r}: {exc}",
                          fix="start it with `ray start --head` (then --ray auto on that machine, or --ray HEAD:6379 "
                              "on a machine that ran `ray start --address=HEAD:6379`), or give --ray alone for a "
                              "cluster on this machine") from None
    return True


def check_reachable(address: str) -> None:
    """For ``HOST:PORT``: an AffvizError at once when nothing listens there (Ray itself retries for minutes);
    other addresses (``local``, ``auto``, ``ray://``) are left to Ray."""
    import socket

    host, _, port = address.rpartition(":")
    if "://" in address or not host or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=10).close()
    except OSError as exc:
        raise AffvizError(f"nothing answers at --ray {address} ({exc})",
                          fix="start the head with `ray start --head --port=PORT` there, check the host and port, "
                              "or give --ray alone for a cluster on this machine") from None


def disconnect() -> None:
    ray = _ray()
    if ray.is_initialized():
        ray.shutdown()


def _absolute(path: Path | str | None) -> str | None:
    return None if path is None else str(Path(path).expanduser().resolve())


def worker_spec(spec: str):
    """The spec as the workers get it: a :class:`~affviz.models.registry.ModelSpec` with its checkpoint or
    prediction folder made absolute (a worker's working folder may be another)."""
    import dataclasses

    from affviz.models.registry import ModelSpec

    parsed = ModelSpec.parse(spec)
    if parsed.predictions is not None:
        folder = parsed.predictions.expanduser().resolve()
        return dataclasses.replace(parsed, predictions=folder, name=str(folder))
    if parsed.checkpoint is not None:
        return dataclasses.replace(parsed, checkpoint=parsed.checkpoint.expanduser().resolve())
    return parsed


class TaskWorker:
    """One Ray actor: the dataset and the model, opened once; each call answers a batch of task ids.

    A batch is ``{"task": ids}``; the answer ``{"task": ids, "pred": float32 bytes, "reason": text}`` (``""`` for a
    task answered, no bytes for one skipped) — raw bytes, so the array arrives bit for bit."""

    def __init__(self, *, spec, root: str, format: str | None, setting: str | None,  # noqa: A002
                 options: Mapping[str, str], seeds: Sequence[int], batch_size: int, workdir: str | None,
                 points_of: Callable | None = None):
        if workdir and os.path.isdir(workdir):
            os.chdir(workdir)    # relative paths and module:factory specs resolve as on the driver
        from affviz.formats import open_dataset
        from affviz.models.registry import open_model

        opts = {} if setting is None else {"setting": setting}
        self.ds = open_dataset(root, format=format, **opts)
        self.model = open_model(spec, options={k: Path(v) for k, v in options.items()})
        self.tasks = {t.id: t for t in self.ds.tasks()}
        self.seeds = tuple(int(s) for s in seeds)
        self.batch_size = batch_size
        self.points_of = points_of

    def __call__(self, batch: dict) -> dict:
        from affviz.evaluation import run_tasks

        ids = [str(i) for i in batch["task"]]
        tasks = [self.tasks[i] for i in ids]
        answers = {task.id: (pred, reason) for task, _sample, pred, reason in
                   run_tasks(self.ds, self.model, tasks, seeds=self.seeds, progress=False,
                             batch_size=self.batch_size, points_of=self.points_of)}
        preds = np.empty(len(ids), dtype=object)
        preds[:] = [b"" if answers[i][0] is None else np.ascontiguousarray(answers[i][0], np.float32).tobytes()
                    for i in ids]
        return {"task": np.array(ids, dtype=object), "pred": preds,
                "reason": np.array([answers[i][1] or "" for i in ids], dtype=object)}


def resume_folder(spec: str, root: Path | str, *, format: str | None, setting: str | None,  # noqa: A002
                  seeds: Sequence[int], options: Mapping[str, object] | None = None,
                  base: Path | None = None) -> tuple[Path, dict]:
    """Where ``eval --ray`` keeps its answers while it runs, and the key they were made under: the model spec with
    its checkpoint's size and modification time, the dataset, setting, seeds, model options and affviz's version
    (a new checkpoint, another dataset or other seeds is another folder). Under ``$AFFVIZ_CACHE`` or
    ``~/.cache/affviz`` (``$XDG_CACHE_HOME``), in ``ray-eval/``."""
    from affviz import __version__

    ws = worker_spec(spec)
    ckpt = None
    if ws.checkpoint is not None and ws.checkpoint.is_file():
        st = ws.checkpoint.stat()
        ckpt = [str(ws.checkpoint), st.st_size, st.st_mtime_ns]
    key = {"spec": str(spec), "checkpoint": ckpt, "dataset": _absolute(root), "format": format, "setting": setting,
           "seeds": [int(s) for s in seeds], "options": {k: _absolute(str(v)) for k, v in (options or {}).items()},
           "affviz": __version__}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:16]
    return (Path(base) if base is not None else user_cache()) / "ray-eval" / digest, key


class RayRunner:
    """Runs ``spec`` on the tasks of the dataset at ``root`` on a Ray cluster: a runner of
    :func:`affviz.evaluation.run_tasks` (``runner(tasks, seeds)`` yields ``(task id, prediction or None, reason or
    None)`` as answers arrive).

    ``address``: None or ``"local"`` starts a cluster on this machine with ``workers`` CPUs; ``"auto"``,
    ``HOST:PORT`` or ``ray://HOST:PORT`` joins one (:func:`connect`). ``workers``: actors, one CPU and one model
    each (default: every CPU of the cluster). ``batch_size``: tasks per actor call and passes per model call, as
    ``--batch-size``. ``options``: the command line's model options. ``resume``: a folder that keeps each answer
    (see :func:`resume_folder`); tasks found there are answered from it. Use as a context manager, or call
    :meth:`close`: a cluster this runner started is shut down then.
    """

    def __init__(self, address: str | None, *, spec: str, root: Path | str, format: str | None = None,  # noqa: A002
                 setting: str | None = None, batch_size: int = 1, workers: int | None = None,
                 options: Mapping[str, object] | None = None, resume: Path | None = None,
                 resume_key: Mapping | None = None):
        if batch_size < 1:
            raise AffvizError(f"--batch-size must be at least 1, got {batch_size}")
        self.spec, self.root, self.format, self.setting = spec, Path(root), format, setting
        self.batch_size = batch_size
        self.options = {k: _absolute(str(v)) for k, v in (options or {}).items() if v is not None}
        self.resume, self.resume_key = (Path(resume) if resume is not None else None), dict(resume_key or {})
        self._owns = connect(address, workers=workers)
        ray = _ray()
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if workers is not None and workers > cpus:
            self.close()
            raise AffvizError(f"--workers {workers}, but the Ray cluster has {cpus} CPUs",
                              fix=f"give --workers {cpus} or fewer, or add machines (`ray start --address=...`)")
        self.workers = workers or max(cpus, 1)

    def __enter__(self) -> RayRunner:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._owns:
            disconnect()
            self._owns = False

    # ------------------------------------------------------------------------------------------------ resume
    def _open_resume(self, wanted: set[str]) -> dict[str, np.ndarray]:
        """The answers kept in the resume folder for ``wanted`` task ids; a folder made under another key is
        emptied first (it is affviz's own: it holds the key file)."""
        from affviz.models.predictions import PredictionFolder
        from affviz.store.atomic import write_bytes

        assert self.resume is not None
        keyfile = self.resume / RESUME_KEY
        if self.resume.is_dir() and any(self.resume.iterdir()):
            try:
                old = json.loads(keyfile.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                raise AffvizError("is not a resume folder of `affviz eval --ray` (no readable key file)",
                                  file=self.resume, fix="delete it, or choose another folder") from None
            if old == self.resume_key:
                folder = PredictionFolder(self.resume)
                found = {}
                for task_id in wanted & set(folder.task_ids):
                    try:
                        found[task_id] = folder.load(task_id)
                    except AffvizError:
                        continue     # a damaged answer is made again
                return found
            for p in self.resume.rglob("*.npy"):
                p.unlink()
        self.resume.mkdir(parents=True, exist_ok=True)
        write_bytes(keyfile, json.dumps(self.resume_key, indent=2).encode())
        return {}

    def clear_resume(self) -> None:
        """Remove the resume folder (after the table is made)."""
        import shutil

        if self.resume is not None and (self.resume / RESUME_KEY).is_file():
            shutil.rmtree(self.resume, ignore_errors=True)

    # ------------------------------------------------------------------------------------------------ running
    def __call__(self, tasks: Sequence[Task], seeds: Sequence[int], *,
                 points_of: Callable | None = None) -> Iterator[tuple[str, np.ndarray | None, str | None]]:
        from affviz.models.predictions import write_prediction

        ids = list(dict.fromkeys(t.id for t in tasks))
        kept = self.resume is not None and points_of is None    # a perturbed cloud's answer is not the task's
        done: set[str] = set()
        if kept:
            for task_id, pred in self._open_resume(set(ids)).items():
                done.add(task_id)
                yield task_id, pred, None
            if done:
                print(f"affviz: {len(done)} of {len(ids)} tasks answered by the stopped run kept in {self.resume}",
                      file=sys.stderr)
        todo = [i for i in ids if i not in done]
        if not todo:
            return
        for batch in self._batches(todo, seeds, points_of):
            for task_id, raw, reason in zip(batch["task"], batch["pred"], batch["reason"]):
                task_id = str(task_id)
                if task_id in done:      # a batch run again after its worker died
                    continue
                done.add(task_id)
                if reason:
                    yield task_id, None, str(reason)
                    continue
                pred = np.frombuffer(raw, dtype=np.float32).copy()
                if kept:
                    assert self.resume is not None
                    write_prediction(self.resume, task_id, pred)
                yield task_id, pred, None
        missing = [i for i in todo if i not in done]
        if missing:
            raise AffvizError(f"the Ray cluster returned no answer for {len(missing)} tasks, e.g. {missing[0]}",
                              fix="run the command again: the answers that came back are kept")

    def _batches(self, ids: list[str], seeds: Sequence[int], points_of: Callable | None) -> Iterator[dict]:
        """The workers' answers, batch by batch as they finish (in no particular order)."""
        import logging

        ray = _ray()
        logging.getLogger("ray.data").setLevel(logging.ERROR)   # its notes on starting and finishing each run
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False        # run_tasks shows one bar over the answers as they arrive
        ctx.print_on_execution_start = False
        ctx.execution_options.preserve_order = False
        # One block per actor call: a batch that is run again after its worker died is exactly one call's tasks.
        blocks = -(-len(ids) // self.batch_size)
        data = ray.data.from_items([{"task": i} for i in ids], override_num_blocks=blocks)
        answers = data.map_batches(
            TaskWorker, batch_size=None, batch_format="numpy", num_cpus=1,
            compute=ray.data.ActorPoolStrategy(size=min(self.workers, blocks)),
            fn_constructor_kwargs={"spec": worker_spec(self.spec), "root": _absolute(self.root),
                                   "format": self.format, "setting": self.setting, "options": self.options,
                                   "seeds": tuple(int(s) for s in seeds), "batch_size": self.batch_size,
                                   "workdir": os.getcwd(), "points_of": points_of})
        try:
            yield from answers.iter_batches(batch_size=None, batch_format="numpy")
        except Exception as exc:  # Ray wraps what a worker raised: show affviz's own message
            cause = _affviz_cause(exc)
            if cause is not None:
                raise cause from None
            raise


def _affviz_cause(exc: BaseException) -> AffvizError | None:
    """The AffvizError a worker raised, from inside Ray's wrappers (``cause``, ``__cause__``); None if none.

    A worker whose model could not be built (a checkpoint missing on its machine) dies in its constructor, and Ray
    keeps only the text of that error: its last ``affviz...Error: message`` line is the message."""
    import re

    seen: set[int] = set()
    todo: list[BaseException | None] = [exc]
    while todo:
        e = todo.pop()
        if e is None or id(e) in seen:
            continue
        seen.add(id(e))
        if isinstance(e, AffvizError):
            return e
        todo += [getattr(e, "cause", None), e.__cause__, e.__context__]
    said = re.findall(r"^affviz\.[\w.]*Error: (.+)$", str(exc), flags=re.MULTILINE)
    if said:
        return AffvizError(f"a Ray worker could not start: {said[-1]}")
    return None
