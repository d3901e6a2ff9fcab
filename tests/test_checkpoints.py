"""Reading reference checkpoints (affviz.models.checkpoints): key fixes, safe loading, mismatch reports."""
from __future__ import annotations

import argparse

import pytest
import torch
from torch import nn

from affviz.core.errors import FormatError
from affviz.models.checkpoints import TRUST_ENV_VAR, fix_reference_keys, load_weights, read_checkpoint
from affviz.models.registry import ModelError


class Net(nn.Module):
    def __init__(self, width: int = 3):
        super().__init__()
        self.a = nn.Linear(2, width)
        self.bn = nn.BatchNorm1d(width)
        self.layers = nn.ModuleList(nn.Linear(width, width) for _ in range(12))


def state(width: int = 3) -> dict:
    torch.manual_seed(0)
    return Net(width).state_dict()


def test_reference_layout_is_read_and_keys_fixed(tmp_path):
    sd = state()
    saved = {f"module.{k}": v for k, v in sd.items()}
    saved["module.text_encoder.embeddings.position_ids"] = torch.arange(5)[None]
    saved["embeddings.position_ids"] = torch.arange(5)[None]
    f = tmp_path / "best.pt"
    torch.save({"model": saved, "optimizer": {"state": {}, "param_groups": []}, "Epoch": 7}, f)
    got = read_checkpoint(f)
    assert list(got) == list(sd)
    assert all(torch.equal(got[k], sd[k]) for k in sd)


@pytest.mark.parametrize("layout", ["state_dict", "bare"])
def test_other_layouts(tmp_path, layout):
    sd = state()
    f = tmp_path / "w.pth"
    torch.save({"state_dict": sd, "epoch": 1} if layout == "state_dict" else sd, f)
    got = read_checkpoint(str(f))
    assert list(got) == list(sd)


def test_only_a_leading_module_prefix_is_stripped():
    got = fix_reference_keys({"module.module.x": torch.ones(1), "decoder.module.y": torch.ones(1)})
    assert list(got) == ["module.x", "decoder.module.y"]


def test_missing_folder_and_garbage_files_name_the_file(tmp_path):
    for path, words in [(tmp_path / "none.pt", "does not exist"), (tmp_path, "folder")]:
        with pytest.raises(FormatError, match=words) as e:
            read_checkpoint(path)
        assert str(path) in str(e.value)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(FormatError, match="not a readable PyTorch checkpoint") as e:
        read_checkpoint(bad)
    assert "bad.pt" in str(e.value)
    odd = tmp_path / "odd.pt"
    torch.save({"epoch": 3, "note": "no weights"}, odd)
    with pytest.raises(FormatError, match="no state dict found.*epoch, note"):
        read_checkpoint(odd)


def test_pickled_objects_are_refused_unless_trusted(tmp_path, monkeypatch):
    f = tmp_path / "args.pt"
    torch.save({"model": state(), "args": argparse.Namespace(lr=1e-4)}, f)
    monkeypatch.delenv(TRUST_ENV_VAR, raising=False)
    with pytest.raises(FormatError, match=r"argparse\.Namespace") as e:
        read_checkpoint(f)
    assert TRUST_ENV_VAR in str(e.value) and "args.pt" in str(e.value)
    assert list(read_checkpoint(f, trusted=True)) == list(state())
    monkeypatch.setenv(TRUST_ENV_VAR, "1")
    assert list(read_checkpoint(f)) == list(state())


def test_strict_load_and_an_unchanged_caller_dict():
    sd = state()
    before = dict(sd)
    net = Net()
    assert load_weights(net, sd, file="x.pt", model="Net") is net
    assert not net.training and not any(p.requires_grad for p in net.parameters())  # ready for inference
    assert torch.equal(net.a.weight, sd["a.weight"])
    assert sd == before and list(sd) == list(before)


def test_mismatches_are_listed_with_counts_file_and_model():
    sd = state()
    del sd["a.bias"]
    sd["extra.weight"] = torch.zeros(1)
    sd["bn.weight"] = torch.ones(4)
    for i in range(12):
        sd[f"junk.{i}"] = torch.zeros(1)
    keys = list(sd)
    with pytest.raises(ModelError) as e:
        load_weights(Net(), sd, file="ckpt/best.pt", model="PointRefer")
    msg = str(e.value)
    assert "ckpt/best.pt" in msg and "PointRefer" in msg
    assert "1 missing keys: a.bias" in msg
    assert "13 unexpected keys: extra.weight" in msg and "(3 more)" in msg
    assert "1 shape mismatches: bn.weight (4,) in the file, (3,) in PointRefer" in msg
    assert "is this a checkpoint of PointRefer" in e.value.fix
    assert list(sd) == keys  # not changed
    with pytest.raises(ModelError) as e:
        load_weights(Net(), {"a.weight": torch.zeros(3, 2)}, file=None, model="M", fix="do this")
    assert e.value.fix == "do this"


def test_weights_go_into_a_network_in_one_place():
    """Every ``load_state_dict`` call in the library is :func:`load_weights`' own, except training's resume (its own
    snapshot, into the network it is still training) and the slow test-only reference sharing weights."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "affviz"
    allowed = {"models/checkpoints.py": 1,
               "models/training.py": 2,               # resume: the network and its optimizer
               "models/_reference_pointnet2.py": 2}   # BenchmarkPair: the fast layers' weights into the reference
    calls: dict[str, int] = {}
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        n = sum(isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr == "load_state_dict" for node in ast.walk(tree))
        if n:
            calls[path.relative_to(root).as_posix()] = n
    assert calls == allowed, "load weights with affviz.models.checkpoints.load_weights"
