"""The reference ports through the command line, as a researcher runs them: a checkpoint file saved like the
reference training scripts (random weights), ``affviz eval --model NAME=CKPT`` on a fixture of the port's dataset,
``affviz predict`` into a folder, and that folder evaluating to the very same table."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from affviz.benchmarks.fixtures import write_roberta_folder
from tests.fixtures import laso as fx_laso
from tests.fixtures.piad import build_piad
from tests.fixtures.piadv2 import build_piadv2
from tests.hang import HANG_S

REPO = Path(__file__).resolve().parents[1]
SMALL_ROBERTA = dict(num_hidden_layers=1, hidden_size=32, num_attention_heads=2, intermediate_size=64)


def affviz(*args, env=None):
    return subprocess.run([sys.executable, "-m", "affviz", *map(str, args)], capture_output=True, text=True,
                          timeout=HANG_S, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


def ports(tmp_path: Path):
    """(name, dataset builder, checkpoint writer) for each port; checkpoints as the reference scripts save them."""
    from affviz.models.great import GREATModel
    from affviz.models.iagnet import IAGNetModel
    from affviz.models.pointrefer import PointReferModel

    roberta = write_roberta_folder(tmp_path / "roberta", **SMALL_ROBERTA)

    def save(net, path: Path, prefix: str = "") -> Path:
        torch.save({"model": {prefix + k: v for k, v in net.state_dict().items()}, "optimizer": {}, "Epoch": 9},
                   path)
        return path

    return {
        "pointrefer": (lambda root: fx_laso.make_laso(root),
                       lambda p: save(PointReferModel.random(roberta, seed=1).net, p), roberta),
        "iagnet": (lambda root: build_piad(root), lambda p: save(IAGNetModel.random(seed=2).net, p), None),
        "great": (lambda root: build_piadv2(root),
                  lambda p: save(GREATModel.random(roberta, seed=3).net, p, prefix="module."), roberta),
    }


@pytest.mark.parametrize("name", ["pointrefer", "iagnet", "great"])
def test_port_checkpoint_eval_predict_roundtrip(name, tmp_path):
    build, write_ckpt, roberta = ports(tmp_path)[name]
    build(tmp_path / "data")
    ckpt = write_ckpt(tmp_path / f"{name}.pt")
    extra = ["--text-encoder", roberta] if roberta else []
    direct = affviz("eval", tmp_path / "data", "--model", f"{name}={ckpt}", "--split", "test", "--json", *extra)
    assert direct.returncode == 0, direct.stderr
    [d] = json.loads(direct.stdout)
    assert d["model"] == f"{name}[{name}]" and d["rows"] and not d["skipped"], d["skipped"]
    out = tmp_path / "pred"
    r = affviz("predict", tmp_path / "data", "--model", f"{name}={ckpt}", "--split", "test", "--out", out, *extra)
    assert r.returncode == 0, r.stderr
    saved = affviz("eval", tmp_path / "data", "--model", out, "--split", "test", "--json")
    assert saved.returncode == 0, saved.stderr
    [s] = json.loads(saved.stdout)
    assert s["tables"] == d["tables"] and s["seeds"] == d["seeds"]


def test_missing_text_encoder_says_what_to_place_where(tmp_path):
    _, write_ckpt, _ = ports(tmp_path)["pointrefer"]
    fx_laso.make_laso(tmp_path / "laso")
    ckpt = write_ckpt(tmp_path / "pointrefer.pt")
    env = {k: v for k, v in os.environ.items() if k != "AFFVIZ_ROBERTA"}
    r = subprocess.run([sys.executable, "-m", "affviz", "eval", str(tmp_path / "laso"), "--model",
                        f"pointrefer={ckpt}"], capture_output=True, text=True, timeout=HANG_S, cwd=REPO, env=env)
    assert r.returncode == 2
    assert "config.json" in r.stderr and "AFFVIZ_ROBERTA" in r.stderr and "--text-encoder" in r.stderr
