"""``affviz predict / eval --ray`` on a local Ray cluster of two worker processes: the same folder and the same table
as a local run, a rerun that goes on from a stopped one, and a run that survives one of its workers being killed.

The cluster is started once for the module. The data is the demo, cut to two objects (nine test tasks) so that each
run is short; the model is default-text, the real one. The workers import this module for the slow model below."""
from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from affviz.cli import main
from tests.hang import HANG_S

ray = pytest.importorskip("ray")

DEMO = Path(__file__).resolve().parent.parent / "static" / "demo"
KEEP = ("bottle_scopia_wine_bottle", "mug_scopia_cup")     # 5 + 4 test tasks
pytestmark = pytest.mark.usefixtures("one_torch_thread")    # the workers' one thread, here too


# ------------------------------------------------------------------------------------------------ a slow model
class _Slow:
    """default-text with a pause before each answer, so a run lasts long enough to kill a worker in it."""

    def __init__(self, inner, delay: float):
        self.inner, self.delay = inner, delay
        self.name, self.inputs = inner.name, inner.inputs

    def predict(self, points, **query):
        time.sleep(self.delay)
        return self.inner.predict(points, **query)


def slow_default_text(builds: str, delay: float = 1.0):
    """The factory of ``tests.test_ray:slow_default_text[builds=FILE]``: appends its process id to FILE each time it
    is built (once per worker, again when a killed worker is restarted)."""
    from affviz.models.registry import create_model

    model = _Slow(create_model("default-text"), float(delay))
    with open(builds, "a", encoding="utf-8") as f:
        f.write(f"{os.getpid()}\n")
    return model


def only_on(pid: int):
    """The factory of ``tests.test_ray:only_on[pid=PID]``: a model in process PID, the error of a missing checkpoint
    anywhere else (as on a worker whose machine lacks the file)."""
    from affviz.core.errors import AffvizError
    from tests.plugin_models import height

    if os.getpid() != int(pid):
        raise AffvizError("no such checkpoint on this machine", file="/nowhere/ckpt.pt", fix="put it on shared storage")
    return height()


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def cluster():
    """A local cluster with two CPUs: two worker processes (``--workers 2``)."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="warning")
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    """The demo with two of its objects: its own affviz.json, the demo's files linked."""
    out = tmp_path_factory.mktemp("small-demo")
    manifest = json.loads((DEMO / "affviz.json").read_text(encoding="utf-8"))
    manifest["samples"] = [s for s in manifest["samples"] if s["id"] in KEEP]
    classes = {s["class"] for s in manifest["samples"]}
    manifest["images"] = [im for im in manifest["images"] if im["class"] in classes]
    for name in ("points", "labels", "meshes", "images", "questions.csv", "knowledge.csv"):
        (out / name).symlink_to(DEMO / name)
    (out / "affviz.json").write_text(json.dumps(manifest), encoding="utf-8")
    return out


def run(*argv: str) -> str:
    """The CLI in this process (the driver of the module's cluster): its stdout; fails on a non-zero exit."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main([str(a) for a in argv])
    assert rc == 0, buf.getvalue()
    return buf.getvalue()


@pytest.fixture(scope="module")
def local_folder(small, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "preds"
    run("predict", small, "--model", "default-text", "--out", out)
    return out


@pytest.fixture(scope="module")
def local_eval(small, tmp_path_factory) -> tuple[str, list[dict]]:
    js = tmp_path_factory.mktemp("local-eval") / "eval.json"
    table = run("eval", small, "--model", "default-text", "--json", js)
    return table, json.loads(js.read_text(encoding="utf-8"))


def npys(folder: Path) -> dict[str, np.ndarray]:
    return {p.relative_to(folder).as_posix(): np.load(p) for p in sorted(folder.rglob("*.npy"))}


def same_evaluation(got: list[dict], want: list[dict]) -> None:
    for g, w in zip(got, want, strict=True):
        for key in ("rows", "tables", "skipped", "seeds", "split"):
            assert g[key] == w[key], key


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    """Where eval --ray keeps its answers while it runs ($AFFVIZ_CACHE)."""
    monkeypatch.setenv("AFFVIZ_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


# ------------------------------------------------------------------------------------------------ tests
def test_predict_on_ray_writes_the_local_folder_and_resumes(cluster, small, local_folder, tmp_path):
    out = tmp_path / "preds"
    said = run("predict", small, "--model", "default-text", "--out", out, "--ray", "--workers", "2",
               "--batch-size", "2")
    assert "wrote 9 predictions" in said
    got, want = npys(out), npys(local_folder)
    assert sorted(got) == sorted(want) and len(want) == 9
    for task, arr in want.items():
        assert got[task].dtype == np.float32 and np.array_equal(got[task], arr), task
    timing = {"started", "finished"}
    m_got = json.loads((out / "affviz-predictions.json").read_text(encoding="utf-8"))
    m_want = json.loads((local_folder / "affviz-predictions.json").read_text(encoding="utf-8"))
    assert {k: v for k, v in m_got.items() if k not in timing} == {k: v for k, v in m_want.items() if k not in timing}

    # A rerun finds every task done: nothing is sent to the cluster, nothing rewritten.
    one = next(out.rglob("*.npy"))
    before = one.stat().st_mtime_ns
    assert "wrote 9 predictions" in run("predict", small, "--model", "default-text", "--out", out, "--ray")
    assert one.stat().st_mtime_ns == before


def test_eval_on_ray_prints_the_local_table(cluster, small, local_eval, tmp_path, cache):
    js = tmp_path / "eval.json"
    table = run("eval", small, "--model", "default-text", "--ray", "--workers", "2", "--json", js)
    assert table == local_eval[0]
    same_evaluation(json.loads(js.read_text(encoding="utf-8")), local_eval[1])
    assert not any(cache.rglob("*.npy")), "the resume folder is removed once the table is made"


def test_eval_on_ray_goes_on_from_a_stopped_run(cluster, small, local_eval, tmp_path, cache, capsys):
    from affviz.cluster import RayRunner, resume_folder
    from affviz.evaluation import protocol_seeds
    from affviz.formats import open_dataset

    ds = open_dataset(small)
    seeds = protocol_seeds(ds.format)
    folder, key = resume_folder("default-text", small, format=ds.format, setting=None, seeds=seeds, options={})
    assert folder.is_relative_to(cache)
    with RayRunner(None, spec="default-text", root=small, format=ds.format, workers=2, batch_size=1,
                   resume=folder, resume_key=key) as runner:
        answers = runner(ds.tasks(), seeds)
        first = [next(answers) for _ in range(3)]       # then the run is stopped
        answers.close()
    assert len(list(folder.rglob("*.npy"))) >= 3
    js = tmp_path / "eval.json"
    table = run("eval", small, "--model", "default-text", "--ray", "--workers", "2", "--json", js)
    assert f"tasks answered by the stopped run kept in {folder}" in capsys.readouterr().err
    assert table == local_eval[0]
    same_evaluation(json.loads(js.read_text(encoding="utf-8")), local_eval[1])
    assert all(pred is not None for _, pred, _ in first) and not folder.exists()


def test_a_killed_worker_s_tasks_run_again_and_the_table_is_the_same(cluster, small, local_eval, tmp_path, cache):
    builds = tmp_path / "builds.txt"
    spec = f"tests.test_ray:slow_default_text[builds={builds}]"
    killed: list[int] = []

    def kill_one_worker() -> None:
        """Once both workers are built and a first answer is kept, SIGKILL one of them."""
        deadline = time.monotonic() + HANG_S
        while time.monotonic() < deadline:
            workers = [int(p) for p in builds.read_text().split()] if builds.exists() else []
            workers = [p for p in dict.fromkeys(workers) if p != os.getpid()]
            if len(workers) >= 2 and any(cache.rglob("*.npy")):
                os.kill(workers[0], signal.SIGKILL)
                killed.append(workers[0])
                return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_worker, daemon=True)
    killer.start()
    js = tmp_path / "eval.json"
    run("eval", small, "--model", spec, "--ray", "--workers", "2", "--batch-size", "1", "--json", js)
    killer.join(HANG_S)
    assert killed, "no worker was killed: the run ended before both workers answered"
    pids = [int(p) for p in builds.read_text().split() if int(p) != os.getpid()]
    assert len(set(pids)) == 3 and killed[0] in pids, "the killed worker was started again (a new process)"
    same_evaluation(json.loads(js.read_text(encoding="utf-8")), local_eval[1])


def test_ray_options_are_refused_where_they_do_not_apply(small, tmp_path, capsys):
    def error(*argv: str) -> str:
        assert main([str(a) for a in argv]) == 2
        return capsys.readouterr().err

    assert "--workers is the number of Ray workers" in error("predict", small, "--model", "default-text", "--out",
                                                             tmp_path / "p", "--workers", "2")
    assert "not --settings, --noise-sweep" in error("eval", small, "--model", "default-text", "--ray",
                                                    "--noise-sweep")
    # A closed port on this machine: refused at once (Ray itself would retry for minutes), nothing started.
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert f"nothing answers at --ray 127.0.0.1:{port}" in error("eval", small, "--model", "default-text", "--ray",
                                                                 f"127.0.0.1:{port}")
    assert not (tmp_path / "p").exists()


def test_a_model_that_cannot_be_built_on_the_workers_is_a_clear_error(cluster, small, tmp_path, capsys):
    out = tmp_path / "preds"
    rc = main(["predict", str(small), "--model", f"tests.test_ray:only_on[pid={os.getpid()}]", "--out", str(out),
               "--ray", "--workers", "1"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == ("affviz: error: a Ray worker could not start: /nowhere/ckpt.pt: no such checkpoint on this "
                   "machine — put it on shared storage"), err
    assert not list(out.rglob("*.npy"))
