"""`affviz eval --settings`: QueryMe's Table 1 layout (a column group per PIAD / PIADv2 setting), a checkpoint per
setting through ``{setting}``, factory keywords in a model spec (``NAME[key=value]``: Table 2's ablations), and the
noise sweep with image + knowledge models.

The models below are real ``module:factory`` models (``tests.test_eval_settings:checkpointed``): their answer is a
ramp along the axis their checkpoint file names, so a wrong checkpoint for a setting changes the table."""
from __future__ import annotations

import json
import zlib
from pathlib import Path

import numpy as np
import pytest

from affviz.core.errors import AffvizError
from affviz.evaluation import SETTING_TITLES, evaluate, evaluate_settings, setting_spec
from affviz.formats import open_dataset
from affviz.models.registry import ModelError, ModelSpec, open_model
from tests.fixtures.piad import build_piad
from tests.fixtures.piadv2 import build_piadv2

REPO = Path(__file__).resolve().parents[1]
V2_SETTINGS = ("Seen", "Unseen_obj", "Unseen_aff")
CALLS: list[tuple[Path | None, dict]] = []     # (checkpoint, keywords) of every `checkpointed` factory call


# --- the models -----------------------------------------------------------------------------------------------------
def _ramp(points, axis: int, flip: bool, power: float = 1.0) -> np.ndarray:
    v = np.asarray(points, dtype=np.float64)[:, axis]
    v = (v - v.min()) / (np.ptp(v) + 1e-12)
    return ((1.0 - v if flip else v) ** power).astype(np.float32)


class RampModel:
    """An image model (PIAD / PIADv2 tasks carry images, no questions) answering a fixed ramp."""

    inputs = frozenset({"image"})

    def __init__(self, name: str, axis: int, flip: bool, power: float = 1.0):
        self.name, self.axis, self.flip, self.power = name, axis, flip, power

    def predict(self, points, *, image=None, seed=0, **_):
        if image is None:
            raise ValueError("needs an image")
        return _ramp(points, self.axis, self.flip, self.power)


def checkpointed(checkpoint=None, *, power: float = 1.0, flip: bool | None = None):
    """Its 'weights' are a JSON file {"axis": 0..2, "flip": bool}; ``power`` and ``flip`` are factory keywords."""
    CALLS.append((None if checkpoint is None else Path(checkpoint), {"power": power, "flip": flip}))
    if checkpoint is None:
        raise ModelError("checkpointed needs a checkpoint")
    w = json.loads(Path(checkpoint).read_text())
    return RampModel("checkpointed", int(w["axis"]), w["flip"] if flip is None else flip, power)


class KnowledgeModel:
    """A PIADv2 model reading the image and the knowledge texts (GREAT's and QueryMe's inputs)."""

    name = "knowing"
    inputs = frozenset({"image", "knowledge"})

    def predict(self, points, *, image=None, knowledge=None, seed=0, **_):
        if image is None or not knowledge or len(knowledge["human"]) != 3 or not knowledge["object"]:
            raise ValueError("needs an image and both knowledge texts")
        axis = zlib.crc32(knowledge["object"].encode()) % 3
        return _ramp(points, axis, bool(np.asarray(image).mean() < 128))


def knowing(**_):
    return KnowledgeModel()


# --- fixtures -------------------------------------------------------------------------------------------------------
@pytest.fixture
def v2(tmp_path) -> Path:
    """A PIADv2 folder with all three settings (Unseen_*: train + test, as the release), each its own data."""
    root = tmp_path / "PIADv2"
    for seed, s in enumerate(V2_SETTINGS):
        build_piadv2(root, setting=s, splits=("train", "val", "test") if s == "Seen" else ("train", "test"),
                     seed=seed)
    return root


def write_checkpoints(folder: Path, settings, *, stem: str = "best_{}") -> dict[str, Path]:
    """One checkpoint per setting (``best_seen.json``, ...): a different axis each, so a mix-up shows."""
    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for k, s in enumerate(settings):
        out[s] = folder / f"{stem.format(s.lower())}.json"
        out[s].write_text(json.dumps({"axis": k % 3, "flip": bool(k % 2)}))
    return out


def direct(root: Path, setting: str, model) -> dict:
    """``evaluate()`` of one setting opened by hand, with the PIAD protocol's one pass seeded 42."""
    ds = open_dataset(root, setting=setting)
    return evaluate(ds, model, split="test", seeds=(42,), progress=False).tables["overall"]


# --- the table ------------------------------------------------------------------------------------------------------
def test_the_table_is_evaluate_run_on_each_setting(v2, tmp_path):
    ckpts = write_checkpoints(tmp_path / "ckpts", V2_SETTINGS)
    spec = f"tests.test_eval_settings:checkpointed={tmp_path / 'ckpts'}/best_{{setting}}.json"

    def models_of(s):
        return {"ckpt": open_model(setting_spec(spec, s)), "knowing": knowing()}

    table = evaluate_settings(v2, models_of, progress=False)
    assert table.settings == V2_SETTINGS and table.split == "test" and list(table.results) == ["ckpt", "knowing"]
    for s in V2_SETTINGS:
        for label, model in (("ckpt", checkpointed(ckpts[s])), ("knowing", knowing())):
            want = direct(v2, s, model)
            for key in ("auc", "aiou"):
                assert table.cell(label, s, key) == pytest.approx(want[key] * 100, abs=1e-9)
            for key in ("sim", "mae"):
                assert table.cell(label, s, key) == pytest.approx(want[key], abs=1e-12)
    # Each setting was scored with its own checkpoint and data: the figures differ across settings.
    assert len({round(table.cell("ckpt", s, "auc"), 6) for s in V2_SETTINGS}) == 3
    recs = table.records()
    assert [(r["model"], r["setting"]) for r in recs] == [(m, s) for m in ("ckpt", "knowing") for s in V2_SETTINGS]
    assert all(r["n"] == 3 and r["skipped"] == 0 and r["seeds"] == "42" for r in recs)
    assert set(recs[0]) >= {"AUC", "aIoU", "SIM", "MAE"}


def test_the_layout_is_the_papers_table_1(v2, tmp_path):
    write_checkpoints(tmp_path / "ckpts", V2_SETTINGS)
    spec = f"tests.test_eval_settings:checkpointed={tmp_path / 'ckpts'}/best_{{setting}}.json"
    table = evaluate_settings(v2, lambda s: {"ckpt": open_model(setting_spec(spec, s)), "knowing": knowing()},
                              progress=False)
    lines = table.format().splitlines()
    assert lines[0].startswith("PIADv2 settings · split test · mean of 1 pass seeded 42 · AUC and aIoU x 100")
    titles = lines[1]
    at = [titles.index(SETTING_TITLES[s]) for s in V2_SETTINGS]   # Seen, Unseen Object, Unseen Affordance
    assert at == sorted(at) and "Unseen Object" in titles and "Unseen Affordance" in titles
    assert lines[2].split() == ["model", *["AUC", "↑", "aIoU", "↑", "SIM", "↑", "MAE", "↓"] * 3]
    rows = {ln.split()[0]: ln for ln in lines[3:5]}
    assert set(rows) == {"ckpt", "knowing"}
    best = table.best()
    for m, line in rows.items():
        cells = line.split()[1:]
        assert len(cells) == 12
        k = 0
        for s in V2_SETTINGS:
            for key, digits in (("auc", 2), ("aiou", 2), ("sim", 3), ("mae", 3)):
                assert float(cells[k].rstrip("*")) == pytest.approx(table.cell(m, s, key), abs=0.6 * 10 ** -digits)
                assert cells[k].endswith("*") == ((m, s, key) in best)
                k += 1
    # One best per column (or a tie): the larger AUC / aIoU / SIM, the smaller MAE.
    for s in V2_SETTINGS:
        for key, pick in (("auc", max), ("sim", max), ("mae", min)):
            vals = {m: round(table.cell(m, s, key), 2 if key == "auc" else 3) for m in rows}
            assert {m for m, v in vals.items() if v == pick(vals.values())} == {m for m in rows if (m, s, key) in best}
    md = table.format(markdown=True).splitlines()
    assert md[1].startswith("| model | Seen AUC ↑ |") and md[1].count("|") == 14 and "Unseen Affordance MAE ↓" in md[1]
    assert sum(line.count("**") for line in md[3:5]) == 2 * len(best)


def test_piad_has_seen_and_unseen_and_a_mapping_names_the_settings(tmp_path):
    root = tmp_path / "PIAD"
    for seed, s in enumerate(("Seen", "Unseen")):
        build_piad(root, setting=s, seed=seed)
    models = {s: {"a": RampModel("a", 0, False), "b": RampModel("b", 2, True)} for s in ("unseen", "Seen")}
    table = evaluate_settings(root, models, progress=False)
    assert table.dataset_format == "piad" and table.settings == ("Unseen", "Seen")   # the mapping's order
    for s in ("Seen", "Unseen"):
        assert table.cell("b", s, "aiou") == pytest.approx(direct(root, s, RampModel("b", 2, True))["aiou"] * 100)
    assert evaluate_settings(root, lambda s: {"a": RampModel("a", 0, False)}, progress=False).settings == \
        ("Seen", "Unseen")


# --- {setting}: a checkpoint per setting ----------------------------------------------------------------------------
def test_the_setting_placeholder_reaches_the_factory_per_setting(v2, tmp_path, capsys):
    from affviz.cli import main

    lower = write_checkpoints(tmp_path / "lower", V2_SETTINGS)
    spelled = write_checkpoints(tmp_path / "spelled", V2_SETTINGS, stem="G_{}")
    for s in V2_SETTINGS:   # {Setting}: the folder's own spelling
        spelled[s] = spelled[s].rename(spelled[s].with_name(f"G_{s}.json"))
    CALLS.clear()
    rc = main(["eval", str(v2), "--settings", "--json",
               "--model", f"tests.test_eval_settings:checkpointed={tmp_path}/lower/best_{{setting}}.json",
               "--model", f"tests.test_eval_settings:checkpointed[power=2]={tmp_path}/spelled/G_{{Setting}}.json"])
    assert rc == 0, capsys.readouterr().err
    assert [c[0] for c in CALLS] == [p for s in V2_SETTINGS for p in (lower[s], spelled[s])]
    assert [c[1]["power"] for c in CALLS] == [1.0, 2] * 3
    out = json.loads(capsys.readouterr().out)
    labels = {r["model"] for r in out["records"]}
    assert labels == {"tests.test_eval_settings:checkpointed[best_{setting}]",
                      "tests.test_eval_settings:checkpointed[power=2][G_{Setting}]"}
    # A checkpoint missing for one setting is refused before any model is built.
    lower["Unseen_aff"].unlink()
    CALLS.clear()
    rc = main(["eval", str(v2), "--settings",
               "--model", f"tests.test_eval_settings:checkpointed={tmp_path}/lower/best_{{setting}}.json"])
    err = capsys.readouterr().err
    assert rc == 2 and "best_unseen_aff.json" in err and "Unseen_aff" in err and CALLS == []
    # Without --settings, {setting} stands for nothing: said so.
    rc = main(["eval", str(v2), "--model", f"tests.test_eval_settings:checkpointed={tmp_path}/lower/{{setting}}.json"])
    assert rc == 2 and "--settings" in capsys.readouterr().err


def test_a_prediction_folder_per_setting(v2, tmp_path, capsys):
    from affviz.cli import main

    for s in V2_SETTINGS:
        assert main(["predict", str(v2 / "Data" / s), "--model", "tests.test_eval_settings:knowing",
                     "--out", str(tmp_path / "preds" / s.lower()), "--split", "test"]) == 0
    capsys.readouterr()
    assert main(["eval", str(v2), "--settings", "--json", "--model", f"{tmp_path}/preds/{{setting}}",
                 "--model", "tests.test_eval_settings:knowing"]) == 0
    recs = json.loads(capsys.readouterr().out)["records"]
    by = {(r["model"], r["setting"]): r for r in recs}
    for s in V2_SETTINGS:
        assert by[(f"{tmp_path}/preds/{{setting}}", s)]["AUC"] == pytest.approx(by[("knowing", s)]["AUC"], abs=1e-9)


# --- keywords: NAME[key=value,...] ----------------------------------------------------------------------------------
def test_keywords_are_parsed_as_json_scalars_and_shown_in_the_label():
    spec = ModelSpec.parse('tests.test_eval_settings:checkpointed[a=false,b=3,c=0.5,d=text,e="7",f=null]=w/best.pt')
    assert spec.name == "tests.test_eval_settings:checkpointed" and spec.checkpoint == Path("w/best.pt")
    assert spec.kwargs == {"a": False, "b": 3, "c": 0.5, "d": "text", "e": "7", "f": None}
    assert [type(v) for v in spec.kwargs.values()] == [bool, int, float, str, str, type(None)]
    assert spec.label == 'tests.test_eval_settings:checkpointed[a=false,b=3,c=0.5,d=text,e="7",f=null][best]'
    assert ModelSpec.parse("queryme[use_hoi=false]").label == "queryme[use_hoi=false]"
    assert ModelSpec.parse("queryme[ use_hoi = false ]").kwargs == {"use_hoi": False}
    # '=' inside the brackets is no checkpoint separator; '[' in a checkpoint path is no keyword.
    assert ModelSpec.split("queryme[use_hoi=false]") == ("queryme[use_hoi=false]", None)
    assert ModelSpec.split("queryme[use_hoi=false]=c.pt") == ("queryme[use_hoi=false]", "c.pt")
    assert ModelSpec.parse("pointrefer=runs/[exp]/b.pt") == ModelSpec("pointrefer", checkpoint=Path("runs/[exp]/b.pt"))
    assert ModelSpec.parse("pointrefer=runs/b.pt").label == "pointrefer[b]"    # unchanged without keywords


@pytest.mark.parametrize("bad, says", [
    ("queryme[best]", "not key=value"),           # the label form NAME[stem] is not a spec
    ("queryme[use_hoi=false", "one pair of brackets"),
    ("queryme[a=1]x", "one pair of brackets"),
    ("queryme[a=1][b=2]", "one pair of brackets"),
    ("[a=1]", "names no model"),
    ("queryme[]", "names no keyword"),
    ("queryme[a=1,]", "not key=value"),
    ("queryme[a=1,a=2]", "twice"),
    ("queryme[1a=2]", "not a keyword name"),
    ("queryme[a=]", "has no value"),
    ("queryme[checkpoint=x.pt]", "not a keyword"),
    ("queryme[a=1]=", "names no checkpoint"),
])
def test_bad_keyword_syntax_is_a_model_error_with_a_fix(bad, says):
    with pytest.raises(ModelError, match=says) as err:
        ModelSpec.parse(bad)
    assert err.value.fix and bad in str(err.value)


def test_keywords_reach_the_factory_and_unknown_ones_are_named(tmp_path, monkeypatch):
    from affviz.models import registry

    [ckpt] = write_checkpoints(tmp_path, ["Seen"]).values()
    CALLS.clear()
    m = open_model(f"tests.test_eval_settings:checkpointed[power=3,flip=true]={ckpt}")
    assert isinstance(m, RampModel) and m.power == 3 and m.flip is True
    assert CALLS == [(ckpt, {"power": 3, "flip": True})]
    assert m.name == "tests.test_eval_settings:checkpointed[power=3,flip=true][best_seen]"
    pts = np.random.default_rng(0).normal(size=(50, 3))
    assert np.allclose(m.predict(pts, image=np.zeros((2, 2, 3))), _ramp(pts, 0, True, 3))
    # A module:factory learns of a stray keyword when it is called ...
    with pytest.raises(ModelError, match="does not take the keyword 'depth'"):
        open_model(f"tests.test_eval_settings:checkpointed[depth=2]={ckpt}")
    # ... a registered factory before it is called, with what it takes.
    monkeypatch.setitem(registry._FACTORIES, "settings-test", checkpointed)
    CALLS.clear()
    with pytest.raises(ModelError, match="does not take the keyword 'depth'") as err:
        open_model(f"settings-test[depth=2]={ckpt}")
    assert CALLS == [] and "power, flip" in str(err.value.fix)
    assert open_model(f"settings-test[power=2]={ckpt}").name == "settings-test[power=2][best_seen]"


@pytest.mark.parametrize("name", ["default-text", "default-image", "default-2d", "pointrefer", "iagnet", "great",
                                  "iagnet-2d"])
def test_each_built_in_refuses_an_unknown_keyword_by_name(name):
    with pytest.raises(ModelError, match="foo"):
        open_model(f"{name}[foo=1]")


# --- the command line -----------------------------------------------------------------------------------------------
def test_cli_json_and_csv_hold_the_table(v2, tmp_path, capsys):
    import csv

    from affviz.cli import main

    ckpts = write_checkpoints(tmp_path / "ckpts", V2_SETTINGS)
    spec = f"tests.test_eval_settings:checkpointed={tmp_path}/ckpts/best_{{setting}}.json"
    args = ["eval", str(v2), "--settings", "Seen,unseen_aff", "--model", spec,
            "--model", "tests.test_eval_settings:knowing"]
    assert main([*args, "--json", "--csv", str(tmp_path / "t.csv")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["settings"] == ["Seen", "Unseen_aff"] and out["format"] == "piadv2" and out["split"] == "test"
    label = "tests.test_eval_settings:checkpointed[best_{setting}]"
    by = {(r["model"], r["setting"]): r for r in out["records"]}
    assert set(by) == {(m, s) for m in (label, "knowing") for s in ("Seen", "Unseen_aff")}
    want = direct(v2, "Unseen_aff", checkpointed(ckpts["Unseen_aff"]))
    assert by[(label, "Unseen_aff")]["AUC"] == pytest.approx(want["auc"] * 100, abs=1e-9)
    assert by[(label, "Unseen_aff")]["MAE"] == pytest.approx(want["mae"], abs=1e-12)
    assert len(out["evaluations"]["Seen"]["knowing"]["rows"]) == 3      # the per-task rows too, as plain --json
    assert out["evaluations"]["Seen"][label]["model"] == "tests.test_eval_settings:checkpointed[best_seen]"
    with open(tmp_path / "t.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["model"], r["setting"]) for r in rows] == [(r["model"], r["setting"]) for r in out["records"]]
    assert float(rows[0]["AUC"]) == pytest.approx(out["records"][0]["AUC"], abs=1e-9)
    assert main([*args, "--markdown"]) == 0
    printed = capsys.readouterr().out
    assert "| model | Seen AUC ↑ |" in printed and "Unseen Object" not in printed and "**" in printed


def test_datasets_without_settings_and_wrong_settings_are_clear_errors(v2, tmp_path, capsys):
    from affviz.cli import main
    from tests.fixtures import laso as fx_laso

    model = ["--model", "tests.test_eval_settings:knowing"]
    assert main(["eval", str(REPO / "static" / "demo"), "--settings", *model]) == 2
    err = capsys.readouterr().err
    assert "static/demo" in err and "affviz dataset" in err and "drop --settings" in err
    fx_laso.make_laso(tmp_path / "laso")
    assert main(["eval", str(tmp_path / "laso"), "--settings", *model]) == 2
    assert "laso dataset" in capsys.readouterr().err
    assert main(["eval", str(v2 / "Data" / "Seen"), "--settings", *model]) == 2   # one setting's own folder
    assert "folder holding Data/" in capsys.readouterr().err
    assert main(["eval", str(v2), "--settings", "Seen,Unseen", *model]) == 2
    assert "Seen, Unseen_obj, Unseen_aff" in capsys.readouterr().err
    assert main(["eval", str(v2), "--settings", "--split", "val", *model]) == 2    # Unseen_* have train + test only
    assert "no 'val' split" in capsys.readouterr().err
    assert main(["eval", str(v2), "--settings", "--noise-sweep", *model]) == 2
    assert "--noise-sweep" in capsys.readouterr().err
    with pytest.raises(AffvizError, match="affviz dataset"):
        evaluate_settings(REPO / "static" / "demo", {"Seen": {}})


# --- the noise sweep with image + knowledge models ------------------------------------------------------------------
def test_noise_sweep_runs_several_models_with_image_and_knowledge(v2, tmp_path, capsys):
    from affviz.cli import main

    [ckpt] = write_checkpoints(tmp_path, ["Seen"]).values()
    rc = main(["eval", str(v2), "--split", "test", "--noise-sweep", "0,0.5", "--plot", str(tmp_path / "s.png"),
               "--json", "--model", "tests.test_eval_settings:knowing",
               "--model", f"tests.test_eval_settings:checkpointed[power=2]={ckpt}"])
    assert rc == 0, capsys.readouterr().err
    recs = {(r["model"], r["rho"]): r for r in json.loads(capsys.readouterr().out)["records"]}
    label = "tests.test_eval_settings:checkpointed[power=2][best_seen]"
    assert set(recs) == {(m, rho) for m in ("knowing", label) for rho in (0.0, 0.5)}
    assert all(r["n"] == 3 for r in recs.values())
    assert recs[("knowing", 0.0)]["AUC"] == pytest.approx(direct(v2, "Seen", knowing())["auc"] * 100, abs=1e-9)
    assert recs[("knowing", 0.5)]["AUC"] != recs[("knowing", 0.0)]["AUC"]
    assert (tmp_path / "s.png").stat().st_size > 0
