"""``affviz highlight-search``: the highlighter paper's grid search (Sections 4.1-4.4) on a validation split, its
tables (IoU at each configuration's best threshold, aIoU over thresholds 0 … 0.99), resuming, bad input.

The dataset is a tiny 3D AffordanceNet release (docs/formats.md §4) written here with plain pickle; the model is the
real highlighter with a random-weight CLIP (``tests.highlighter_plugins:quick``, 6 steps, 64 px)."""
from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.hang import HANG_S

pytestmark = pytest.mark.usefixtures("one_torch_thread")

REPO = Path(__file__).resolve().parents[1]
QUICK = "tests.highlighter_plugins:quick"
N = 512
GRID = ["--lr", "1e-3,1e-2", "--depth", "4", "--augs", "1", "--views", "2", "--strategy", "basic"]


def knife(seed: int) -> dict:
    """One AffordanceNet entry: a knife whose soft 'cut' labels are 0.8 on one side (x > 0.1) and 0.2 elsewhere,
    and 'grasp' the other way round."""
    rng = np.random.default_rng(seed)
    pts = rng.standard_normal((N, 3)) * 0.4
    side = pts[:, 0] > 0.1
    cut = np.where(side, 0.8, 0.2).astype(np.float32)
    return {"shape_id": f"k{seed}", "semantic class": "Knife", "affordance": ["cut", "grasp"],
            "full_shape": {"coordinate": pts, "label": {"cut": cut, "grasp": (1.0 - cut).astype(np.float32)}}}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("an")
    splits = {"val": [knife(0), knife(1)], "test": [knife(2)]}
    for split, entries in splits.items():
        with open(root / f"full_shape_{split}_data.pkl", "wb") as f:
            pickle.dump(entries, f, protocol=4)
    return root, splits


@pytest.fixture
def env(clip_folder, monkeypatch) -> dict:
    monkeypatch.setenv("AFFVIZ_CLIP", str(clip_folder))
    return {**os.environ, "AFFVIZ_CLIP": str(clip_folder), "OMP_NUM_THREADS": "1"}


def cli(root: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "affviz", "highlight-search", str(root), "--model", QUICK, "--affordance", "cut",
            *GRID, "--out", str(out), *extra]


def run_cli(env: dict, root: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    r = subprocess.run(cli(root, out, *extra), cwd=REPO, env=env, capture_output=True, text=True, timeout=HANG_S)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def runs_in(out: Path) -> dict[str, float]:
    return {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.npz")}


def hand_iou(p: np.ndarray, positive: np.ndarray, thr: float) -> float:
    inter = union = 0
    for pi, ti in zip(p.tolist(), positive.tolist()):
        hit = pi >= thr
        inter += hit and ti
        union += hit or ti
    return inter / union


def test_the_tables_of_a_2x1_grid_match_a_hand_computation_and_a_second_run_does_nothing(data, env, tmp_path):
    root, splits = data
    out = tmp_path / "search"
    r = run_cli(env, root, out)
    assert "highlight-search" in r.stderr and "4/4" in r.stderr          # the progress bar, on stderr
    assert "affviz: 4 run(s) made, 0 reused" in r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith(f"highlight-search on {root} (val): 2 tasks (cut), 2 configurations, 4/4 runs done")
    head = next(i for i, ln in enumerate(lines) if ln.startswith("Config "))
    assert lines[head].split() == ["Config", "Prompt", "Strategy", "Threshold", "Learning", "Rate", "Depth", "Num.",
                                   "Aug", "Views", "IoU", "aIoU", "Tasks"]
    rows = {ln.split()[1]: ln.split() for ln in lines[head + 1:head + 3]}
    assert set(rows) == {"1", "2"} and rows["1"][2:3] + rows["1"][4:8] == ["Basic", "0.001", "4", "1", "2"]
    assert rows["2"][4] == "0.01"
    assert "Best configuration (highest aIoU): Config" in r.stdout
    assert len(runs_in(out)) == 4

    # Resume of a finished search: nothing runs, no file is rewritten; --json gives the figures.
    before = runs_in(out)
    again = run_cli(env, root, out, "--json")
    assert "affviz: 0 run(s) made, 4 reused" in again.stderr
    assert runs_in(out) == before
    js = json.loads(again.stdout)
    assert js["runs_done"] == js["runs_total"] == 4 and js["ran"] == 0 and js["reused"] == 4

    # Config 1 by hand from the saved probabilities and the labels written above (GT >= 0.5 is the affordance).
    saved = {}
    for p in (out / "runs").glob("*.npz"):
        with np.load(p) as z:
            meta = json.loads(str(z["meta"]))
            saved[(meta["config"], meta["task"])] = z["probabilities"].copy()
    c1 = js["configs"][0]
    assert (c1["id"], c1["lr"], c1["depth"], c1["augs"], c1["views"], c1["strategy"]) == (1, 1e-3, 4, 1, 2, "basic")
    key = next(k for k, _ in saved if k.startswith("lr=0.001,"))
    thresholds = [i / 100 for i in range(100)]
    curves = []
    for i, entry in enumerate(splits["val"]):
        probs = saved[(key, f"val/{i}/cut")]
        positive = entry["full_shape"]["label"]["cut"] >= 0.5
        curves.append([hand_iou(probs, positive, t) for t in thresholds])
    mean_curve = np.mean(curves, axis=0)
    best = int(np.argmax(mean_curve))
    assert c1["threshold"] == pytest.approx(thresholds[best])
    assert c1["iou"] == pytest.approx(mean_curve[best], abs=1e-12)
    assert c1["aiou"] == pytest.approx(np.mean(curves), abs=1e-12)
    assert rows["1"][3] == f"{thresholds[best]:.2f}"
    assert rows["1"][8:10] == [f"{mean_curve[best]:.4f}", f"{np.mean(curves):.4f}"]
    # The per-object table of the best configuration: its two knives and their mean.
    b = js["best"]
    assert [o["task"] for o in b["objects"]] == ["val/0/cut", "val/1/cut"]
    assert np.mean([o["iou"] for o in b["objects"]]) == pytest.approx(b["iou"], abs=1e-12)
    mean_line = next(ln for ln in lines if ln.startswith("Mean"))
    assert mean_line.split()[1:] == [f"{b['iou']:.4f}", f"{b['aiou']:.4f}"]


def test_a_search_killed_half_way_resumes_to_the_table_of_an_unstopped_one(data, env, tmp_path):
    from affviz.formats import open_dataset
    from affviz.highlight_search import highlight_search
    from affviz.models.registry import open_model

    root, _ = data
    steps = ("--steps", "12")
    killed = tmp_path / "killed"
    proc = subprocess.Popen(cli(root, killed, *steps), cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + HANG_S
        while not runs_in(killed) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=HANG_S)
    done = len(runs_in(killed))
    assert 1 <= done < 4, done
    resumed = run_cli(env, root, killed, *steps)
    assert f"affviz: {4 - done} run(s) made, {done} reused" in resumed.stderr
    grid: dict[str, list] = {"lr": [1e-3, 1e-2], "depth": [4], "augs": [1], "views": [2], "strategy": ["basic"]}
    whole = highlight_search(open_dataset(root), open_model(QUICK), grid, split="val", affordance="cut", steps=12,
                             out=tmp_path / "whole", progress=False)
    assert resumed.stdout == whole.format() + "\n"
    assert len(runs_in(killed)) == 4


def test_a_search_stopped_after_one_run_resumes_and_a_wider_grid_reuses_the_runs_it_shares(data, env, tmp_path):
    from affviz.formats import open_dataset
    from affviz.highlight_search import highlight_search
    from affviz.models.registry import open_model

    root, _ = data
    ds = open_dataset(root)
    model = open_model(QUICK)
    grid: dict[str, list] = {"lr": [1e-3, 1e-2], "depth": [4], "augs": [1], "views": [2], "strategy": ["basic"]}
    kw: dict[str, Any] = {"split": "val", "affordance": "cut", "progress": False}
    first = highlight_search(ds, model, grid, out=tmp_path / "a", stop_after=1, **kw)
    assert (first.ran, first.reused, first.complete) == (1, 0, False)
    assert "1/4 runs done" in first.format() and "1/2" in first.format()     # Config 1 has one of its two tasks
    rest = highlight_search(ds, model, grid, out=tmp_path / "a", **kw)
    assert (rest.ran, rest.reused, rest.complete) == (3, 1, True)
    whole = highlight_search(ds, model, grid, out=tmp_path / "b", **kw)
    assert rest.format() == whole.format()
    for k, run in whole.runs.items():
        assert np.array_equal(rest.runs[k].probabilities, run.probabilities)
    wider = highlight_search(ds, model, {**grid, "depth": [4, 3]}, out=tmp_path / "a", **kw)
    assert (wider.ran, wider.reused, len(wider.configs)) == (4, 4, 4)


def test_the_default_grid_is_the_papers_and_the_help_says_how_big_it_is(capsys):
    from affviz.cli import main
    from affviz.highlight_search import grid_configs

    configs = grid_configs()
    assert len(configs) == 3 * 3 * 2 * 5 * 3 == 270
    assert {c.strategy for c in configs} == {"basic", "action", "affordance_specific"}
    assert {c.views for c in configs} == {2, 3, 4, 5, 7} and {c.lr for c in configs} == {1e-3, 1e-4, 1e-5}
    with pytest.raises(SystemExit):
        main(["highlight-search", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "270 configurations per task" in text and "hours to days" in text
    assert "--strategy STRATEGY prompt strategies (default basic,action,affordance_specific)" in text


def test_iou_curve_equals_a_loop_over_thresholds():
    from affviz.highlight_search import THRESHOLDS, iou_curve

    rng = np.random.default_rng(3)
    p = rng.random(300)
    t = rng.random(300) >= 0.7
    assert len(THRESHOLDS) == 100 and THRESHOLDS[0] == 0 and THRESHOLDS[-1] == 0.99
    assert np.allclose(iou_curve(p, t), [hand_iou(p, t, thr) for thr in THRESHOLDS], atol=1e-15)
    assert np.isnan(iou_curve(p, np.zeros(300, bool))).all()


@pytest.mark.parametrize("args, words", [
    (["--strategy", "basic,nope"], "unknown prompt strategy 'nope'"),
    (["--strategy", ""], "empty grid: --strategy gives no value"),
    (["--views", ","], "empty grid: --views gives no value"),
    (["--lr", "fast"], "bad --lr value"),
    (["--split", "train"], "split 'train' has no tasks"),
    (["--split", "test", "--class", "mug"], "split 'test' has no tasks with class 'mug'"),
])
def test_bad_input_is_a_clear_message_and_exit_code_2(data, env, tmp_path, capsys, args, words):
    from affviz.cli import main

    root, _ = data
    out = tmp_path / "out"
    assert main(["highlight-search", str(root), "--model", QUICK, "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("affviz: error: ") and words in err, err   # refused before the CLIP is loaded
    assert not (out / "runs").exists() or not any((out / "runs").iterdir())


def test_an_out_folder_of_another_search_or_of_other_files_is_refused(data, env, tmp_path, capsys):
    from affviz.cli import main

    root, _ = data
    out = tmp_path / "out"
    base = ["highlight-search", str(root), "--model", QUICK, "--affordance", "cut", "--lr", "1e-3", "--depth", "4",
            "--augs", "1", "--views", "2", "--strategy", "basic", "--out", str(out)]
    assert main(base) == 0
    capsys.readouterr()
    assert main([*base, "--steps", "7"]) == 2
    assert "holds a search with another config (steps 6, now 7)" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine\n")
    assert main([*base[:-1], str(other)]) == 2
    assert "holds no highlight-search results" in capsys.readouterr().err


def test_a_strategy_without_a_template_skips_those_runs_and_an_edited_prompt_runs_again(data, env, tmp_path):
    from affviz.formats import open_dataset
    from affviz.highlight_search import highlight_search
    from affviz.models.registry import open_model

    root, _ = data
    ds = open_dataset(root)
    grid: dict[str, list] = {"lr": [1e-3], "depth": [4], "augs": [1], "views": [2],
                             "strategy": ["basic", "affordance_specific"]}
    kw: dict[str, Any] = {"split": "val", "object_class": "knife", "progress": False, "out": tmp_path / "s"}
    res = highlight_search(ds, open_model(QUICK), grid, **kw)
    # 2 configurations x 4 tasks (2 knives x cut, grasp); the paper has no affordance-specific prompt for grasp.
    assert (res.ran, len(res.runs), res.total) == (6, 6, 8)
    assert sorted((s["config"], s["task"]) for s in res.skipped) == [(2, "val/0/grasp"), (2, "val/1/grasp")]
    assert "no affordance_specific prompt for the affordance 'grasp'" in res.skipped[0]["reason"]
    table = res.format()
    assert "6/8 runs done" in table and "2 run(s) skipped, e.g. Config 2 on val/0/grasp" in table
    row = next(ln for ln in table.splitlines() if ln.startswith("Config 2 "))
    assert row.split()[2] == "Affordance-Specific" and row.endswith(" 2/4")
    assert "Best configuration per affordance" in table

    # A prompt file changing the basic prompt: exactly the basic runs are made again.
    prompts = tmp_path / "prompts.csv"
    prompts.write_text("affordance,strategy,template\n*,basic,a gray {shape} with its {affordance} part lit\n")
    again = highlight_search(ds, open_model(QUICK, prompts=prompts), grid, **kw)
    assert (again.ran, again.reused) == (4, 2)
    assert {r.prompt for (key, _), r in again.runs.items() if key.endswith("strategy=basic")} == {
        "a gray knife with its cut part lit", "a gray knife with its grasp part lit"}
