"""The actionability commands (issue 13, Deliver 4-5 and the bench): ``affviz train maal|where2act-critic``,
``affviz eval --task actionability`` (MAAL's F-score and sample-success tables, and their JSON) and ``affviz bench
actionability``, run through the real CLI on a two-cabinet dataset with synthetic interactions in the recorded
JSON-lines format; and the bad inputs each refused with a clear message.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from affviz.cli import main
from tests.test_articulated_partnet import DRAWER_HANDLE_POINT, SIDE_POINT, write_cabinet

TINY = {"feat": 16, "width": 0.25, "nsample": 0.5, "centres": [32, 16, 8], "context_points": 128,
        "map_points": 128}
TINY_MAAL = json.dumps({**TINY, "dim": 16, "memory": 10, "candidates": 8})
TINY_CRITIC = json.dumps({**TINY, "hidden": 16, "directions": 8, "candidates": 8})


def _records(object_id: str, n: int = 20) -> list[dict]:
    """Pulls at the drawer handle succeed, pushes into the side panel fail (as the sim test finds), jittered."""
    rng = np.random.default_rng(len(object_id))
    out = []
    for k in range(n):
        good = k % 2 == 0
        p = np.asarray(DRAWER_HANDLE_POINT if good else SIDE_POINT) + rng.normal(scale=0.003, size=3)
        d = np.array([-1.0, 0.0, 0.0]) if good else np.array([0.0, -1.0, 0.0])
        d = d + rng.normal(scale=0.05, size=3)
        d /= np.linalg.norm(d)
        u = np.cross(d, [0.0, 1.0, 0.0] if good else [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        after = p + (np.array([0.05, 0, 0]) if good else 0.0)
        out.append({"object_id": object_id, "primitive": "pulling", "point": p.tolist(), "direction": d.tolist(),
                    "up": u.tolist(), "target_link": "link_0" if good else "link_2",
                    "target_joint": "joint_0" if good else None, "joint_names": ["joint_0", "joint_1"],
                    "qpos_before": [0.0, 0.0], "qpos_after": [0.05 if good else 0.0, 0.0],
                    "part_motion": 0.05 if good else 0.0, "touch_before": p.tolist(), "touch_after": after.tolist(),
                    "valid": True, "success": good, "steps": 1000, "timestep": 0.002, "trial": k, "seed": 0})
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("artds")
    for object_id in ("cab_train", "cab_test"):
        write_cabinet(d / object_id)
        inter = d / object_id / "interactions"
        inter.mkdir()
        (inter / "pulling.jsonl").write_text("".join(json.dumps(r) + "\n" for r in _records(object_id)))
    (d / "split.json").write_text(json.dumps({"train": ["cab_train"], "test": ["cab_test"]}))
    return d


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("ckpt")
    paths = {}
    for name, config in (("maal", TINY_MAAL), ("where2act-critic", TINY_CRITIC)):
        paths[name] = out / f"{name}.pt"
        rc = main(["train", name, "--dataset", str(dataset), "--primitive", "pulling", "--epochs", "1",
                   "--points", "256", "--batch", "4", "--quiet", "--config", config, "--out", str(paths[name])])
        assert rc == 0
    return paths


def test_train_writes_a_checkpoint_each_model_loads(trained, capsys):
    from affviz.models.actionability import create_actionability_model

    for name, path in trained.items():
        assert path.is_file()
        log = json.loads(Path(str(path) + ".json").read_text())
        # trials 4, 9, 14, 19 are held out for eval: 16 of the 20 train, of which 8 succeeded
        assert log["trials"] == 16 and log["successes"] == 8 and log["objects"] == ["cab_train"]
        model = create_actionability_model(name, checkpoint=path)
        assert 0.0 <= model.success(np.random.default_rng(0).random((300, 3)), 0, [1, 0, 0], [0, 0, 1]) <= 1.0


def test_eval_prints_maal_tables_and_json_per_primitive_and_split(dataset, trained, capsys, tmp_path):
    out = tmp_path / "eval.json"
    rc = main(["eval", "--task", "actionability", "--dataset", str(dataset),
               "--model", f"maal={trained['maal']}", "--model", f"where2act-critic={trained['where2act-critic']}",
               "--model", "random-actions", "--primitive", "pulling", "--points", "1", "--repeats", "1",
               "--surface-points", "256", "--quiet", "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "F-score (%)" in text and "Sample-Succ (%)" in text
    assert "Pulling (train cat.)" in text and "Pulling (test cat.)" in text
    assert ">= 0.5" in text and "FEWER than MAAL's 100 points x 10 repeats" in text
    report = json.loads(out.read_text())
    rows = {(r["primitive"], r["split"], r["model"]): r for r in report["results"]}
    assert set(rows) == {("pulling", s, m) for s in ("train", "test")
                         for m in ("maal", "where2act-critic", "random-actions")}
    # train cat.: the 4 held-out trials (2 succeeded); test cat.: all 20 (10 succeeded)
    assert rows["pulling", "train", "maal"]["trials"] == 4 and rows["pulling", "train", "maal"]["positives"] == 2
    assert rows["pulling", "test", "maal"]["trials"] == 20 and rows["pulling", "test", "maal"]["positives"] == 10
    # the all-positive reference (every trial predicted successful): F1 = 2p / (1 + p) with p = 1/2, on every row
    for r in rows.values():
        p = r["positives"] / r["trials"]
        assert r["all_positive_f"] == pytest.approx(100 * 2 * p / (1 + p))
    assert rows["pulling", "test", "random-actions"]["all_positive_f"] == pytest.approx(100 * 2 * 0.5 / 1.5)
    assert text.count("(all positive) ") == 2   # one reference line per block (the footnote has "(all positive):")
    # random-actions' likelihood is a coin: on 20 trials it is not the all-positive classifier
    assert rows["pulling", "test", "random-actions"]["recall"] < 100.0
    for r in rows.values():
        assert 0.0 <= r["f_score"] <= 100.0 and r["executed"] == 1 and 0.0 <= r["sample_success"] <= 100.0
    assert report["threshold"] == 0.5 and report["protocol"]["reduced"] is True
    ex = report["executions"]
    assert len(ex) == 6 and {"state_seed", "surface_seed", "qpos", "point", "direction", "up", "success"} <= set(ex[0])


def test_f_score_is_the_f1_of_the_successes():
    from affviz.articulated.evaluation import f_score

    f, p, r = f_score([0.9, 0.6, 0.2, 0.7], [True, False, True, True])
    assert (p, r) == pytest.approx((200 / 3, 200 / 3)) and f == pytest.approx(200 / 3)
    assert f_score([0.1, 0.2], [True, False])[0] == 0.0


def test_bench_actionability_runs_quick(capsys):
    rc = main(["bench", "actionability", "--quick", "--json"])
    assert rc == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert any(n.startswith("simulate pulling") and rows[n]["unit"] == "/s" for n in rows)
    for name in ("maal", "where2act-critic"):
        assert rows[f"{name} top-10 proposals"]["target"] == "<= 30 ms"
        assert any(n.startswith(f"{name} map") and rows[n]["median"] > 0 for n in rows)


@pytest.mark.parametrize("argv, message", [
    (["train", "maal", "--primitive", "tugging"], "no primitive 'tugging'"),
    (["eval", "--task", "actionability", "--model", "random-actions", "--primitive", "tugging"],
     "no primitive 'tugging'"),
    (["eval", "--task", "actionability", "--model", "maal9", "--primitive", "pulling"],
     "unknown actionability model 'maal9'"),
])
def test_bad_input_is_a_clear_message(dataset, argv, message, capsys):
    assert main([*argv[:2], "--dataset", str(dataset), *argv[2:]] if argv[0] == "train"
                else [*argv, "--dataset", str(dataset)]) == 2
    assert message in capsys.readouterr().err


def test_a_dataset_without_recorded_interactions_says_so(tmp_path, capsys):
    write_cabinet(tmp_path / "d" / "cab")
    (tmp_path / "d" / "split.json").write_text(json.dumps({"train": ["cab"], "test": []}))
    assert main(["train", "maal", "--dataset", str(tmp_path / "d"), "--primitive", "pushing"]) == 2
    err = capsys.readouterr().err
    assert "no valid recorded pushing interaction" in err and "affviz simulate" in err
    assert main(["eval", "--task", "actionability", "--dataset", str(tmp_path / "d"), "--model", "random-actions",
                 "--primitive", "pushing", "--quiet"]) == 2
    assert "no valid recorded pushing interaction" in capsys.readouterr().err
