"""Several processes on one dataset (issue 10, items 2-4), with real processes: no acknowledged save lost when they
rewrite one file, no stale save accepted from another process's view, no old pending edit replayed over newer work.
"""
import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import affviz
from affviz.core.errors import ConflictError
from tests.fixtures import affordancenet as fx_an, laso as fx_laso, native as fx_native
from tests.hang import HANG_S

# Child: open the dataset, say "ready", wait for the go file, save `rounds` edits of its channel, "ack k" after each.
SAVER = textwrap.dedent("""
    import os, sys, time, numpy as np, affviz
    root, sid, aff, go = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[6]
    proc, rounds = int(sys.argv[4]), int(sys.argv[5])
    ds = affviz.open_dataset(root)
    n = ds.sample(sid).num_points
    print("ready", flush=True)
    while not os.path.exists(go):
        time.sleep(0.002)
    for k in range(rounds):
        ds.save_labels(sid, aff, np.random.default_rng(proc * 1000 + k).random(n).astype(np.float32),
                       author=f"proc{proc}", note=str(k))
        print("ack", k, flush=True)
""")


def _values(proc: int, k: int, n: int) -> np.ndarray:
    return np.random.default_rng(proc * 1000 + k).random(n).astype(np.float32)


def _run_children(root: Path, jobs: list[tuple[str, str]], rounds: int, tmp_path: Path) -> list[int]:
    """Start one process per (sample, affordance), release them together; the last acked round of each."""
    go = tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", SAVER, str(root), sid, aff, str(i), str(rounds), str(go)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i, (sid, aff) in enumerate(jobs)]
    for p in procs:
        assert p.stdout.readline().strip() == "ready", p.stderr.read()
    go.touch()
    acked = []
    for p in procs:
        out, err = p.communicate(timeout=HANG_S)
        assert p.returncode == 0, err
        acked.append(max(int(line.split()[1]) for line in out.splitlines() if line.startswith("ack")))
    return acked


def _laso_mask(root: Path, sid: str, aff: str) -> np.ndarray:
    """The mask of (sample, affordance) as anno_{split}.pkl holds it, read with plain pickle."""
    from affviz.core.affordances import canonical

    split, shape = sid.split("/", 1)
    anno = fx_laso.load(root / f"anno_{split}.pkl")
    return next(e["mask"] for e in anno if e["shape_id"] == shape and canonical(e["affordance"]) == aff)


def _pick(ds, count: int, prefix: str = "") -> list[tuple[str, str]]:
    """``count`` channels of different samples that live in one file (same split)."""
    out = []
    for s in ds:
        if s.id.startswith(prefix) and (s.labels or ds.format == "affviz"):   # native samples take new channels
            out.append((s.id, sorted(s.labels)[0] if s.labels else "grasp"))
    assert len(out) >= count, f"the fixture has only {len(out)} samples under {prefix!r}"
    return out[:count]


CASES = {
    "laso": (lambda root: fx_laso.make_laso(root), "train/"),
    "affordancenet": (lambda root: fx_an.make_affordancenet(root), "train/"),
    "affviz": (lambda root: fx_native.build_native(root), ""),
}


@pytest.mark.parametrize("fmt", list(CASES))
def test_four_processes_saving_different_samples_of_one_file_lose_nothing(tmp_path, fmt):
    build, prefix = CASES[fmt]
    root = tmp_path / fmt
    build(root)
    with affviz.open_dataset(root) as ds:
        jobs = _pick(ds, 4, prefix)
        n = {sid: ds[sid].num_points for sid, _ in jobs}
    acked = _run_children(root, jobs, 15, tmp_path)
    assert acked == [14] * 4
    with affviz.open_dataset(root) as ds:
        assert ds.unsaved == []
        assert len(ds.history()) == 60 and {e.status for e in ds.history()} == {"written"}
        for i, (sid, aff) in enumerate(jobs):
            np.testing.assert_array_equal(ds[sid].labels[aff], _values(i, 14, n[sid]),
                                          err_msg=f"process {i}'s last acknowledged save of {sid} is lost")
    if fmt == "laso":  # and in the file itself, read with plain pickle
        for i, (sid, aff) in enumerate(jobs):
            np.testing.assert_array_equal(_laso_mask(root, sid, aff), _values(i, 14, n[sid]))


def test_first_saves_of_a_plain_folder_from_four_processes_leave_no_orphan_files(tmp_path):
    root = tmp_path / "plain"
    fx_native.build_plain(root)
    with affviz.open_dataset(root) as ds:
        assert not (root / "affviz.json").exists()
        jobs = [(sid, "grasp") for sid in ds.ids[:4]]
        n = {sid: ds[sid].num_points for sid, _ in jobs}
    assert len(jobs) == 4
    _run_children(root, jobs, 3, tmp_path)
    manifest = json.loads((root / "affviz.json").read_text())
    named = {s.get("labels") for s in manifest["samples"]} | {s.get("points") for s in manifest["samples"]}
    for folder in ("labels", "points"):
        for f in (p for p in (root / folder).rglob("*") if p.is_file()):
            assert f.relative_to(root).as_posix() in named, f"{f} is not named by the manifest (an orphan)"
    with affviz.open_dataset(root) as ds:
        for i, (sid, aff) in enumerate(jobs):
            np.testing.assert_array_equal(ds[sid].labels[aff], _values(i, 2, n[sid]))


# --- 3. stale saves from another process ---------------------------------------------------------------------
SAVE_ONCE = textwrap.dedent("""
    import sys, numpy as np, affviz
    root, sid, aff, seed = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
    ds = affviz.open_dataset(root)
    e = ds.save_labels(sid, aff, np.random.default_rng(seed).random(ds.sample(sid).num_points).astype(np.float32),
                       author="A", write=len(sys.argv) < 6)
    print(e.id, flush=True)
    if len(sys.argv) > 5:
        import os; os._exit(0)   # "killed" between the journal and the file write
""")


def _save_in_child(root, sid, aff, seed, *, die_before_writing=False) -> int:
    args = [sys.executable, "-c", SAVE_ONCE, str(root), sid, aff, str(seed)] + (["die"] if die_before_writing else [])
    out = subprocess.run(args, capture_output=True, text=True, timeout=HANG_S)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.split()[0])


def test_a_view_opened_before_another_process_saved_shows_its_save_and_cannot_overwrite_it(tmp_path):
    from affviz.app.edit_controller import EditController

    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    ds = affviz.open_dataset(root)              # server B, opened before A saves
    sid = ds.ids[0]
    aff = sorted(ds[sid].labels)[0]
    tab_sample = ds.sample(sid)                 # what B's tab shows (cached)
    version_b = ds.label_version(sid, aff)
    a_id = _save_in_child(root, sid, aff, 7)    # server A saves
    a_values = _values_seed(7, tab_sample.num_points)
    # B's cache follows the journal: the sample now shows A's labels.
    np.testing.assert_array_equal(ds.sample(sid).labels[aff], a_values)
    assert ds.label_version(sid, aff) == a_id
    # B's tab began editing from the view it drew before A's save: the start values are A's, with A's version.
    ctl = EditController(ds, key="tab-b")
    ctl.open(tab_sample, aff, np.asarray(tab_sample.points))
    np.testing.assert_array_equal(ctl.values, a_values)
    assert ctl.base_version == a_id
    # A save from B's old version is refused; nothing of A's edit is lost.
    with pytest.raises(ConflictError):
        ds.save_labels(sid, aff, np.zeros(tab_sample.num_points), expected_version=version_b)
    ds.close()
    with affviz.open_dataset(root) as fresh:
        np.testing.assert_array_equal(fresh[sid].labels[aff], a_values)


def _values_seed(seed, n):
    return np.random.default_rng(seed).random(n).astype(np.float32)


RACER = textwrap.dedent("""
    import os, sys, time, numpy as np, affviz
    from affviz.core.errors import ConflictError
    root, sid, aff, base, go, seed = sys.argv[1:7]
    ds = affviz.open_dataset(root)
    n = ds.sample(sid).num_points
    print("ready", flush=True)
    while not os.path.exists(go):
        pass
    try:
        ds.save_labels(sid, aff, np.full(n, int(seed) / 10, np.float32), expected_version=int(base))
        print("accepted", flush=True)
    except ConflictError:
        print("conflict", flush=True)
""")


def test_two_processes_saving_from_one_base_version_never_both_succeed(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    with affviz.open_dataset(root) as ds:
        sid = ds.ids[0]
        aff = sorted(ds[sid].labels)[0]
    outcomes = []
    for trial in range(12):
        with affviz.open_dataset(root) as ds:
            base = ds.label_version(sid, aff)
        go = tmp_path / f"go{trial}"
        procs = [subprocess.Popen([sys.executable, "-c", RACER, str(root), sid, aff, str(base), str(go), str(k + 1)],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for k in range(2)]
        for p in procs:
            assert p.stdout.readline().strip() == "ready"
        go.touch()
        results = []
        for p in procs:
            out, err = p.communicate(timeout=HANG_S)
            assert p.returncode == 0, err
            results.append(out.strip())
        outcomes.append(sorted(results))
    assert all(r == ["accepted", "conflict"] for r in outcomes), outcomes


# --- 4. crash replay never overrides newer work ------------------------------------------------------------
@pytest.mark.parametrize("newer_written", [True, False])
def test_an_old_pending_edit_is_not_replayed_over_a_newer_save(tmp_path, newer_written):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    server = affviz.open_dataset(root)          # a long-running process, opened first
    sid = server.ids[0]
    aff = sorted(server[sid].labels)[0]
    n = server[sid].num_points
    old_id = _save_in_child(root, sid, aff, 1, die_before_writing=True)   # journaled, never written
    newer = np.full(n, 0.25, np.float32)
    edit = server.save_labels(sid, aff, newer, author="B", write=newer_written)   # newer, acknowledged
    assert edit.id > old_id
    server.close()
    with affviz.open_dataset(root) as ds:
        np.testing.assert_array_equal(ds[sid].labels[aff], newer)
        ds.flush()
    with affviz.open_dataset(root) as ds:
        np.testing.assert_array_equal(ds[sid].labels[aff], newer)
        assert ds.unsaved == []
    np.testing.assert_array_equal(_laso_mask(root, sid, aff), newer)


def test_the_viewer_hears_of_a_save_made_by_another_process(tmp_path):
    """Tabs of one server are told of another process's save (another `affviz serve`, a script), as of a save made
    by a tab of their own, so their views redraw and edits begun before it conflict instead of overwriting it."""
    from affviz.app.server import App

    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    app = App(affviz.open_dataset(root), [])
    heard = []

    class Tab:   # the part of a tab the app talks to: its editor's on_saved_elsewhere
        class editor:
            on_saved_elsewhere = staticmethod(lambda sid, aff, what: heard.append((sid, aff, what)))

    app.tabs[1] = Tab()
    app.follow_journal(every=0.1)
    sid = app.dataset.ids[0]
    aff = sorted(app.dataset[sid].labels)[0]
    app.dataset.save_labels(sid, aff, np.zeros(app.dataset[sid].num_points))   # this process: not re-announced
    edit_id = _save_in_child(root, sid, aff, 3)
    deadline = time.monotonic() + HANG_S  # a hang guard
    while not heard and time.monotonic() < deadline:
        time.sleep(0.05)
    assert heard and all(h[:2] == (sid, aff) for h in heard) and len(heard) == 1
    assert f"version {edit_id}" in heard[0][2] and "A" in heard[0][2]
