"""The highlighter through the real CLI (issue 15, Acceptance: "affviz predict ... run end to end, seeds give
identical results"; "bad input gets a clear message"): ``python -m affviz predict|eval`` as subprocesses on a
one-object 3D AffordanceNet release written by the test, with a random-weight CLIP folder the test wrote
(``AFFVIZ_CLIP``) and ``tests.highlighter_plugins:quick`` (6 steps, 64 px); and the CLIP paths, point clouds and
prompts the highlighter refuses, each with a message that names the file and what to put there.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from affviz.core.errors import AffvizError
from tests.fixtures.affordancenet import make_affordancenet
from tests.hang import HANG_S

ROOT = Path(__file__).resolve().parent.parent
QUICK = "tests.highlighter_plugins:quick"
POINTS = 256

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """A 3D AffordanceNet release of one 256-point test object with two affordances (two tasks)."""
    root = tmp_path_factory.mktemp("an")
    make_affordancenet(root, shapes_per_split={"test": 1}, partial_splits=(), rotate_splits=(),
                       num_points=POINTS, semi=False)
    return root


def affviz(*args: str | Path, clip: Path | None = None) -> subprocess.CompletedProcess:
    """``python -m affviz ARGS`` from the repository root, one torch thread, ``AFFVIZ_CLIP=clip`` (unset if None)."""
    env = {k: v for k, v in os.environ.items() if k != "AFFVIZ_CLIP"}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    if clip is not None:
        env["AFFVIZ_CLIP"] = str(clip)
    return subprocess.run([sys.executable, "-m", "affviz", *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=HANG_S)


def task_ids(dataset: Path) -> list[str]:
    from affviz.formats import open_dataset

    return sorted(t.id for t in open_dataset(dataset).tasks(None))


def arrays(folder: Path) -> dict[str, np.ndarray]:
    return {p.relative_to(folder).with_suffix("").as_posix(): np.load(p) for p in sorted(folder.rglob("*.npy"))}


def test_predict_writes_one_prediction_per_task_and_the_same_seeds_give_the_same_bytes(dataset, clip_folder,
                                                                                        tmp_path):
    runs = {}
    for name, extra in (("a", ()), ("b", ()), ("votes", ("--votes", "2"))):
        out = tmp_path / name
        proc = affviz("predict", dataset, "--model", QUICK, "--out", out, *extra, clip=clip_folder)
        assert proc.returncode == 0, proc.stderr
        assert "wrote 2 predictions of highlighter" in proc.stdout
        runs[name] = arrays(out)
    a, b, votes = runs["a"], runs["b"], runs["votes"]
    assert sorted(a) == task_ids(dataset) and len(a) == 2
    for tid, pred in a.items():
        assert pred.shape == (POINTS,) and pred.dtype == np.float32
        assert 0.0 <= pred.min() and pred.max() <= 1.0 and np.ptp(pred) > 0   # a field's answer, not a constant
        assert pred.tobytes() == b[tid].tobytes()                             # seed 0 twice: identical
        assert not np.array_equal(pred, votes[tid])                           # seeds 0, 1 averaged: another
    first, second = a.values()
    assert not np.array_equal(first, second)                                  # each task its own prompt
    manifest = json.loads((tmp_path / "votes" / "affviz-predictions.json").read_text())
    assert manifest["seeds"] == [0, 1] and manifest["spec"] == QUICK and manifest["skipped"] == []


def test_eval_prints_auc_and_aiou_rows(dataset, clip_folder):
    proc = affviz("eval", dataset, "--model", QUICK, "--json", clip=clip_folder)
    assert proc.returncode == 0, proc.stderr
    [result] = json.loads(proc.stdout)
    assert result["model"] == "highlighter" and result["skipped"] == []
    assert sorted(r["task"] for r in result["rows"]) == task_ids(dataset)
    for row in [*result["rows"], result["tables"]["overall"]]:
        assert 0.0 <= row["auc"] <= 1.0 and 0.0 <= row["aiou"] <= 1.0
    assert result["tables"]["overall"]["n_scored"] == 2


def _bad(dataset: Path, tmp_path: Path, clip: str | None) -> str:
    """stderr of ``affviz predict --model highlighter [--clip clip]``, which must exit 2 without a traceback."""
    proc = affviz("predict", dataset, "--model", "highlighter", *(("--clip", clip) if clip else ()),
                  "--out", tmp_path / "out")
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("affviz: error: ")
    assert not (tmp_path / "out").exists()
    return proc.stderr


def test_a_missing_clip_path_exits_2_naming_it_and_what_to_put_there(dataset, tmp_path):
    err = _bad(dataset, tmp_path, "/no/such/path")
    assert "/no/such/path" in err and "does not exist" in err
    assert "config.json" in err and "openai/clip-vit-base-patch32" in err and "--clip" in err
    err = _bad(dataset, tmp_path, None)                                       # neither --clip nor $AFFVIZ_CLIP
    assert "no CLIP given" in err and "AFFVIZ_CLIP" in err and "downloads nothing" in err


def test_a_clip_folder_without_config_json_exits_2_naming_the_missing_file(dataset, clip_folder, tmp_path):
    folder = tmp_path / "clip-no-config"
    folder.mkdir()
    for f in clip_folder.iterdir():
        if f.name != "config.json":
            (folder / f.name).write_bytes(f.read_bytes())
    err = _bad(dataset, tmp_path, str(folder))
    assert str(folder) in err and "lacks config.json" in err and "openai/clip-vit-base-patch32" in err
    assert "weights" not in err.split(" — ")[0]                               # only what is missing is named
    nothing = tmp_path / "not-a-clip"                                         # e.g. the dataset folder by mistake
    nothing.mkdir()
    err = _bad(dataset, tmp_path, str(nothing))
    assert str(nothing) in err and "holds no CLIP" in err
    assert "config.json" in err and "model.safetensors" in err and "vocab.json" in err


def test_a_plain_text_file_as_clip_exits_2_saying_what_a_clip_is(dataset, tmp_path):
    text = tmp_path / "clip-notes.txt"
    text.write_text("ViT-B/32 lives on the lab server\n")
    err = _bad(dataset, tmp_path, str(text))
    assert str(text) in err and "not a CLIP" in err
    assert "transformers CLIP folder" in err and "OpenCLIP checkpoint" in err and ".safetensors" in err


def test_one_point_and_an_empty_prompt_get_a_clear_error(clip_folder):
    from affviz.models.highlighter import create

    model = create(clip=clip_folder, strategy="question", steps=1, size=32, views=1, augs=0)
    with pytest.raises(AffvizError, match=r"at least 2 points.*\(1, 3\)"):
        model.predict(np.zeros((1, 3), np.float32), text="A 3D render of a gray mug with highlighted grasp regions.")
    with pytest.raises(AffvizError, match=r"at least 2 points.*\(0, 3\)"):
        model.predict(np.zeros((0, 3), np.float32), text="a mug")
    for empty in ("", "   \n"):
        with pytest.raises(AffvizError, match="prompt is empty") as err:
            model.predict(np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32), text=empty)
        assert "type a question" in str(err.value)
    basic = model.with_config(strategy="basic")
    with pytest.raises(AffvizError, match="needs the affordance") as err:
        basic.predict(np.ones((50, 3), np.float32), target={"affordance": " ", "shape": "mug"})
    assert "question" in str(err.value)
    with pytest.raises(AffvizError, match="all at one place"):
        model.predict(np.ones((50, 3), np.float32), text="a mug")


def test_bench_highlighter_is_listed(capsys):
    from affviz.cli import main

    assert main(["bench", "--list"]) == 0
    assert "highlighter" in capsys.readouterr().err.split("benchmarks: ")[1].strip().split(", ")
