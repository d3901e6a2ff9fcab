"""``affviz eval PATH --task 2d``: IAG-Net 2D's tables from the command line, on a UMD folder written by the test and a
2D plugin model whose masks are known, so the numbers are checked against the metrics computed here directly."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from affviz.core.metrics import miou, weighted_f_measure
from affviz.core.sample import Sample
from tests.hang import HANG_S
from tests.test_format_umd import CUP, KNIFE, make_umd

ROOT = Path(__file__).resolve().parents[1]


class LeftHalf:
    """A 2D model (``is_2d``): 1 on the left half of the picture, whatever the instruction."""

    name = "left-half"
    inputs = frozenset({"text"})
    is_2d = True

    def predict(self, sample: Sample, question: str) -> np.ndarray:
        assert sample.grid is not None
        mask = np.zeros((sample.grid.height, sample.grid.width), np.float32)
        mask[:, : sample.grid.width // 2] = 1.0
        return mask.ravel()


def left_half(**kwargs) -> LeftHalf:
    return LeftHalf()


def _eval(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "affviz", "eval", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=HANG_S)


def test_eval_2d_prints_tables_and_json_that_match_the_metrics(tmp_path):
    root = make_umd(tmp_path / "umd")
    out = tmp_path / "eval.json"
    r = _eval(str(root), "--task", "2d", "--model", "tests.test_eval_2d_cli:left_half", "--split", "test",
              "--json", str(out))
    assert r.returncode == 0, r.stderr
    assert "mIoU" in r.stdout and "cut" in r.stdout and "grasp" in r.stdout
    [report] = json.loads(out.read_text())
    rows = report["rows"]
    # The test split of make_umd's instructions: knife frame 1, cut and grasp.
    assert sorted(row["affordance"] for row in rows) == ["cut", "grasp"]
    import affviz

    ds = affviz.open_dataset(root)
    sample = ds.sample(KNIFE[0])
    pred = LeftHalf().predict(sample, "")
    for row in rows:
        gt = sample.labels[row["affordance"]]
        assert row["fwb"] == pytest.approx(weighted_f_measure(pred, gt, shape=(sample.grid.height,
                                                                              sample.grid.width)), abs=1e-9)
        assert row["miou"] == pytest.approx(miou(pred, gt), abs=1e-9)
    ds.close()


def test_eval_2d_on_a_folder_with_a_2d_set_uses_it(tmp_path):
    make_umd(tmp_path / "data" / "2d")
    r = _eval(str(tmp_path / "data"), "--task", "2d", "--model", "tests.test_eval_2d_cli:left_half", "--json", "-")
    assert r.returncode == 0, r.stderr
    [report] = json.loads(r.stdout)
    assert {row["sample_id"] for row in report["rows"]} == {*KNIFE, *CUP}


def test_eval_2d_on_3d_objects_says_so(tmp_path):
    from tests.fixtures import native as fx_native

    root = tmp_path / "objects"
    fx_native.build_native(root)
    r = _eval(str(root), "--task", "2d", "--model", "tests.test_eval_2d_cli:left_half")
    assert r.returncode == 2 and "holds 3D objects" in r.stderr and str(root) in r.stderr
