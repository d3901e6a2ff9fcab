"""Recording Where2Act trials (issue 13, Deliver 2 and 3, and the bad-input acceptance): ``affviz simulate`` writes
one whole JSON line per trial, a killed run resumes to the same records as an unstopped one (in parallel too), a torn
line is skipped and never counted, an unknown primitive writes nothing, a SAPIEN failure names the object and trial
and loses nothing; the actionability ground truth drawn from the trials is high at the drawer's handle, 0 on the body.

Fast physics throughout (``--move-steps 60 --settle-steps 20``): these tests check the records, not the physics.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest

from affviz import cli
from affviz.articulated.actionability import (actionability, read_actionability, stored_labels,
                                              write_actionability)
from affviz.articulated.dataset import ArticulatedDataset, TornLineWarning
from affviz.articulated.record import InteractionLog, sample_trial, simulate
from affviz.articulated.sim import ArticulationSim, Interaction
from affviz.core.errors import AffvizError
from tests.hang import HANG_S
from tests.test_articulated_partnet import DRAWER_HANDLE_POINT, SIDE_POINT, write_cabinet
from tests.test_articulated_record_helpers import die_at_trial_1

FAST = ["--move-steps", "60", "--settle-steps", "20"]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")])}


def _dataset(folder, ids=("40417",)):
    for i in ids:
        write_cabinet(folder / i)
    return folder


def _simulate(folder, *extra, check=True):
    cmd = [sys.executable, "-m", "affviz", "simulate", str(folder), "--primitive", "pulling", *FAST, *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=HANG_S, check=check, env=ENV)


def test_simulated_trials_read_back_identically_and_a_rerun_adds_nothing(tmp_path):
    d = _dataset(tmp_path / "D", ("40417", "7128"))
    run = _simulate(d, "--trials", "4", "--seed", "3")
    assert "recorded 8 pulling trials" in run.stderr and "simulate pulling" in run.stderr     # summary, bar
    ds = ArticulatedDataset(d)
    path = ds.interactions_file("40417", "pulling")
    assert path == d / "40417" / "interactions" / "pulling.jsonl"
    lines = path.read_text().splitlines()
    assert len(lines) == 4 and path.read_bytes().endswith(b"\n")
    records = ds.records("40417", "pulling")
    assert [r["trial"] for r in records] == [0, 1, 2, 3] and {r["seed"] for r in records} == {3}
    back = ds.interactions("40417", "pulling")
    assert [Interaction.from_dict(r).to_dict() for r in records] == [b.to_dict() for b in back]
    assert all(isinstance(b.point, tuple) and b.object_id == "40417" and b.primitive == "pulling" for b in back)
    # The trial is what the recipe draws for (object, primitive, trial, seed), and its joint state is recorded.
    obj = ds.object("40417")
    t = sample_trial(obj, ds.link_meshes("40417"), "pulling", 2, seed=3)
    assert back[2].point == t.point and back[2].direction == t.direction and back[2].target_link == t.target_link
    assert dict(zip(back[2].joint_names, back[2].qpos_before)) == pytest.approx(t.qpos)
    assert np.dot(t.direction, t.up) == pytest.approx(0.0, abs=1e-9)
    # As training samples: the points at each trial's recorded joint state, the action, the outcome.
    samples = list(ds.samples("40417", "pulling", n=2000, valid_only=False))
    assert len(samples) == 4
    for (points, point, direction, up, success), b in zip(samples, back):
        state = dict(zip(b.joint_names, b.qpos_before))
        assert np.array_equal(points, ds.surface("40417", state, n=2000)[0]) and points.dtype == np.float32
        assert np.allclose(point, b.point) and np.allclose(direction, b.direction) and np.allclose(up, b.up)
        assert success == b.success
        assert np.min(np.linalg.norm(points - point, axis=1)) < 0.05      # the acted point is on the posed object
    # The ground-truth label is written beside the trials.
    m = read_actionability(ds, "40417", "pulling")
    assert m.values.shape == (10000,) and 0.0 <= m.values.min() and m.values.max() <= 1.0
    again = _simulate(d, "--trials", "4", "--seed", "3")
    assert "recorded 0 pulling trials" in again.stderr and "8 were recorded before" in again.stderr
    assert path.read_text().splitlines() == lines


def test_the_recipe_acts_on_movable_parts_where_a_camera_could_see_them(tmp_path):
    ds = ArticulatedDataset(_dataset(tmp_path / "D"))
    obj, meshes = ds.object("40417"), ds.link_meshes("40417")
    trials = [sample_trial(obj, meshes, "pulling", k, seed=0) for k in range(200)]
    assert {t.target_link for t in trials} == {"link_0", "link_1"}               # never the fixed body
    states = [(t.qpos["joint_0"], t.qpos["joint_1"]) for t in trials]
    # Where2Act's states: all closed half the time, else each joint closed half the time: 5/8 all closed.
    assert 0.55 < np.mean([s == (0.0, 0.0) for s in states]) < 0.7 and sum(0 < s[0] < 0.3 for s in states) > 30
    assert all(0 <= a <= 0.3 and 0 <= b <= math.pi / 2 for a, b in states)
    # With everything closed only the fronts are exposed (x >= 0.2): never a drawer's inside or the door's back.
    closed = [t for t, s in zip(trials, states) if s == (0.0, 0.0)]
    assert all(t.point[0] >= 0.2 - 1e-9 for t in closed)
    # The gripper comes from outside: 15 cm back from the point along -direction is in front of the cabinet.
    assert all(t.point[0] - 0.15 * t.direction[0] > 0.2 for t in closed if abs(t.point[0] - 0.2) < 1e-9)
    assert all(abs(np.linalg.norm(t.up) - 1) < 1e-9 and abs(np.dot(t.up, t.direction)) < 1e-9 for t in trials)
    assert sample_trial(obj, meshes, "pulling", 7, seed=0) == trials[7]
    assert sample_trial(obj, meshes, "pulling", 7, seed=1) != trials[7]


def test_a_killed_run_resumes_to_the_records_of_an_unstopped_parallel_one(tmp_path):
    trials = "16"
    whole = _dataset(tmp_path / "whole")
    _simulate(whole, "--trials", trials, "--seed", "5", "--workers", "2")
    want = ArticulatedDataset(whole).records("40417", "pulling")
    assert [r["trial"] for r in want] == list(range(16))

    d = _dataset(tmp_path / "killed")
    path = d / "40417" / "interactions" / "pulling.jsonl"
    cmd = [sys.executable, "-m", "affviz", "simulate", str(d), "--primitive", "pulling", *FAST, "--trials", trials,
           "--seed", "5"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV,
                            start_new_session=True)
    deadline = time.monotonic() + HANG_S
    while not (path.exists() and path.read_bytes().count(b"\n") >= 3) and time.monotonic() < deadline:
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=HANG_S) == -signal.SIGKILL
    kept = path.read_bytes()
    assert kept.endswith(b"\n") and 3 <= kept.count(b"\n") < 16
    with open(path, "ab") as f:       # what a kill in the middle of a write leaves: part of a line
        f.write(b'{"object_id": "40417", "primitive": "pull')

    resumed = _simulate(d, "--trials", trials, "--seed", "5")
    torn_line = kept.count(b"\n") + 1
    assert f"{path}: line {torn_line} is a torn last line" in resumed.stderr
    with pytest.warns(TornLineWarning, match="not a whole JSON object"):   # kept in the file, on its own line
        got = ArticulatedDataset(d).records("40417", "pulling")
    assert got == want
    assert path.read_bytes().startswith(kept + b'{"object_id": "40417", "primitive": "pull\n')


def test_the_next_append_after_a_torn_line_starts_a_fresh_line(tmp_path):
    path = tmp_path / "interactions" / "pushing.jsonl"
    with InteractionLog(path) as log:
        log.append({"trial": 0})
    with open(path, "ab") as f:
        f.write(b'{"trial": 1, "po')
    with InteractionLog(path) as log:
        log.append({"trial": 1})
        log.append({"trial": 2})
    assert path.read_bytes() == b'{"trial":0}\n{"trial": 1, "po\n{"trial":1}\n{"trial":2}\n'


def test_an_unknown_primitive_is_a_clear_error_and_writes_nothing(tmp_path):
    d = _dataset(tmp_path / "D")
    before = sorted(p.relative_to(d) for p in d.rglob("*"))
    run = _simulate(d, "--primitive", "shoving", check=False)
    assert run.returncode == 2
    assert "affviz: error: no primitive 'shoving' — use one of pushing, pushing-up, pushing-left, pulling" in run.stderr
    assert sorted(p.relative_to(d) for p in d.rglob("*")) == before


def test_a_second_run_of_the_same_primitive_is_refused_while_one_records(tmp_path):
    from affviz.articulated.record import _RunLock

    d = _dataset(tmp_path / "D")
    with _RunLock(d, "pulling"):       # what a running `affviz simulate --primitive pulling` holds
        run = _simulate(d, "--trials", "2", check=False)
        assert run.returncode == 2
        assert "another `affviz simulate --primitive pulling` is recording into this dataset" in run.stderr
        assert not (d / "40417" / "interactions").exists()
        simulate(d, "pushing", trials=1, move_steps=60, settle_steps=20, progress=False)   # another primitive may
    simulate(d, "pulling", trials=1, move_steps=60, settle_steps=20, progress=False)       # and once it ended, this


def test_a_sapien_failure_mid_run_names_the_object_and_trial_and_loses_nothing(tmp_path, monkeypatch, capsys):
    d = _dataset(tmp_path / "D")
    real = ArticulationSim.interact
    calls = {"n": 0}

    def flaky(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("PhysX: simulation diverged")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(ArticulationSim, "interact", flaky)
    argv = ["simulate", str(d), "--primitive", "pulling", *FAST, "--trials", "5"]
    assert cli.main(argv) == 1
    err = capsys.readouterr().err
    assert "object 40417 trial 2 failed, nothing recorded for it: RuntimeError: PhysX: simulation diverged" in err
    assert "1 trial(s) failed and were not recorded" in err and "run the same command again" in err
    ds = ArticulatedDataset(d)
    assert [r["trial"] for r in ds.records("40417", "pulling")] == [0, 1, 3, 4]
    monkeypatch.setattr(ArticulationSim, "interact", real)
    assert cli.main(argv) == 0
    assert sorted(r["trial"] for r in ds.records("40417", "pulling")) == [0, 1, 2, 3, 4]


def test_a_worker_that_dies_stops_the_run_cleanly_instead_of_hanging_it(tmp_path, monkeypatch):
    from concurrent.futures.process import BrokenProcessPool

    from affviz.articulated import record

    tasks = [("folder", "pulling", k, 0, {}) for k in range(4)]
    with pytest.raises(BrokenProcessPool):
        list(record._results(tasks, 2, run=die_at_trial_1))

    def two_then_crash(tasks, workers):
        yield from ((record._run_trial(t)) for t in tasks[:2])
        raise BrokenProcessPool("a child process terminated abruptly")

    monkeypatch.setattr(record, "_results", two_then_crash)
    d = _dataset(tmp_path / "D")
    with pytest.raises(AffvizError, match=r"a simulation worker died \(a crash inside SAPIEN\?\) running object 40417 "
                                          r"trial 2 or one after it; the 2 trials recorded are kept — run again"):
        simulate(d, "pulling", trials=4, move_steps=60, settle_steps=20, progress=False)
    assert [r["trial"] for r in ArticulatedDataset(d).records("40417", "pulling")] == [0, 1]


def test_the_ground_truth_is_high_at_the_drawer_handle_and_zero_on_the_fixed_body(tmp_path):
    d = _dataset(tmp_path / "D")
    ds = ArticulatedDataset(d)
    report = simulate(ds, "pulling", trials=8, seed=1, move_steps=60, settle_steps=20, progress=False)
    assert report.recorded == 8 and not report.failed
    # Random trials seldom grasp a handle (Where2Act: ~1% of pulls succeed), so add aimed ones, as another tool would:
    # pulls at the handle with the drawer closed and half open, and pulls at the drawer's flat front.
    sim = ArticulationSim(ds.object("40417"), move_steps=60, settle_steps=20)
    handle = np.array(DRAWER_HANDLE_POINT)
    aimed = [sim.interact(handle + (q, dy, 0), (-1, 0, 0), up, "pulling", qpos={"joint_0": q}, target_link="link_0")
             for q in (0.0, 0.1) for dy, up in ((0.0, (0, 0, 1)), (0.03, (0, 0.2, 1)))]
    flat = [sim.interact((0.2, y, 0.7), (-1, 0, 0), (0, 0, 1), "pulling") for y in (0.18, 0.22)]
    assert all(r.success for r in aimed) and not any(r.success for r in flat)
    with InteractionLog(ds.interactions_file("40417", "pulling")) as log:
        for r in aimed + flat:
            log.append(r.to_dict())

    a = actionability(ds, "40417", "pulling", [handle, handle + (0.15, 0, 0), (0.2, 0.2, 0.7), SIDE_POINT],
                      links=["link_0", "link_0", "link_0", "link_2"])
    assert a.dtype == np.float32 and 0.0 <= a.min() and a.max() <= 1.0
    assert a[0] > 0.5 and a[2] < 0.1 and a[3] == 0.0
    opened = actionability(ds, "40417", "pulling", [handle + (0.15, 0, 0)], qpos={"joint_0": 0.15})
    assert opened[0] == pytest.approx(a[0], abs=1e-6)     # the handle is the handle, open or closed
    assert a[1] < a[0]                                    # closed drawer: 15 cm in front of the handle is air

    m = write_actionability(ds, "40417", "pulling", seed=2)
    back = read_actionability(ds, "40417", "pulling")
    assert back.path == d / "40417" / "actionability" / "pulling.npz"
    assert np.array_equal(back.values, m.values) and np.array_equal(back.points, m.points)
    assert back.points.dtype == np.float32 and back.values.dtype == np.float32 and back.trials == m.trials
    assert 0.0 <= back.values.min() and back.values.max() <= 1.0
    near_handle = (back.links == "link_0") & (np.linalg.norm(back.points - handle, axis=1) < 0.03)
    body = back.links == "link_2"
    assert near_handle.sum() > 5 and back.values[near_handle].mean() > 0.3
    assert back.values[body].max() == 0.0
    assert not list(d.glob("40417/actionability/.*"))      # no temp file left behind
    with zipfile.ZipFile(back.path) as z:                  # stored compressed, as the demo's (about 10x smaller)
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_DEFLATED}
    labels = stored_labels(ds, "40417")                    # the channels a viewer shows, named by the primitive
    assert list(labels) == ["pulling"] and np.array_equal(labels["pulling"].values, m.values)


def test_no_trial_recorded_is_named(tmp_path):
    ds = ArticulatedDataset(_dataset(tmp_path / "D"))
    with pytest.raises(AffvizError, match=r"pulling.jsonl: no valid pulling trial is recorded for object 40417 — run "
                                          r"`affviz simulate .* --primitive pulling` first"):
        actionability(ds, "40417", "pulling", [DRAWER_HANDLE_POINT])
