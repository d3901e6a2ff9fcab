"""`affviz eval` / `affviz predict` protocols: fixed predictions give hand-computed tables (NaN skips, x 100), the
official seeds, prediction folders, CSV/JSON output, and QueryMe's noise sweep."""
import csv
import json
import math
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from sklearn.metrics import roc_auc_score

from affviz.evaluation import perturb_points
from tests.fixtures import laso as fx_laso
from tests.fixtures.piad import build_piad
from tests.hang import HANG_S

REPO = Path(__file__).resolve().parents[1]


def affviz(*args, env=None, timeout=HANG_S):
    r = subprocess.run([sys.executable, "-m", "affviz", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, cwd=REPO, env={**os.environ, **(env or {})})
    return r


def hand_metrics(pred: np.ndarray, gt: np.ndarray) -> dict:
    """docs/formats.md §6 written out plainly, with sklearn for AUC: an independent check of affviz's metrics."""
    pred, gt = pred.astype(np.float64), gt.astype(np.float64)
    sim = float(np.sum(np.minimum(pred / (pred.sum() + 1e-12), gt / (gt.sum() + 1e-12))))
    mae = float(np.mean(np.abs(pred - gt)))
    t = (gt >= 0.5).astype(int)
    if t.sum() == 0:
        return {"auc": math.nan, "aiou": math.nan, "sim": sim, "mae": mae}
    ious = []
    for thr in np.linspace(0, 1, 20):
        p = (pred >= thr).astype(int)
        ious.append((p & t).sum() / (p | t).sum())
    return {"auc": float(roc_auc_score(t, pred)), "aiou": float(np.mean(ious)), "sim": sim, "mae": mae}


def summary(rows: list[dict]) -> dict:
    auc = [r["auc"] for r in rows if not math.isnan(r["auc"])]
    aiou = [r["aiou"] for r in rows if not math.isnan(r["aiou"])]
    return {"auc": sum(auc) / len(auc) if auc else math.nan, "aiou": sum(aiou) / len(aiou) if aiou else math.nan,
            "sim": sum(r["sim"] for r in rows) / len(rows), "mae": sum(r["mae"] for r in rows) / len(rows),
            "n": len(rows)}


@pytest.fixture()
def laso_with_saved_predictions(tmp_path):
    """A LASO fixture whose first test entry has no positive point (its AUC/aIoU must be skipped), and a prediction
    folder written by hand: one .npy per task id (``test/<entry index>``)."""
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    anno_path = root / "anno_test.pkl"
    with open(anno_path, "rb") as f:
        anno = pickle.load(f)
    anno[0]["mask"] = np.full_like(anno[0]["mask"], 0.3)   # soft, but nothing reaches 0.5
    with open(anno_path, "wb") as f:
        pickle.dump(anno, f, protocol=4)
    rng = np.random.default_rng(7)
    preds = root.parent / "saved"
    rows = []
    for i, e in enumerate(anno):
        p = rng.random(len(e["mask"])).astype(np.float32)
        (preds / "test").mkdir(parents=True, exist_ok=True)
        np.save(preds / "test" / f"{i}.npy", p)
        rows.append({"cls": e["class"], "aff": e["affordance"], **hand_metrics(p, np.asarray(e["mask"]))})
    return root, preds, rows


def test_saved_predictions_give_hand_computed_tables(laso_with_saved_predictions, tmp_path):
    root, preds, rows = laso_with_saved_predictions
    assert math.isnan(rows[0]["auc"]) and not math.isnan(rows[1]["auc"])
    r = affviz("eval", root, "--model", preds, "--split", "test", "--by", "class,affordance",
               "--json", tmp_path / "t.json", "--csv", tmp_path / "t.csv")
    assert r.returncode == 0, r.stderr
    [ev] = json.loads((tmp_path / "t.json").read_text())
    want = summary(rows)
    got = ev["tables"]["overall"]
    for k in ("auc", "aiou", "sim", "mae"):
        assert got[k] == pytest.approx(want[k], abs=1e-9), k
    assert got["n"] == len(rows) and got["n_scored"] == len(rows) - 1
    for cls in {r["cls"] for r in rows}:
        w = summary([r for r in rows if r["cls"] == cls])
        g = ev["tables"]["object_class"][cls]
        assert (math.isnan(g["auc"]) and math.isnan(w["auc"])) or g["auc"] == pytest.approx(w["auc"], abs=1e-9)
        assert g["mae"] == pytest.approx(w["mae"], abs=1e-9)
    # The printed and CSV tables: AUC and aIoU x 100, SIM and MAE as fractions.
    line = next(line for line in r.stdout.splitlines() if line.startswith("saved"))
    auc, aiou, sim, mae = (float(x) for x in line.split()[1:5])
    assert (auc, aiou) == (pytest.approx(want["auc"] * 100, abs=0.006), pytest.approx(want["aiou"] * 100, abs=0.006))
    assert (sim, mae) == (pytest.approx(want["sim"], abs=6e-4), pytest.approx(want["mae"], abs=6e-4))
    with open(tmp_path / "t.csv", newline="") as f:
        recs = list(csv.DictReader(f))
    overall = next(x for x in recs if x["table"] == "overall")
    assert float(overall["AUC"]) == pytest.approx(want["auc"] * 100, abs=1e-9)
    assert float(overall["aIoU"]) == pytest.approx(want["aiou"] * 100, abs=1e-9)
    assert float(overall["SIM"]) == pytest.approx(want["sim"], abs=1e-9)
    # The class of the unscorable entry alone in its group has an empty AUC cell (NaN), not 0.
    lonely = rows[0]["cls"]
    if sum(r["cls"] == lonely for r in rows if not math.isnan(r["auc"])) == 0:
        cell = next(x for x in recs if x["table"] == "class" and x["group"] == lonely)
        assert cell["AUC"] == ""


def test_bad_saved_predictions_are_skipped_with_the_file_named(laso_with_saved_predictions):
    root, preds, rows = laso_with_saved_predictions
    np.save(preds / "test" / "1.npy", np.zeros(7, np.float32))           # wrong length
    np.save(preds / "test" / "2.npy", np.full(2048, np.nan, np.float32))  # NaN
    (preds / "test" / "3.npy").write_bytes(b"not an array")              # not a .npy
    np.save(preds / "test" / "4.npy", np.load(preds / "test" / "4.npy")[:, None])  # (N, 1), as the references output
    r = affviz("eval", root, "--model", preds, "--split", "test", "--json")
    assert r.returncode == 0, r.stderr
    [ev] = json.loads(r.stdout)
    reasons = {s["task"]: s["reason"] for s in ev["skipped"]}
    assert set(reasons) == {"test/1", "test/2", "test/3"}
    assert "1.npy" in reasons["test/1"] and "7 scores" in reasons["test/1"]
    assert "2.npy" in reasons["test/2"] and "NaN" in reasons["test/2"]
    assert "3.npy" in reasons["test/3"]
    assert len(ev["rows"]) == len(rows) - 3


def test_votes_and_official_seeds(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    n_tasks = len(pickle.load(open(root / "anno_test.pkl", "rb")))

    def seeds_used(*extra, dataset=root, split="test"):
        log = tmp_path / "seeds.log"
        log.unlink(missing_ok=True)
        r = affviz("eval", dataset, "--model", "tests.plugin_models:seeded", "--split", split, "--json", *extra,
                   env={"AFFVIZ_SEED_LOG": str(log)})
        assert r.returncode == 0, r.stderr
        return [int(x) for x in log.read_text().split()], json.loads(r.stdout)[0]

    used, ev = seeds_used("--votes", "3")
    assert used == [0, 1, 2] * n_tasks and ev["seeds"] == [0, 1, 2]
    used, ev = seeds_used()                      # LASO's official protocol is the same three passes
    assert used == [0, 1, 2] * n_tasks
    # The table is that of the mean prediction of the three passes (ramps along x, y, z).
    anno = pickle.load(open(root / "anno_test.pkl", "rb"))
    objects = pickle.load(open(root / "objects_test.pkl", "rb"))
    rows = []
    for e in anno:
        pts = np.asarray(objects[e["shape_id"]], np.float64)
        ramps = [(pts[:, a] - pts[:, a].min()) / (np.ptp(pts[:, a]) + 1e-12) for a in range(3)]
        rows.append(hand_metrics(np.mean(np.float32(ramps), axis=0), np.asarray(e["mask"])))
    assert ev["tables"]["overall"]["auc"] == pytest.approx(summary(rows)["auc"], abs=1e-6)
    used, _ = seeds_used("--votes", "1")
    assert used == [0] * n_tasks
    # PIAD: one pass seeded 42.
    build_piad(tmp_path / "piad")
    log = tmp_path / "seeds.log"
    log.unlink(missing_ok=True)
    r = affviz("eval", tmp_path / "piad", "--model", "tests.plugin_models:colour", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)[0]["seeds"] == [42]


def test_predict_then_eval_equals_running_the_model(tmp_path):
    """A real model (default-text) on the demo: its saved predictions evaluate to the very same table."""
    out = tmp_path / "pred"
    r = affviz("predict", "static/demo", "--model", "default-text", "--split", "test", "--out", out)
    assert r.returncode == 0, r.stderr
    manifest = json.loads((out / "affviz-predictions.json").read_text())
    assert manifest["status"] == "complete" and manifest["model"] == "default-text" and manifest["seeds"] == [0]
    direct = affviz("eval", "static/demo", "--model", "default-text", "--split", "test", "--json")
    saved = affviz("eval", "static/demo", "--model", out, "--split", "test", "--json")
    assert direct.returncode == 0 and saved.returncode == 0, direct.stderr + saved.stderr
    [d], [s] = json.loads(direct.stdout), json.loads(saved.stdout)
    assert s["tables"] == d["tables"] and len(s["rows"]) == manifest["tasks"] > 0
    assert s["seeds"] == [0]
    # Running it again continues (nothing to do) and leaves the files as they were; another model is refused.
    stamp = {p: p.stat().st_mtime_ns for p in out.rglob("*.npy")}
    again = affviz("predict", "static/demo", "--model", "default-text", "--split", "test", "--out", out)
    assert again.returncode == 0, again.stderr
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.npy")} == stamp
    other = affviz("predict", "static/demo", "--model", "tests.plugin_models:height", "--split", "test",
                   "--out", out)
    assert other.returncode == 2 and "already holds predictions of 'default-text'" in other.stderr
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.npy")} == stamp


def test_predict_refuses_a_folder_that_is_not_its_own(tmp_path):
    fx_laso.make_laso(tmp_path / "laso")
    out = tmp_path / "notes"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    for extra in ((), ("--overwrite",)):
        r = affviz("predict", tmp_path / "laso", "--model", "tests.plugin_models:height", "--out", out, *extra)
        assert r.returncode == 2 and str(out) in r.stderr
    assert (out / "mine.txt").read_text() == "keep me" and not list(out.rglob("*.npy"))


def test_perturb_points_moves_a_fraction_by_the_offset():
    rng = np.random.default_rng(0)
    pts = rng.standard_normal((2048, 3)).astype(np.float32)
    before = pts.copy()
    out = perturb_points(pts, 0.25, 0.1, key="test/3")
    assert np.array_equal(pts, before)                         # the caller's array is untouched
    moved = np.linalg.norm(out - pts, axis=1)
    radius = np.linalg.norm(pts - pts.mean(0), axis=1).max()
    assert (moved > 0).sum() == 512
    assert np.allclose(moved[moved > 0], 0.1 * radius, rtol=1e-4)
    assert np.array_equal(out, perturb_points(pts, 0.25, 0.1, key="test/3"))       # same cloud for every model
    assert not np.array_equal(out, perturb_points(pts, 0.25, 0.1, key="test/4"))
    assert np.array_equal(perturb_points(pts, 0.0, 0.1, key="x"), pts)


def test_noise_sweep_table_and_plot(tmp_path):
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    plot = tmp_path / "sweep.png"
    r = affviz("eval", root, "--model", "tests.plugin_models:height", "--model", "tests.plugin_models:question",
               "--split", "test", "--noise-sweep", "0,0.5,0.85", "--plot", plot, "--json", tmp_path / "s.json",
               "--csv", tmp_path / "s.csv")
    assert r.returncode == 0, r.stderr
    with Image.open(plot) as im:
        assert im.format == "PNG" and im.width > 300
    sweep = json.loads((tmp_path / "s.json").read_text())
    recs = {(x["model"], x["rho"]): x for x in sweep["records"]}
    assert set(recs) == {(m, rho) for m in ("height", "question") for rho in (0.0, 0.5, 0.85)}
    plain = affviz("eval", root, "--model", "tests.plugin_models:height", "--split", "test", "--json")
    assert recs[("height", 0.0)]["AUC"] == pytest.approx(json.loads(plain.stdout)[0]["tables"]["overall"]["auc"]
                                                          * 100, abs=1e-9)
    assert recs[("height", 0.85)]["AUC"] != recs[("height", 0.0)]["AUC"]
    assert "rho" in r.stdout and "height AUC" in r.stdout
    # Saved predictions cannot answer perturbed points: a clear refusal.
    fx_pred = tmp_path / "pred"
    assert affviz("predict", root, "--model", "tests.plugin_models:height", "--out", fx_pred).returncode == 0
    bad = affviz("eval", root, "--model", fx_pred, "--noise-sweep")
    assert bad.returncode == 2 and "saved predictions" in bad.stderr
