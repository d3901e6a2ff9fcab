"""`affviz info --json` on a fixture of every format: counts computed independently from what the fixture wrote."""
import json
import subprocess
import sys
from collections import Counter

import numpy as np

from affviz.core.affordances import canonical
from tests.fixtures import affordancenet as fx_an, laso as fx_laso, native as fx_native, piad as fx_piad
from tests.fixtures import piadv2 as fx_piadv2
from tests.hang import HANG_S

# Runs the real command in a fresh interpreter and reports whether torch or viser got imported.
PROBE = """
import json, sys, contextlib, io
from affviz.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    rc = main(["info", sys.argv[1], "--json"])
print(json.dumps({"rc": rc, "info": json.loads(out.getvalue()),
                  "heavy": sorted(m for m in ("torch", "viser") if m in sys.modules)}))
"""


def info_json(path):
    r = subprocess.run([sys.executable, "-c", PROBE, str(path)], capture_output=True, text=True, timeout=HANG_S)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["rc"] == 0
    assert out["heavy"] == [], f"affviz info imported {out['heavy']}"
    return out["info"]


def test_cli_entry_point_runs(tmp_path):
    fx_laso.make_laso(tmp_path / "laso")
    r = subprocess.run([sys.executable, "-m", "affviz", "info", str(tmp_path / "laso")], capture_output=True,
                       text=True, timeout=HANG_S)
    assert r.returncode == 0, r.stderr
    assert "laso dataset" in r.stdout and "no problems found" in r.stdout


def test_laso(tmp_path):
    out = fx_laso.make_laso(tmp_path / "laso")
    info = info_json(tmp_path / "laso")
    assert info["format"] == "laso"
    labelled = Counter()
    for split, anno in out["anno"].items():
        assert info["samples_per_split"][split] == len({e["shape_id"] for e in anno})
        assert info["tasks_per_split"][split] == len(anno)
        for _sid, aff in {(e["shape_id"], e["affordance"]) for e in anno
                         if any(x["mask"].max() >= 0.5 for x in anno
                                if (x["shape_id"], x["affordance"]) == (e["shape_id"], e["affordance"]))}:
            labelled[aff] += 1
    assert {a: n for a, n in info["labelled"].items() if n} == dict(labelled)
    assert set(info["classes"]) == {e["class"] for a in out["anno"].values() for e in a}
    assert info["problems"] == []


def test_piad(tmp_path):
    fx = fx_piad.build_piad(tmp_path)
    info = info_json(tmp_path)
    assert info["format"] == "piad"
    assert info["samples_per_split"] == {"train": len(set(fx.train_ids)), "test": len(set(fx.test_ids))}
    assert info["tasks_per_split"] == {"train": len(fx_piad.TRAIN_IMAGES), "test": len(fx_piad.TEST_IMAGES)}
    labelled = Counter()
    for arr in fx.arrays.values():
        for j, name in enumerate(fx_piad.COLUMNS):
            if arr[:, 3 + j].max() >= 0.5:
                labelled[canonical(name)] += 1
    assert {a: n for a, n in info["labelled"].items() if n} == dict(labelled)
    assert info["pairs"]["with_images"] == len({(o.lower(), canonical(a)) for o, a in
                                                 fx_piad.TRAIN_IMAGES + fx_piad.TEST_IMAGES})


def test_piadv2(tmp_path):
    fx = fx_piadv2.build_piadv2(tmp_path)
    info = info_json(tmp_path)
    assert info["format"] == "piadv2"
    for split in ("train", "val", "test"):
        assert info["samples_per_split"][split] == len(set(fx.ids[split]))
        assert info["tasks_per_split"][split] == len(fx_piadv2.IMAGES[split])
    labelled = Counter()
    for sid, arr in fx.arrays.items():
        if arr[:, 3].max() >= 0.5:
            labelled[canonical(sid.split("/")[-2])] += 1
    assert {a: n for a, n in info["labelled"].items() if n} == dict(labelled)


def test_affordancenet(tmp_path):
    out = fx_an.make_affordancenet(tmp_path, views=2, rotations=2)
    info = info_json(tmp_path)
    assert info["format"] == "affordancenet"
    for split, full in out["full"].items():
        assert info["samples_per_split"][split] == len(full)
        assert info["tasks_per_split"][split] == sum(int((np.asarray(v) >= 0.5).any())
                                                     for e in full for v in e["full_shape"]["label"].values())
    for split, partial in out["partial"].items():
        assert info["samples_per_split"][f"partial/{split}"] == len(partial) * 2
    for split, rotate in out["rotate"].items():
        assert info["samples_per_split"][f"rotate/{split}"] == len(rotate) * 2 * 2
    labelled = Counter()
    for full in out["full"].values():
        for e in full:
            for name, v in e["full_shape"]["label"].items():
                if (np.asarray(v) >= 0.5).any():
                    labelled[canonical(name)] += 1
    full_counts = dict(labelled)
    # Partial and rotated copies count as samples too; the full shapes' share must be at least what they hold.
    assert all(info["labelled"][a] >= n for a, n in full_counts.items())


def test_native(tmp_path):
    out = fx_native.build_native(tmp_path)
    info = info_json(tmp_path)
    assert info["format"] == "affviz"
    samples = out["manifest"]["samples"]
    assert info["samples_per_split"] == dict(Counter(s["split"] for s in samples))
    labelled = Counter()
    tasks = Counter()
    split_of = {s["id"]: s["split"] for s in samples}
    for sid, labels in out["labels"].items():
        for name, v in labels.items():
            if np.asarray(v).max() >= 0.5:
                labelled[canonical(name) or name.lower()] += 1
                tasks[split_of[sid]] += 1
    assert {a: n for a, n in info["labelled"].items() if n} == dict(labelled)
    assert info["tasks_per_split"] == {sp: tasks.get(sp, 0) for sp in info["tasks_per_split"]}


def test_problems_are_listed_with_file_and_entry(tmp_path):
    out = fx_laso.make_laso(tmp_path / "laso")
    import pickle

    anno = out["anno"]["test"]
    anno[1]["mask"] = anno[1]["mask"][:1024]
    with open(tmp_path / "laso" / "anno_test.pkl", "wb") as f:
        pickle.dump(anno, f, protocol=4)
    info = info_json(tmp_path / "laso")
    probs = [p for p in info["problems"] if p["file"] and p["file"].endswith("anno_test.pkl")]
    assert probs and "1024" in probs[0]["message"] and probs[0]["entry"] is not None


def test_bad_path_gives_an_error_not_a_traceback(tmp_path):
    r = subprocess.run([sys.executable, "-m", "affviz", "info", str(tmp_path / "nope")], capture_output=True,
                       text=True, timeout=HANG_S)
    assert r.returncode == 2
    assert "affviz: error:" in r.stderr and "nope" in r.stderr and "Traceback" not in r.stderr
