"""`affviz eval` over a LASO fixture with a plugin model: the tables equal a hand computation."""
import json
import subprocess
import sys

import numpy as np
import pytest

from affviz.core.metrics import sample_metrics
from tests.fixtures import laso as fx_laso
from tests.hang import HANG_S


def hand_tables(out, split):
    rows = []
    objects = out["objects"][split]
    for e in out["anno"][split]:
        z = objects[e["shape_id"]][:, 2].astype(np.float64)
        pred = (z - z.min()) / (np.ptp(z) + 1e-12)
        rows.append({"cls": e["class"], **sample_metrics(pred.astype(np.float32), e["mask"])})
    overall = {"auc": np.nanmean([r["auc"] for r in rows]), "aiou": np.nanmean([r["aiou"] for r in rows]),
               "sim": np.mean([r["sim"] for r in rows]), "mae": np.mean([r["mae"] for r in rows])}
    return rows, overall


def test_eval_json_matches_hand_computation(tmp_path):
    out = fx_laso.make_laso(tmp_path / "laso")
    r = subprocess.run([sys.executable, "-m", "affviz", "eval", str(tmp_path / "laso"), "--model",
                        "tests.plugin_models:height", "--split", "test", "--json"], capture_output=True, text=True,
                       timeout=HANG_S)
    assert r.returncode == 0, r.stderr
    [ev] = json.loads(r.stdout)
    rows, overall = hand_tables(out, "test")
    assert len(ev["rows"]) == len(rows)
    for k, v in overall.items():
        assert ev["tables"]["overall"][k] == pytest.approx(v, abs=1e-9)
    for cls in {r["cls"] for r in rows}:
        mine = [r for r in rows if r["cls"] == cls]
        got = ev["tables"]["object_class"][cls]
        assert got["sim"] == pytest.approx(np.mean([m["sim"] for m in mine]), abs=1e-9)


def test_eval_table_prints_auc_and_aiou_times_100(tmp_path):
    out = fx_laso.make_laso(tmp_path / "laso")
    r = subprocess.run([sys.executable, "-m", "affviz", "eval", str(tmp_path / "laso"), "--model",
                        "tests.plugin_models:height", "--split", "test", "--by", "class,affordance"],
                       capture_output=True, text=True, timeout=HANG_S)
    assert r.returncode == 0, r.stderr
    _, overall = hand_tables(out, "test")
    line = next(row for row in r.stdout.splitlines() if row.startswith("height"))
    auc, aiou, sim, mae = (float(x) for x in line.split()[1:5])
    assert auc == pytest.approx(overall["auc"] * 100, abs=0.01)
    assert aiou == pytest.approx(overall["aiou"] * 100, abs=0.01)
    assert sim == pytest.approx(overall["sim"], abs=1e-3)
    assert "per class:" in r.stdout and "per affordance:" in r.stdout


def test_unknown_model_is_a_clear_error(tmp_path):
    fx_laso.make_laso(tmp_path / "laso")
    r = subprocess.run([sys.executable, "-m", "affviz", "eval", str(tmp_path / "laso"), "--model", "nope"],
                       capture_output=True, text=True, timeout=HANG_S)
    assert r.returncode == 2 and "unknown model 'nope'" in r.stderr


def test_train_command_reaches_the_training_options():
    r = subprocess.run([sys.executable, "-m", "affviz", "train", "--help"], capture_output=True, text=True,
                       timeout=HANG_S)
    assert r.returncode == 0 and "--epochs" in r.stdout and "default-text" in r.stdout
