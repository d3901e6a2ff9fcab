"""Each rule written once (issue 12, item 4): the one function behind every former copy, tested here.

Imports are inside the tests so that each rule's test stands (or fails) on its own.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

N = 6


# --- label channels: core.arrays.label_problem ------------------------------------------------------------------
@pytest.mark.parametrize("values", [np.linspace(0, 1, N), np.linspace(0, 1, N).astype(np.float16),
                                    np.array([0, 1, 1, 0, 0, 1]), np.array([True, False] * 3),
                                    np.full((N, 1), 0.5), np.full((1, N), 0.5), [0.0, 0.5, 1, 1, 0, 0],
                                    np.array([-0.0, 0, 0, 0, 0, 0])])
def test_a_label_channel_is_n_numbers_in_unit_range(values):
    from affviz.core.arrays import label_problem

    assert label_problem(values, N) is None


@pytest.mark.parametrize("values, words", [
    ("abcdef", "is not numbers"), (np.full(N, 0.5 + 0j), "is not numbers"), ([[0.1], [0.2, 0.3]], "is not numbers"),
    (np.full((N, 2), 0.5), "has shape (6, 2)"), (np.full((2, 3), 0.5), "has shape (2, 3)"),
    (np.full(N - 1, 0.5), "has 5 values, expected 6"), (np.full(N, np.nan), "NaN or infinite"),
    (np.array([0, 0, 2.0, 0, 0, 0]), "outside [0, 1]"), (np.array([0, 0, 0, -1, 0, 0]), "first at point 3"),
])
def test_what_is_not_a_label_channel_says_why(values, words):
    from affviz.core.arrays import label_problem

    why = label_problem(values, N)
    assert why is not None and words in why


def test_save_labels_and_the_editing_core_apply_the_readers_rule(tmp_path):
    """Dataset.save_labels refuses exactly what label_problem refuses; UndoStack names the point."""
    import affviz
    from affviz.core.arrays import label_problem
    from affviz.core.editing import UndoStack
    from affviz.core.errors import LabelError
    from tests.fixtures.native import build_native

    root = tmp_path / "native"
    build_native(root)
    ds = affviz.open_dataset(root)
    sid = ds.ids[0]
    s = ds.sample(sid)
    aff, n = next(iter(s.labels)), s.num_points
    for bad in (np.full(n, 1.5), np.full(n - 1, 0.5), np.full((n, 2), 0.5), "abc"):
        why = label_problem(bad, n)
        with pytest.raises(LabelError) as err:
            ds.save_labels(sid, aff, bad, write=False)
        assert why in str(err.value)
    stack = UndoStack(np.zeros(N, np.float32))
    bad = np.zeros(N, np.float32)
    bad[4] = 3.0
    with pytest.raises(LabelError, match="first at point 4"):
        stack.apply(bad, tool="import")


# --- a model's scores: models.base.check_scores ------------------------------------------------------------------
def test_scores_of_a_model_and_of_a_saved_prediction_follow_one_rule(tmp_path):
    from affviz.core.errors import AffvizError
    from affviz.evaluation import checked_scores
    from affviz.models.base import check_scores
    from affviz.models.predictions import PredictionFolder, write_prediction

    np.testing.assert_array_equal(check_scores(np.full((N, 1), 0.25), N, who="m returned"), np.full(N, 0.25))
    for bad, words in ((np.full(N, 2.0), "not in [0, 1]"), (np.full(N, 0.5j), "not real numbers"),
                       (np.zeros(N - 2), "wrong length"), (np.full(N, np.nan), "NaN")):
        for check in (lambda out: check_scores(out, N, who="m returned"), lambda out: checked_scores("m", out, N)):
            with pytest.raises(AffvizError) as err:
                check(bad)
            assert words in str(err.value)
    write_prediction(tmp_path, "test/0", np.full(N, 0.5))
    np.save(tmp_path / "test" / "1.npy", np.full(N, 1.5, np.float32))
    folder = PredictionFolder(tmp_path)
    assert folder.load("test/0").dtype == np.float32
    with pytest.raises(AffvizError, match=r"holds scores that are not in \[0, 1\]"):
        folder.load("test/1")


# --- a model's query: models.base.build_query ---------------------------------------------------------------------
def test_a_query_holds_what_the_model_reads_and_a_missing_input_is_one_error(tmp_path):
    from affviz.core.sample import InteractionImage, Task
    from affviz.evaluation import query_of
    from affviz.models.base import MissingInput, build_query

    image = np.zeros((4, 5, 3), np.uint8)
    assert build_query(frozenset({"text"}), text="where?", image=image) == {"text": "where?"}
    q = build_query(frozenset({"image", "boxes"}), image=image, boxes={"subject": (0, 0, 1, 1), "object": None})
    assert q["image"] is image and q["boxes"] == {"subject": (0, 0, 1, 1)}
    assert build_query(frozenset({"task", "knowledge"}), task="test/0", knowledge={"k": 1}) == {
        "task": "test/0", "knowledge": {"k": 1}}
    for inputs, missing in ((frozenset({"text"}), "text"), (frozenset({"image"}), "image"),
                            (frozenset({"task"}), "task")):
        with pytest.raises(MissingInput) as err:
            build_query(inputs, text="  ")
        assert err.value.input == missing
    # eval's query_of is the same function: a task without a question is the same error
    task = Task(id="test/0", sample_id="s", affordance="grasp", split="test", question=None)
    with pytest.raises(MissingInput, match="needs a question"):
        query_of(task, frozenset({"text"}))
    # a dataset image is read only when the model reads images, its boxes the default
    from PIL import Image

    Image.fromarray(np.full((8, 9, 3), 7, np.uint8)).save(tmp_path / "i.png")
    info = InteractionImage(path=tmp_path / "i.png", affordance="grasp", subject_box=(1, 1, 2, 2))
    q = build_query(frozenset({"image", "boxes"}), image=info)
    assert q["image"].shape == (8, 9, 3) and q["boxes"] == {"subject": (1, 1, 2, 2)}
    assert build_query(frozenset({"text"}), text="q", image=InteractionImage(tmp_path / "none.png", "grasp")) == {
        "text": "q"}


# --- metrics as printed: core.metrics.format_metric ---------------------------------------------------------------
def test_metrics_print_as_the_papers():
    from affviz.core.metrics import format_metric

    assert [format_metric(k, 0.59312) for k in ("auc", "aiou", "sim", "mae")] == ["59.31", "59.31", "0.593", "0.593"]
    assert format_metric("auc", 0.59312, short=True) == "59.3" and format_metric("sim", 0.59312, short=True) == "0.593"
    assert format_metric("auc", float("nan")) == "–" and format_metric("mae", None, missing="nan") == "nan"


# --- unique model labels: models.registry.unique_label ------------------------------------------------------------
def test_a_second_model_of_a_name_gets_the_next_free_number():
    from affviz.models.registry import unique_label

    assert unique_label("pointrefer", {}) == "pointrefer"
    assert unique_label("pointrefer", {"pointrefer"}) == "pointrefer#2"
    assert unique_label("pointrefer", {"pointrefer", "pointrefer#2"}) == "pointrefer#3"
    assert unique_label("a", ["a", "a#3"]) == "a#2"


# --- images: core.images (read_image, check_image, image_size) ----------------------------------------------------
def test_every_image_check_refuses_a_bomb_before_decoding_and_names_the_file(tmp_path):
    from PIL import Image

    from affviz.core.errors import FormatError
    from affviz.core.images import check_image, image_size, read_image

    path = tmp_path / "big.png"
    Image.new("RGB", (300, 200)).save(path)
    assert image_size(path) == (300, 200) and check_image(path) == (300, 200)
    for read in (lambda: check_image(path, max_pixels=1000), lambda: read_image(path, max_pixels=1000)):
        with pytest.raises(FormatError, match="so it was not decoded") as err:
            read()
        assert "big.png" in str(err.value)
    torn = tmp_path / "torn.png"
    torn.write_bytes(path.read_bytes()[:80])
    assert image_size(torn) == (300, 200)   # the header is there
    for read in (check_image, read_image):
        with pytest.raises(FormatError, match="cannot be decoded"):
            read(torn)
    (tmp_path / "text.png").write_text("not an image")
    assert image_size(tmp_path / "text.png") is None
    with pytest.raises(FormatError, match="not an image affviz can read"):
        check_image(tmp_path / "text.png")


# --- PLY: formats.ply.ply_bytes -----------------------------------------------------------------------------------
def test_one_ply_writer_for_coloured_points_and_meshes():
    import io

    import trimesh

    from affviz.formats.ply import ply_bytes

    pts = np.random.default_rng(0).random((5, 3))
    colours = np.arange(15, dtype=np.uint8).reshape(5, 3)
    data = ply_bytes(pts, colors=colours, quality=np.linspace(0, 1, 5))
    assert data.startswith(b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\n")
    assert b"property uchar red\nproperty uchar green\nproperty uchar blue\nproperty float quality\nend_header\n" \
        in data
    cloud = trimesh.load(io.BytesIO(data), file_type="ply")
    np.testing.assert_allclose(cloud.vertices, pts.astype(np.float32))
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    mesh = trimesh.load(io.BytesIO(ply_bytes(pts, faces=faces, comment="a mesh")), file_type="ply", process=False)
    np.testing.assert_array_equal(mesh.faces, faces)


# --- resampling: models.grounding.resample_index ------------------------------------------------------------------
def test_one_resampling_rule_for_the_default_models_and_the_reference_ports():
    from affviz.models.grounding import SUBSET, prepare_points, resample_index
    from affviz.models.reference import N_POINTS, reference_points

    assert resample_index(1000, minimum=512, maximum=4096) is None
    np.testing.assert_array_equal(resample_index(3, minimum=8, maximum=10), [0, 1, 2, 0, 1, 2, 0, 1])
    sub = resample_index(5000, minimum=512, maximum=4096, seed=3)
    assert len(sub) == SUBSET == N_POINTS and np.all(np.diff(sub) > 0)
    np.testing.assert_array_equal(sub, resample_index(5000, minimum=2048, maximum=2048, seed=3))
    pts = np.random.default_rng(1).random((5000, 3)).astype(np.float32)
    _, idx_default, _ = prepare_points(pts, seed=3)
    _, idx_reference, _ = reference_points(pts, seed=3)
    np.testing.assert_array_equal(idx_default, sub)
    np.testing.assert_array_equal(idx_reference, sub)


# --- feature propagation: one layer, T queries on B objects -------------------------------------------------------
@pytest.mark.parametrize("train", [False, True])
@pytest.mark.parametrize("S, with_points1", [(7, True), (1, True), (7, False)])
def test_propagation_of_queries_on_shared_objects_equals_the_replicated_call(train, S, with_points1):
    """The claim grounding's fusion relies on: ``fp(..., owner)`` equals ``fp`` on the inputs replicated per query."""
    from affviz.models.pointnet2 import FeaturePropagation
    from affviz.models.reference import randomise_batchnorm

    g = torch.Generator().manual_seed(0)
    d1 = 5 if with_points1 else 0
    torch.manual_seed(0)
    fp = FeaturePropagation(d1 + 4, [8, 6])
    randomise_batchnorm(fp, torch.Generator().manual_seed(1))
    fp.train(train)
    xyz1, xyz2 = torch.rand(2, 3, 30, generator=g), torch.rand(2, 3, S, generator=g)
    p1 = torch.rand(2, d1, 30, generator=g) if with_points1 else None
    owner = torch.tensor([0, 0, 1, 0, 1])
    p2 = torch.rand(len(owner), 4, S, generator=g)
    with torch.no_grad():
        shared = fp(xyz1, xyz2, p1, p2, owner)
        replicated = fp(xyz1[owner], xyz2[owner], None if p1 is None else p1[owner], p2)
    assert shared.shape == (5, 6, 30)
    torch.testing.assert_close(shared, replicated, rtol=1e-5, atol=1e-6)


# --- model specs: models.registry.ModelSpec; --text-encoder as an argument ----------------------------------------
def test_a_model_spec_is_parsed_once(tmp_path):
    from pathlib import Path

    from affviz.models.registry import ModelError, ModelSpec

    assert ModelSpec.parse("default-text") == ModelSpec("default-text")
    spec = ModelSpec.parse("pointrefer=runs/best.pt")
    assert spec == ModelSpec("pointrefer", checkpoint=Path("runs/best.pt")) and spec.label == "pointrefer[best]"
    assert ModelSpec.parse("pkg.mod:make=w.pt").name == "pkg.mod:make"
    preds = tmp_path / "preds"
    (preds / "test").mkdir(parents=True)
    np.save(preds / "test" / "0.npy", np.zeros(3, np.float32))
    spec = ModelSpec.parse(str(preds))
    assert spec.predictions == preds and spec.label == "preds"
    for bad in ("", "pointrefer="):
        with pytest.raises(ModelError):
            ModelSpec.parse(bad)


def test_the_text_encoder_reaches_only_the_factories_that_take_one(monkeypatch, tmp_path):
    from affviz.models import registry

    seen = {}

    class Stub:
        name, inputs = "stub", frozenset({"text"})

        def predict(self, points, **_):
            return np.zeros(len(points), np.float32)

    def with_encoder(checkpoint=None, *, text_encoder=None):
        seen["with"] = text_encoder
        return Stub()

    def without(checkpoint=None, **kwargs):
        seen["without"] = kwargs
        return Stub()

    monkeypatch.setitem(registry._FACTORIES, "rules-with-encoder", with_encoder)
    monkeypatch.setitem(registry._FACTORIES, "rules-without", without)
    monkeypatch.delenv("AFFVIZ_ROBERTA", raising=False)
    registry.open_model("rules-with-encoder", options={"text_encoder": tmp_path})
    registry.open_model("rules-without", options={"text_encoder": tmp_path})
    assert seen == {"with": tmp_path, "without": {}}
    from affviz.cli import build_parser

    args = build_parser().parse_args(["eval", str(tmp_path), "--model", "x", "--text-encoder", str(tmp_path)])
    assert args.text_encoder == tmp_path


def test_the_cli_does_not_pass_the_text_encoder_through_the_environment(monkeypatch, tmp_path):
    import os

    from affviz.cli import main

    monkeypatch.delenv("AFFVIZ_ROBERTA", raising=False)
    assert main(["eval", str(tmp_path / "missing"), "--model", "x", "--text-encoder", str(tmp_path)]) == 2
    assert "AFFVIZ_ROBERTA" not in os.environ


# --- checkpoints: one reader; atomic saves --------------------------------------------------------------------------
class Planted:
    """Something ``weights_only`` refuses to unpickle."""


def test_every_checkpoint_file_is_read_by_one_function(tmp_path, monkeypatch):
    from affviz.core.errors import AffvizError, FormatError
    from affviz.models.checkpoints import load_torch_file
    from affviz.models.training import load_checkpoint, load_resume_snapshot

    path = tmp_path / "planted.pt"
    torch.save({"model": {}, "config": {}, "x": Planted()}, path)
    monkeypatch.setenv("AFFVIZ_TRUST_CHECKPOINTS", "1")   # trusted for reference ports, never for these
    with pytest.raises(FormatError, match="never unpickles"):
        load_torch_file(path, allow_pickles=False)
    assert isinstance(load_torch_file(path)["x"], Planted)
    with pytest.raises(AffvizError, match="never unpickles"):
        load_checkpoint(path)
    with pytest.raises(AffvizError, match="refusing the resume snapshot"):
        load_resume_snapshot(path)


def test_a_trained_checkpoint_is_replaced_atomically(tmp_path, monkeypatch):
    import affviz.store.atomic as atomic
    from affviz.models.training import load_checkpoint, save_checkpoint

    synced = []
    real = atomic.fsync_dir
    monkeypatch.setattr(atomic, "fsync_dir", lambda p: (synced.append(p), real(p)))
    net = torch.nn.Linear(2, 1)
    path = tmp_path / "out" / "m.pt"
    save_checkpoint(path, net, {"d": 1}, 3, {"who": "test"})
    save_checkpoint(path, net, {"d": 2}, 4, {"who": "test"})
    assert synced == [path.parent, path.parent]            # the folder is synced after each replace
    assert sorted(p.name for p in path.parent.iterdir()) == ["m.pt"]
    assert load_checkpoint(path)["config"] == {"d": 2}
