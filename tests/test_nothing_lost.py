"""Nothing is lost: SIGKILL during a burst of saves, a read-only dataset folder, a full disk — for every format."""
import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import affviz
from tests.fixtures import affordancenet as fx_an, laso as fx_laso, native as fx_native, piad as fx_piad
from tests.fixtures import piadv2 as fx_piadv2
from tests.test_format_iitaff import build_iitaff
from tests.test_format_umd import make_umd
from tests.hang import HANG_S

BUILDERS = {
    "laso": lambda root: fx_laso.make_laso(root),
    "piad": lambda root: fx_piad.build_piad(root),
    "piadv2": lambda root: fx_piadv2.build_piadv2(root),
    "affordancenet": lambda root: fx_an.make_affordancenet(root),
    "affviz": lambda root: fx_native.build_native(root),
    "umd": lambda root: make_umd(root),
    "iitaff": lambda root: build_iitaff(root),
}

# Child: save a burst of edits, printing "ack <k>" after each save_labels has returned.
BURST = """
import sys, numpy as np, affviz
ds = affviz.open_dataset(sys.argv[1])
pairs = [(s.id, a) for s in ds for a in sorted(s.labels)
         if not s.id.startswith(("partial/", "rotate/")) and s.labels[a].max() >= 0.5]
k = int(sys.argv[2]) if len(sys.argv) > 2 else 0
while True:
    sid, aff = pairs[k % len(pairs)]
    values = np.random.default_rng(k).random(ds.sample(sid).num_points).astype(np.float32)
    ds.save_labels(sid, aff, values, author="burst", note=str(k))
    print("ack", k, flush=True)
    k += 1
"""


def snapshot(root: Path) -> dict[str, str]:
    """sha256 of every file in the dataset (outside .affviz/)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and ".affviz" not in p.parts}


def pairs_of(ds):
    return [(s.id, a) for s in ds for a in sorted(s.labels)
            if not s.id.startswith(("partial/", "rotate/")) and s.labels[a].max() >= 0.5]


@pytest.mark.parametrize("fmt", list(BUILDERS))
def test_sigkill_during_a_burst_of_saves(tmp_path, fmt):
    root = tmp_path / fmt
    BUILDERS[fmt](root)
    with affviz.open_dataset(root) as ds:
        pairs = pairs_of(ds)
    acked = -1
    for kill_after in (0.8, 1.7):  # two kills at different moments, on top of each other
        # Each round goes on numbering where the last acknowledged save left off.
        proc = subprocess.Popen([sys.executable, "-c", BURST, str(root), str(acked + 1)], stdout=subprocess.PIPE,
                                text=True)
        start = None
        while True:
            line = proc.stdout.readline()
            if not line:
                break
            acked = max(acked, int(line.split()[1]))
            start = start or time.monotonic()
            if time.monotonic() - start > kill_after:
                os.kill(proc.pid, signal.SIGKILL)
                break
        proc.wait()
        assert proc.returncode == -signal.SIGKILL
    assert acked >= 3, "the burst made too few saves to test anything"
    # Every acknowledged save is there after re-opening: the newest acked value of each pair.
    with affviz.open_dataset(root) as ds:
        last = {}
        for k in range(acked + 1):
            last[pairs[k % len(pairs)]] = k
        for (sid, aff), k in last.items():
            n = ds.sample(sid).num_points
            got = ds.sample(sid).labels[aff]
            # The acked save, or an unacknowledged later one journaled just before a kill.
            candidates = [np.random.default_rng(j).random(n).astype(np.float32)
                          for j in (k, k + len(pairs), k + 2 * len(pairs))]
            assert any(np.allclose(got, c, atol=1e-6) for c in candidates), (sid, aff, k)
        ds.flush()  # journaled-but-unwritten edits go into the files now
    # No torn file: a fresh process reads every sample from the files alone.
    check = subprocess.run([sys.executable, "-c", ("import sys, affviz; ds = affviz.open_dataset(sys.argv[1]); "
                                                   "[ds.sample(i) for i in ds.ids]; print(len(ds))"), str(root)],
                           capture_output=True, text=True, timeout=HANG_S)
    assert check.returncode == 0, check.stderr


def test_laso_files_are_never_torn_by_sigkill(tmp_path):
    """The big pickle rewrite, killed many times at random moments: the file always unpickles."""
    root = tmp_path / "laso"
    fx_laso.make_laso(root, shapes_per_split={"train": 300, "val": 3, "test": 3})
    rng = np.random.default_rng(0)
    for _ in range(4):
        proc = subprocess.Popen([sys.executable, "-c", BURST, str(root)], stdout=subprocess.PIPE, text=True)
        proc.stdout.readline()
        time.sleep(float(rng.uniform(0.05, 0.6)))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        for p in root.glob("*.pkl"):
            fx_laso.load(p)  # raises if torn


@pytest.fixture
def make_read_only():
    """Makes a folder read-only the way a user meets it: a read-only mount for root (which ignores permission
    bits), permission bits for anyone else."""
    mounted, chmodded = [], []

    def apply(root: Path) -> None:
        if os.geteuid() == 0:
            for cmd in (["mount", "--bind", str(root), str(root)], ["mount", "-o", "remount,bind,ro", str(root)]):
                r = subprocess.run(cmd, capture_output=True, text=True)
                if r.returncode != 0:
                    pytest.skip(f"cannot make a read-only mount here: {r.stderr.strip()}")
            mounted.append(root)
        else:
            for p in [root, *root.rglob("*")]:
                os.chmod(p, 0o555 if p.is_dir() else 0o444)
                chmodded.append(p)

    yield apply
    for root in mounted:
        subprocess.run(["umount", "-l", str(root)], check=False)
    for p in chmodded:
        os.chmod(p, 0o755 if p.is_dir() else 0o644)


RO_CHILD = """
import sys, numpy as np, affviz
ds = affviz.open_dataset(sys.argv[1])
sid, aff = next((s.id, a) for s in ds for a in s.labels if not s.id.startswith(("partial/", "rotate/")))
try:
    ds.save_labels(sid, aff, np.zeros(ds.sample(sid).num_points))
except affviz.ReadOnlyError as exc:
    print("REFUSED", exc)
    ds.sample(sid)  # still usable
    sys.exit(0)
print("WROTE")
sys.exit(1)
"""


@pytest.mark.parametrize("fmt", list(BUILDERS))
@pytest.mark.parametrize("with_journal", [False, True])
def test_read_only_folder_refuses_and_writes_nothing(tmp_path, make_read_only, fmt, with_journal):
    root = tmp_path / fmt
    BUILDERS[fmt](root)
    if with_journal:  # a dataset edited before, then made read-only
        with affviz.open_dataset(root) as ds:
            sid, aff = pairs_of(ds)[0]
            ds.save_labels(sid, aff, ds.sample(sid).labels[aff])
    before = snapshot(root)
    make_read_only(root)
    r = subprocess.run([sys.executable, "-c", RO_CHILD, str(root)], capture_output=True, text=True, timeout=HANG_S)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "REFUSED" in r.stdout and str(root) in r.stdout and "read-only" in r.stdout
    assert snapshot(root) == before
    if not with_journal:
        assert not (root / ".affviz").exists()


@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def fill(disk: Path) -> Path:
    filler = disk / "filler"
    with open(filler, "wb", buffering=0) as f:
        for size in (1 << 16, 1 << 10, 1):  # to the last byte
            try:
                while True:
                    f.write(b"\0" * size)
            except OSError:
                pass
    return filler


@pytest.mark.parametrize("fmt", list(BUILDERS))
def test_full_disk_save_fails_cleanly_and_nothing_is_lost(small_disk, fmt):
    root = small_disk / fmt
    BUILDERS[fmt](root)
    ds = affviz.open_dataset(root)
    sid, aff = pairs_of(ds)[0]
    ds.save_labels(sid, aff, ds.sample(sid).labels[aff], note="warm-up: journal and backups exist")
    before = snapshot(root)
    new = np.linspace(0, 1, ds.sample(sid).num_points)
    filler = fill(small_disk)
    with pytest.raises(affviz.WriteError, match="disk is full") as err:
        ds.save_labels(sid, aff, new, note="on a full disk")
    assert err.value.file is not None
    filler.unlink()
    assert snapshot(root) == before  # nothing written half-way
    # The dataset stays usable: reading works, and the next save goes through.
    ds.sample(sid)
    ds.save_labels(sid, aff, new, note="after freeing space")
    ds.close()
    with affviz.open_dataset(root) as again:
        np.testing.assert_allclose(again.sample(sid).labels[aff], new.astype(np.float32), atol=1e-6)
