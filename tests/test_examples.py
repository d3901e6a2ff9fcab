"""Every script in examples/ runs as a user runs it (a subprocess from another folder) and does what it says."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import affviz
from affviz.paths import DEMO_DATASET

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
# Only for hangs: a model's first load and a pass over the tasks take well under a minute on an idle 2-core
# machine, several minutes when other jobs share it.
HANG_S = 1800


def run_example(name: str, *args: str, cwd: Path) -> str:
    r = subprocess.run([sys.executable, str(EXAMPLES / name), *map(str, args)], cwd=cwd, capture_output=True,
                       text=True, timeout=HANG_S)
    assert r.returncode == 0, f"{name} failed:\n{r.stdout}\n{r.stderr}"
    return r.stdout


@pytest.fixture(scope="module")
def small_demo(tmp_path_factory) -> Path:
    """The demo with 2 train and 2 test samples (a native manifest trimmed), so a model's pass is short."""
    root = tmp_path_factory.mktemp("demo") / "small"
    shutil.copytree(DEMO_DATASET, root)
    manifest = json.loads((root / "affviz.json").read_text())
    by_split = {split: [s for s in manifest["samples"] if s["split"] == split][:2] for split in ("train", "test")}
    keep = {s["id"] for samples in by_split.values() for s in samples}
    manifest["samples"] = by_split["train"] + by_split["test"]
    manifest["images"] = [i for i in manifest["images"] if i.get("instance") in keep]
    (root / "affviz.json").write_text(json.dumps(manifest))
    return root


def table_row(out: str, model: str) -> dict[str, float]:
    """The overall row of ``model`` in a printed table (AUC, aIoU, SIM, MAE, n)."""
    line = re.search(rf"^{re.escape(model)}\s+(\S+)\s+(\S+)\s+(\S+)\s+(\S+)\s+(\d+)$", out, re.M)
    assert line, f"no row for {model!r} in:\n{out}"
    return dict(zip(("auc", "aiou", "sim", "mae", "n"), map(float, line.groups())))


def test_the_examples_are_numbered_and_each_has_a_test():
    names = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert names and all(re.fullmatch(r"\d\d_[a-z0-9_]+\.py", n) for n in names)
    assert [int(n[:2]) for n in names] == list(range(1, len(names) + 1))
    tests = Path(__file__).read_text()
    assert all(f'"{n}"' in tests for n in names), "each example is run by a test in this file"


def test_01_open_a_dataset(tmp_path):
    out = run_example("01_open_a_dataset.py", cwd=tmp_path)
    ds = affviz.open_dataset(DEMO_DATASET)
    assert f"format affviz: {len(ds)} samples, splits train, test" in out
    assert f"{len(ds.tasks('test'))} tasks in split test; the first is {ds.tasks('test')[0].id}:" in out
    first = ds[0]
    assert f"sample {first.id} ({first.object_class}, {first.split}): points (2048, 3)" in out
    for affordance, scores in first.labels.items():
        assert re.search(rf"^  {affordance} +{np.mean(scores >= 0.5):6.1%} of points >= 0\.5", out, re.M)
    assert "0 problems found while opening" in out


@pytest.mark.slow
def test_02_evaluate_a_model(tmp_path, small_demo):
    out = run_example("02_evaluate_a_model.py", small_demo, cwd=tmp_path)
    ds = affviz.open_dataset(small_demo)
    assert "split test · mean of 1 pass seeded 0" in out  # the native format's protocol
    assert table_row(out, "default-text")["n"] == len(ds.tasks("test"))
    worst = re.search(r"^worst task \S+: (AUC \S+, aIoU \S+, SIM \S+, MAE \S+)$", out, re.M)
    by_hand = re.search(r"^by hand: (AUC \S+, aIoU \S+, SIM \S+, MAE \S+)$", out, re.M)
    assert worst and by_hand and worst.group(1) == by_hand.group(1)


def test_03_write_a_plugin_model(tmp_path, small_demo):
    out = run_example("03_write_a_plugin_model.py", small_demo, cwd=tmp_path)
    from affviz.evaluation import evaluate
    from tests.plugin_models import HeightModel

    want = evaluate(affviz.open_dataset(small_demo), HeightModel(), split="test", progress=False).tables["overall"]
    row = table_row(out, "height")
    assert row["n"] == want["n"]
    assert row["auc"] == pytest.approx(100 * want["auc"], abs=0.006)
    assert row["sim"] == pytest.approx(want["sim"], abs=0.0006)


def files_of(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")
            if p.is_file()}


def test_04_batch_correct_labels(tmp_path):
    out_dir = tmp_path / "copy"
    demo_before = files_of(DEMO_DATASET)
    out = run_example("04_batch_correct_labels.py", "--out", out_dir, "--affordance", "grasp", "--floor", "0.05",
                      cwd=tmp_path)
    original = affviz.open_dataset(DEMO_DATASET)
    changed = [s.id for s in original if "grasp" in s.labels
               and ((s.labels["grasp"] > 0) & (s.labels["grasp"] < 0.05)).any()]
    assert f"saved {len(changed)} grasp channels in {out_dir}" in out
    undone = re.search(r"^edit #1 undone by edit #(\d+); (\S+) has 2 edits in its history$", out, re.M)
    assert undone and undone.group(2) == changed[0]

    corrected = affviz.open_dataset(out_dir)   # what the script wrote, read back from the files
    for sid in changed:
        before, after = original[sid].labels["grasp"], corrected[sid].labels["grasp"]
        if sid == changed[0]:
            np.testing.assert_array_equal(after, before)   # its edit was undone
        else:
            np.testing.assert_array_equal(after, np.where(before < 0.05, 0.0, before).astype(np.float32))
    edits = corrected.history()
    assert len(edits) == len(changed) + 1 and {e.author for e in edits} == {"example script"}
    assert files_of(DEMO_DATASET) == demo_before, "the bundled demo is never written"


@pytest.mark.slow
def test_05_compare_saved_predictions(tmp_path, small_demo):
    folder = tmp_path / "centre-distance"
    out = run_example("05_compare_saved_predictions.py", small_demo, "--out", folder, cwd=tmp_path)
    tasks = affviz.open_dataset(small_demo).tasks("test")
    assert sorted(p.relative_to(folder).with_suffix("").as_posix() for p in folder.rglob("*.npy")) == \
        sorted(t.id for t in tasks)
    assert table_row(out, "centre-distance")["n"] == table_row(out, "default-text")["n"] == len(tasks)
