"""2D metrics (IAG-Net 2D): mIoU and Margolin et al.'s F^w_beta on hand-made masks, against values computed by hand
and by a straightforward loop version of the formula written here; evaluate_2d's tables on a tiny image dataset."""
import json
import math

import numpy as np
import pytest

from affviz.core.errors import AffvizError
from affviz.core.metrics import miou, pixel_counts, segmentation_scores, weighted_f_measure
from affviz.core.sample import ImageGrid, Sample, Task
from affviz.evaluation2d import evaluate_2d, format_2d_tables, table_records_2d
from affviz.formats.base import Backend
from affviz.formats.dataset import Dataset

EPS = np.finfo(np.float64).eps


# ------------------------------------------------------------------------------------------------- reference
def loop_wfb(pred, gt, beta2=1.0):
    """F^w_beta written out pixel by pixel from Margolin et al. (CVPR 2014) and their WFb.m."""
    d = np.asarray(pred, dtype=float)
    fg = np.asarray(gt, dtype=float) >= 0.5
    h, w = fg.shape
    fg_pixels = [(r, c) for r in range(h) for c in range(w) if fg[r, c]]
    if not fg_pixels:
        return math.nan
    err = [[abs(d[r, c] - (1.0 if fg[r, c] else 0.0)) for c in range(w)] for r in range(h)]
    dist = [[0.0] * w for _ in range(h)]
    carried = [row[:] for row in err]
    for r in range(h):
        for c in range(w):
            if fg[r, c]:
                continue
            best = min((r - a) ** 2 + (c - b) ** 2 for a, b in fg_pixels)
            nearest = [(a, b) for a, b in fg_pixels if (r - a) ** 2 + (c - b) ** 2 == best]
            # The cases below are built so that equidistant foreground pixels carry the same error.
            assert len({err[a][b] for a, b in nearest}) == 1
            dist[r][c] = math.sqrt(best)
            carried[r][c] = err[nearest[0][0]][nearest[0][1]]
    weights = [[math.exp(-((i - 3) ** 2 + (j - 3) ** 2) / (2 * 5.0 ** 2)) for j in range(7)] for i in range(7)]
    total = sum(map(sum, weights))
    tp = fp = fn = 0.0
    for r in range(h):
        for c in range(w):
            if fg[r, c]:
                smoothed = sum(weights[i][j] / total * carried[r + i - 3][c + j - 3]
                               for i in range(7) for j in range(7)
                               if 0 <= r + i - 3 < h and 0 <= c + j - 3 < w)   # outside the image: 0
                fn += min(err[r][c], smoothed)
            else:
                fp += err[r][c] * (2 - 0.5 ** (dist[r][c] / 5))
    tp = len(fg_pixels) - fn
    recall = tp / (tp + fn)
    precision = tp / (EPS + tp + fp)
    return (1 + beta2) * precision * recall / (EPS + beta2 * precision + recall)


def block(h=12, w=12, rows=(5, 7), cols=(5, 7)):
    g = np.zeros((h, w))
    g[rows[0]:rows[1], cols[0]:cols[1]] = 1
    return g


# ------------------------------------------------------------------------------------------------- F^w_beta
def test_wfb_perfect_prediction_is_one():
    g = block()
    assert weighted_f_measure(g, g) == pytest.approx(1.0, abs=1e-12)
    assert weighted_f_measure(g.ravel(), g.ravel(), shape=g.shape) == pytest.approx(1.0, abs=1e-12)


def test_wfb_empty_prediction_is_zero():
    assert weighted_f_measure(np.zeros((12, 12)), block()) == pytest.approx(0.0, abs=1e-12)


def test_wfb_empty_ground_truth_is_nan():
    assert math.isnan(weighted_f_measure(block(), np.zeros((12, 12))))
    assert math.isnan(weighted_f_measure(np.zeros((12, 12)), np.zeros((12, 12))))


def test_wfb_soft_prediction_by_hand():
    # p = c on the foreground (at least 3 pixels from the border), 0 elsewhere: the smoothed error equals the
    # error, so Ew = 1 - c on the foreground and 0 on the background: R = c, P = 1, Q = 2c / (1 + c).
    g = block()
    for c in (0.25, 0.5, 0.9):
        assert weighted_f_measure(g * c, g) == pytest.approx(2 * c / (1 + c), abs=1e-9)
        assert weighted_f_measure(g * c, g, beta2=0.3) == pytest.approx(1.3 * c / (0.3 + c), abs=1e-9)


@pytest.mark.parametrize("distance", [1, 3, 5])
def test_wfb_false_positive_weighted_by_distance(distance):
    # One wrong pixel `distance` to the right of a 2 x 2 block: TPw = 4, FPw = B = 2 - 0.5^(distance / 5), R = 1.
    g = block()
    p = g.copy()
    p[5, 6 + distance] = 1.0
    precision = 4 / (4 + 2 - 0.5 ** (distance / 5))
    assert weighted_f_measure(p, g) == pytest.approx(2 * precision / (1 + precision), abs=1e-9)
    assert weighted_f_measure(p, g, beta2=0.3) == pytest.approx(1.3 * precision / (0.3 * precision + 1), abs=1e-9)


def test_wfb_half_overlap_matches_loop_version():
    g = block(rows=(3, 7), cols=(3, 7))
    p = block(rows=(3, 7), cols=(5, 9))
    got = weighted_f_measure(p, g)
    assert 0.0 < got < 1.0
    assert got == pytest.approx(loop_wfb(p, g), abs=1e-9)


@pytest.mark.parametrize("seed", range(8))
def test_wfb_matches_loop_version_on_random_boxes(seed):
    # A box ground truth (touching the border in some cases): every background pixel has one nearest foreground
    # pixel, so any soft prediction can be compared.
    rng = np.random.default_rng(seed)
    h, w = rng.integers(6, 16, size=2)
    r0, c0 = rng.integers(0, h - 1), rng.integers(0, w - 1)
    g = np.zeros((h, w))
    g[r0:rng.integers(r0 + 1, h + 1), c0:rng.integers(c0 + 1, w + 1)] = rng.choice([0.5, 0.8, 1.0])
    p = rng.random((h, w))
    p[rng.random((h, w)) < 0.3] = rng.choice([0.0, 1.0])
    for beta2 in (1.0, 0.3):
        assert weighted_f_measure(p, g, beta2) == pytest.approx(loop_wfb(p, g, beta2), abs=1e-9)


@pytest.mark.parametrize("seed", range(8))
def test_wfb_matches_loop_version_on_random_shapes(seed):
    # Any foreground shape; the prediction is one value on it (so equidistant foreground pixels carry one error)
    # and random off it (the distance-based importance of false positives).
    rng = np.random.default_rng(100 + seed)
    h, w = rng.integers(6, 16, size=2)
    g = (rng.random((h, w)) < rng.uniform(0.1, 0.5)).astype(float)
    g[rng.integers(h), rng.integers(w)] = 1.0
    p = rng.random((h, w)) * (rng.random((h, w)) < 0.4)
    p[g >= 0.5] = rng.uniform(0, 1)
    for beta2 in (1.0, 0.3):
        assert weighted_f_measure(p, g, beta2) == pytest.approx(loop_wfb(p, g, beta2), abs=1e-9)


def test_wfb_rejects_bad_input():
    g = block()
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        weighted_f_measure(g * 2, g)
    with pytest.raises(ValueError, match="same"):
        weighted_f_measure(g[:, :5], g)
    with pytest.raises(ValueError, match="not an image"):
        weighted_f_measure(g.ravel(), g.ravel(), shape=(5, 5))


# ------------------------------------------------------------------------------------------------- mIoU
def test_miou_perfect_prediction():
    g = np.array([1, 1, 0, 0, 0, 0], float)
    assert pixel_counts(g, g) == (2, 0, 0, 4)
    assert miou(g, g) == 1.0


def test_miou_empty_prediction():
    # affordance IoU 0, background IoU 4 / 6
    g = np.array([1, 1, 0, 0, 0, 0], float)
    s = segmentation_scores(pixel_counts(np.zeros(6), g))
    assert s["iou"] == 0.0
    assert s["miou"] == pytest.approx((0 + 4 / 6) / 2)


def test_miou_half_overlap_and_the_other_figures():
    g = np.array([1, 1, 1, 1, 0, 0, 0, 0, 0, 0], float)
    p = np.array([0, 0, 1, 1, 1, 1, 0, 0, 0, 0], float)
    assert pixel_counts(p, g) == (2, 2, 2, 4)
    s = segmentation_scores(pixel_counts(p, g))
    assert s["iou"] == pytest.approx(2 / 6)
    assert s["miou"] == pytest.approx((2 / 6 + 4 / 8) / 2)
    assert s["overall_acc"] == pytest.approx(6 / 10)
    assert s["mean_acc"] == pytest.approx((2 / 4 + 4 / 6) / 2)
    assert s["freq_acc"] == pytest.approx(4 / 10 * 2 / 6 + 6 / 10 * 4 / 8)


def test_miou_soft_prediction_thresholds_at_half():
    g = np.array([1.0, 0.5, 0.49, 0.0])          # soft ground truth: >= 0.5 is the affordance
    p = np.array([0.49, 0.5, 0.9, 0.1])          # predicted mask: >= 0.5
    assert pixel_counts(p, g) == (1, 1, 1, 1)
    assert miou(p, g) == pytest.approx((1 / 3 + 1 / 3) / 2)
    assert pixel_counts(p, g, threshold=0.95) == (0, 0, 2, 2)
    assert miou(p, g, threshold=0.95) == pytest.approx((0 + 2 / 4) / 2)


def test_miou_empty_ground_truth():
    # No affordance pixel and none predicted: only the background class counts (its IoU 1).
    s = segmentation_scores(pixel_counts(np.zeros(4), np.zeros(4)))
    assert s["miou"] == 1.0 and math.isnan(s["iou"])
    # One false positive: affordance IoU 0 / 1, background 3 / 4.
    assert miou(np.array([1.0, 0, 0, 0]), np.zeros(4)) == pytest.approx((0 + 3 / 4) / 2)


def test_miou_length_mismatch():
    with pytest.raises(ValueError):
        miou(np.zeros(4), np.zeros(5))


# ------------------------------------------------------------------------------------------------- evaluate_2d
H = W = 10
FG = [(4, 4), (4, 5), (5, 4), (5, 5)]        # every ground-truth block: 3 pixels or more from the border


def _mask(pixels, value=1.0):
    m = np.zeros(H * W, np.float32)
    for r, c in pixels:
        m[r * W + c] = value
    return m


class TinyImages(Backend):
    """Three 10 x 10 images held in memory; samples and tasks as a 2D format gives them."""

    format = "tiny2d"

    def __init__(self, root):
        self.root = root
        self.affordances = ["grasp", "cut"]
        self.classes = ["cup", "knife"]
        self.splits = ["test", "train"]
        self.problems = []
        self._samples = {
            "knife_1": ("knife", {"grasp": _mask(FG), "cut": _mask(FG)}),
            "cup_1": ("cup", {"grasp": _mask(FG), "cut": _mask(FG)}),
            "cup_2": ("cup", {"grasp": _mask([]), "cut": _mask(FG)}),
        }
        self._tasks = [
            Task("knife_1/grasp/0", "knife_1", "grasp", "test", "Grasp the knife"),
            Task("knife_1/cut/0", "knife_1", "cut", "test", "Use the knife to cut"),
            Task("cup_1/grasp/0", "cup_1", "grasp", "test", "Hold the cup"),
            Task("cup_2/grasp/0", "cup_2", "grasp", "test", "Hold the cup on the left"),
            Task("knife_1/grasp/1", "knife_1", "grasp", "test", "Hold the knife by its handle"),
            Task("cup_1/cut/0", "cup_1", "cut", "train", "Cut with the cup"),
            Task("cup_2/cut/0", "cup_2", "cut", "test", "Use the cup to cut"),
            Task("cup_1/cut/1", "cup_1", "cut", "test", "Cut, cup"),
        ]

    def sample_ids(self):
        return list(self._samples)

    def read_sample(self, sample_id):
        cls, labels = self._samples[sample_id]
        grid = ImageGrid(self.root / f"{sample_id}.png", H, W)
        return Sample(sample_id, cls, "test", grid.points(), labels=dict(labels), grid=grid)

    def tasks(self, split=None):
        return [t for t in self._tasks if split is None or t.split == split]


PREDICTIONS = {
    "knife_1/grasp/0": _mask(FG),                      # perfect: (4, 0, 0, 96), F^w 1
    "knife_1/cut/0": _mask([]),                        # empty: (0, 0, 4, 96), F^w 0
    "cup_1/grasp/0": _mask(FG, 0.5),                   # 0.5 on the block: mask perfect, F^w 2 * 0.5 / 1.5
    "cup_2/grasp/0": _mask([(0, 0), (9, 9)]),          # empty ground truth, 2 false positives: F^w skipped
    "knife_1/grasp/1": _mask([*FG, (4, 6)]),           # 1 false positive next to the block
    "cup_1/cut/0": _mask([]),                          # train split: not evaluated
    "cup_1/cut/1": np.zeros(7, np.float32),            # the wrong length: skipped
}


def _predict(sample, task):
    if task.id == "cup_2/cut/0":
        raise AffvizError("no prediction for this task", entry=task.id)
    return PREDICTIONS[task.id]


def _fp_next_to_block():
    precision = 4 / (4 + 2 - 0.5 ** (1 / 5))       # TPw 4, FPw = B at distance 1
    return 2 * precision / (1 + precision)


def _miou(tp, fp, fn, tn):
    return (tp / (tp + fp + fn) + tn / (tn + fp + fn)) / 2


@pytest.fixture()
def tiny(tmp_path):
    return Dataset(TinyImages(tmp_path))


def test_evaluate_2d_rows(tiny):
    ev = evaluate_2d(tiny, _predict, model="known")
    by_task = {r["task"]: r for r in ev.rows}
    assert list(by_task) == ["knife_1/grasp/0", "knife_1/cut/0", "cup_1/grasp/0", "cup_2/grasp/0",
                             "knife_1/grasp/1"]
    assert {s["task"] for s in ev.skipped} == {"cup_2/cut/0", "cup_1/cut/1"}
    assert "no prediction" in next(s["reason"] for s in ev.skipped if s["task"] == "cup_2/cut/0")
    r = by_task["knife_1/grasp/1"]
    assert (r["tp"], r["fp"], r["fn"], r["tn"]) == (4, 1, 0, 95)
    assert r["instruction"] == "Hold the knife by its handle" and r["object_class"] == "knife"
    assert r["miou"] == pytest.approx(_miou(4, 1, 0, 95))
    assert r["fwb"] == pytest.approx(_fp_next_to_block(), abs=1e-9)
    assert by_task["knife_1/grasp/0"]["fwb"] == pytest.approx(1.0, abs=1e-12)
    assert by_task["knife_1/cut/0"]["fwb"] == pytest.approx(0.0, abs=1e-12)
    assert by_task["cup_1/grasp/0"]["fwb"] == pytest.approx(2 / 3, abs=1e-9)
    assert math.isnan(by_task["cup_2/grasp/0"]["fwb"])


def test_evaluate_2d_tables_by_hand(tiny):
    t = evaluate_2d(tiny, _predict, model="known").tables
    # grasp pools knife_1/grasp/0, cup_1/grasp/0, cup_2/grasp/0, knife_1/grasp/1: (12, 3, 0, 385)
    grasp, cut = t["affordance"]["grasp"], t["affordance"]["cut"]
    assert (grasp["tp"], grasp["fp"], grasp["fn"], grasp["tn"], grasp["n"], grasp["n_scored"]) == (12, 3, 0, 385, 4, 3)
    assert grasp["miou"] == pytest.approx((12 / 15 + 385 / 388) / 2)
    assert grasp["iou"] == pytest.approx(12 / 15)
    fw_grasp = (1 + 2 / 3 + _fp_next_to_block()) / 3
    assert grasp["fwb"] == pytest.approx(fw_grasp, abs=1e-9)
    assert cut["miou"] == pytest.approx((0 + 96 / 100) / 2) and cut["fwb"] == pytest.approx(0.0, abs=1e-12)
    mean = t["affordance_mean"]
    assert mean["miou"] == pytest.approx((grasp["miou"] + cut["miou"]) / 2)
    assert mean["fwb"] == pytest.approx(fw_grasp / 2, abs=1e-9)
    # per object class: knife (8, 1, 4, 287), cup (4, 2, 0, 194)
    knife, cup = t["object_class"]["knife"], t["object_class"]["cup"]
    assert knife["miou"] == pytest.approx(_miou(8, 1, 4, 287))
    assert knife["fwb"] == pytest.approx((1 + 0 + _fp_next_to_block()) / 3, abs=1e-9)
    assert cup["miou"] == pytest.approx(_miou(4, 2, 0, 194)) and cup["fwb"] == pytest.approx(2 / 3, abs=1e-9)
    assert t["object_class_mean"]["miou"] == pytest.approx((knife["miou"] + cup["miou"]) / 2)
    # overall (Table 6's figures): (12, 3, 4, 481)
    o = t["overall"]
    assert o["miou"] == pytest.approx(_miou(12, 3, 4, 481))
    assert o["overall_acc"] == pytest.approx(493 / 500)
    assert o["mean_acc"] == pytest.approx((12 / 16 + 481 / 484) / 2)
    assert o["freq_acc"] == pytest.approx(16 / 500 * 12 / 19 + 484 / 500 * 481 / 488)
    assert o["fwb"] == pytest.approx((1 + 0 + 2 / 3 + _fp_next_to_block()) / 4, abs=1e-9)


def test_evaluate_2d_options(tiny):
    # F^w on the thresholded mask: cup_1/grasp/0's 0.5 block becomes the perfect mask.
    ev = evaluate_2d(tiny, _predict, fw_on_mask=True)
    assert {r["task"]: r for r in ev.rows}["cup_1/grasp/0"]["fwb"] == pytest.approx(1.0, abs=1e-12)
    # A higher threshold drops the 0.5 block from the mask; beta^2 0.3 changes only F^w.
    ev = evaluate_2d(tiny, _predict, threshold=0.75, beta2=0.3)
    row = {r["task"]: r for r in ev.rows}["cup_1/grasp/0"]
    assert (row["tp"], row["fn"]) == (0, 4)
    assert row["fwb"] == pytest.approx(1.3 * 0.5 / (0.3 + 0.5), abs=1e-9)
    # Every split: the train task too.
    assert "cup_1/cut/0" in {r["task"] for r in evaluate_2d(tiny, _predict, split=None).rows}
    # A prediction given as the (H, W) image is the same prediction; values outside [0, 1] are refused.
    as_image = evaluate_2d(tiny, lambda s, t: _predict(s, t).reshape(H, W) if t.id != "cup_1/cut/1" else
                           np.full(H * W, 1.5, np.float32))
    plain = evaluate_2d(tiny, _predict)
    assert as_image.as_dict()["rows"] == plain.as_dict()["rows"]   # as JSON: NaN is None there
    assert "[0, 1]" in next(s["reason"] for s in as_image.skipped if s["task"] == "cup_1/cut/1")


def test_report_json_and_printed_tables(tiny):
    ev = evaluate_2d(tiny, _predict, model="known")
    d = json.loads(json.dumps(ev.as_dict(), allow_nan=False))
    assert d["beta2"] == 1.0 and d["fw_on"] == "probability" and d["split"] == "test"
    assert next(r for r in d["rows"] if r["task"] == "cup_2/grasp/0")["fwb"] is None
    assert d["tables"]["affordance"]["grasp"]["tp"] == 12
    text = format_2d_tables(ev)
    grasp = ev.tables["affordance"]["grasp"]
    lines = text.splitlines()
    assert any(line.split()[:3] == ["grasp", f"{grasp['miou'] * 100:.2f}", f"{grasp['fwb'] * 100:.2f}"]
               for line in lines)
    mean = ev.tables["affordance_mean"]
    assert any(line.split()[:3] == ["Average", f"{mean['miou'] * 100:.2f}", f"{mean['fwb'] * 100:.2f}"]
               for line in lines)
    assert "per class:" in text and "skipped 2 tasks" in text
    two = format_2d_tables([ev, evaluate_2d(tiny, _predict, model="other", fw_on_mask=True)])
    assert "known mIoU" in two and "other F^w_b" in two
    recs = table_records_2d([ev])
    avg = next(r for r in recs if r["table"] == "affordance" and r["group"] == "Average")
    assert avg["mIoU"] == pytest.approx(mean["miou"] * 100)


def test_a_3d_sample_is_skipped(tmp_path):
    class WithCloud(TinyImages):
        def read_sample(self, sample_id):
            s = super().read_sample(sample_id)
            if sample_id == "cup_1":
                s.grid = None
            return s

    ev = evaluate_2d(Dataset(WithCloud(tmp_path)), _predict)
    reasons = {s["task"]: s["reason"] for s in ev.skipped}
    assert "not an image" in reasons["cup_1/grasp/0"]
