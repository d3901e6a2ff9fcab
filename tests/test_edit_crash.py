"""Killing a real ``affviz serve`` (SIGKILL) in the middle of a burst of edits loses no acknowledged stroke.

``tests/edit_crash_driver.py`` runs ``affviz serve`` and, from a thread inside it, paints strokes and saves now and
then through the same controller the browser's Edit panel uses, printing ``op``/``ack`` lines. After the kill a new
process must find, for every channel it touched, the values of its last acknowledged operation — as this session's
draft or, when there is no draft, as the saved labels — or those of the one operation in flight (journaled but not
yet acknowledged when the kill came). Every dataset file must still load with plain pickle, and hold what the
reopened dataset says once its journal is replayed. ``affviz serve`` defers and coalesces file rewrites
(``Dataset.coalesce_writes``), so the kill also lands between saves' acknowledgements and their rewrites; stopping
the server (SIGTERM, Ctrl+C) writes what it deferred.
"""
import os
import pickle
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import affviz
from tests.edit_crash_driver import KEY, sha
from tests.fixtures import laso as fx_laso
from tests.hang import HANG_S

REPO = Path(__file__).resolve().parents[1]


def run_and_kill(root: Path, *, seed: int, acks: int, timeout: float = HANG_S) -> list[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    proc = subprocess.Popen([sys.executable, "-m", "tests.edit_crash_driver", str(root), "--seed", str(seed)],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    enough = threading.Event()

    def pump():
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            if sum(ln.startswith("ack ") for ln in lines) >= acks:
                enough.set()
        enough.set()

    t = threading.Thread(target=pump, daemon=True)
    t.start()
    try:
        assert enough.wait(timeout), "the driver acknowledged too few operations:\n" + "\n".join(lines[-40:])
        assert proc.poll() is None, "the driver stopped by itself:\n" + "\n".join(lines[-40:])
        proc.send_signal(signal.SIGKILL)   # mid-burst: it keeps painting until the signal lands
        proc.wait(timeout=HANG_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    t.join(timeout=HANG_S)                  # what it wrote before dying is still in the pipe: read all of it
    return lines


def expected_states(lines: list[str]) -> dict[tuple[str, str], tuple[str | None, str | None]]:
    """Per channel: (sha of the last acknowledged operation, sha of an operation in flight after it)."""
    ops: dict[int, tuple[str, str, str]] = {}
    acked: set[int] = set()
    for ln in lines:
        parts = ln.split()
        if parts[:1] == ["op"]:
            ops[int(parts[1])] = (parts[2], parts[3], parts[4])
        elif parts[:1] == ["ack"]:
            acked.add(int(parts[1]))
    out: dict[tuple[str, str], list] = {}
    for n in sorted(ops):
        sid, aff, h = ops[n]
        cur = out.setdefault((sid, aff), [None, None])
        if n in acked:
            cur[0], cur[1] = h, None
        else:
            cur[1] = h
    return {k: (v[0], v[1]) for k, v in out.items()}


@pytest.mark.parametrize("seed,acks", [(1, 25), (2, 60)])
def test_sigkill_during_a_burst_of_strokes_loses_no_acknowledged_stroke(tmp_path, seed, acks):
    root = tmp_path / "laso"
    fx = fx_laso.make_laso(root)
    lines = run_and_kill(root, seed=seed, acks=acks)
    assert any(ln.startswith("affviz: serving") for ln in lines)   # it was the real server
    states = expected_states(lines)
    assert sum(ln.startswith("ack ") for ln in lines) >= acks
    assert any(ln.startswith("save ") for ln in lines), "the burst should include saves"

    # No dataset file is torn: plain pickle reads every one of them.
    for split in ("train", "val", "test"):
        for name in (f"anno_{split}.pkl", f"objects_{split}.pkl"):
            with open(root / name, "rb") as f:
                pickle.load(f)

    with affviz.open_dataset(root) as ds:
        for (sid, aff), (last_acked, in_flight) in states.items():
            values = None
            (draft,) = ds.drafts(sid, aff, session=KEY) or (None,)
            if draft is not None:
                values = ds.draft_values(draft)
            else:
                values = ds.sample(sid).labels[aff]
            got = sha(values)
            allowed = {last_acked, in_flight} - {None}
            if last_acked is None:  # only an unacknowledged operation: the original labels are fine too
                split, shape = sid.split("/")
                orig = next(e["mask"] for e in fx["anno"][split] if e["shape_id"] == shape and e["affordance"] == aff)
                allowed.add(sha(orig))
            assert got in allowed, (sid, aff, got, last_acked, in_flight)
        # The files hold what the reopened dataset shows, once the journal's unwritten saves are replayed.
        ds.flush()
        shown = {(sid, aff): ds.sample(sid).labels[aff].copy() for sid, aff in states}
    for (sid, aff), values in shown.items():
        split, shape = sid.split("/")
        with open(root / f"anno_{split}.pkl", "rb") as f:
            anno = pickle.load(f)
        mask = next(e["mask"] for e in anno if e["shape_id"] == shape and e["affordance"] == aff)
        np.testing.assert_array_equal(np.asarray(mask, dtype=np.float32), values)


def saved_states(lines: list[str]) -> dict[tuple[str, str], str]:
    """Per channel: sha of its last acknowledged save."""
    saves = {int(ln.split()[1]) for ln in lines if ln.startswith("save ")}
    acked = {int(ln.split()[1]) for ln in lines if ln.startswith("ack ")}
    out = {}
    for ln in lines:
        parts = ln.split()
        if parts[:1] == ["op"] and int(parts[1]) in saves and int(parts[1]) in acked:
            out[(parts[2], parts[3])] = parts[4]
    return out


@pytest.mark.parametrize("how", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_stopping_the_server_writes_its_deferred_saves(tmp_path, how):
    """``affviz serve`` defers file rewrites (here far beyond the test): a SIGTERM or Ctrl+C (SIGINT) writes them
    before it exits — the files alone hold every acknowledged save, with no pending edit left in the journal."""
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    before = {p.name: p.read_bytes() for p in root.glob("*.pkl")}
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    proc = subprocess.Popen([sys.executable, "-m", "tests.edit_crash_driver", str(root), "--seed", "3", "--saves",
                             "4", "--write-delay", str(HANG_S)], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    try:
        for line in proc.stdout:
            lines.append(line.rstrip("\n"))
            if line.startswith("idle"):
                break
        assert lines and lines[-1] == "idle", "\n".join(lines[-40:])
        # Acknowledged, journaled, and not yet in the files: the rewrite waits for its delay.
        assert {p.name: p.read_bytes() for p in root.glob("*.pkl")} == before
        proc.send_signal(how)
        rest, _ = proc.communicate(timeout=HANG_S)
        lines += rest.splitlines()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, "\n".join(lines[-40:])
    assert lines[-1] == "affviz: stopped"
    states = saved_states(lines)
    assert len([ln for ln in lines if ln.startswith("save ")]) == 4 and states
    with affviz.open_dataset(root) as ds:
        assert ds.unsaved == []
    for (sid, aff), h in states.items():
        split, shape = sid.split("/")
        with open(root / f"anno_{split}.pkl", "rb") as f:
            anno = pickle.load(f)
        mask = next(e["mask"] for e in anno if e["shape_id"] == shape and e["affordance"] == aff)
        assert sha(np.asarray(mask, dtype=np.float32)) == h, (sid, aff)
