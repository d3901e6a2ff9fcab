"""The IAG-Net port (affviz.models.iagnet): reference state-dict names, checkpoint round trip through the public
loader, the reference's preprocessing (boxes, image, points); the contract every model keeps (seeds, untouched
inputs) is tests/test_port_contract.py."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from affviz.core.errors import AffvizError
from affviz.models.iagnet import IAGNetModel, reference_boxes, reference_image
from affviz.models.reference import fps_generator, reference_points
from affviz.models.registry import ModelError, create_model
from affviz.models.roi import roi_align


@pytest.fixture(scope="module")
def model() -> IAGNetModel:
    return IAGNetModel.random(seed=3)


@pytest.fixture(scope="module")
def ckpt(model, tmp_path_factory):
    path = tmp_path_factory.mktemp("iag") / "IAG_Seen.pt"
    # As the reference train.py saves it (IAG-Net's train.py does not wrap the model in DDP).
    torch.save({"model": model.net.state_dict(), "optimizer": {}, "Epoch": 1}, path)
    return path


@pytest.fixture(scope="module")
def query():
    rng = np.random.default_rng(7)
    points = (rng.normal(size=(2048, 3)) * [0.3, 0.2, 0.5] + [1.0, -2.0, 0.5]).astype(np.float32)
    image = rng.integers(0, 256, (300, 400, 3), dtype=np.uint8)
    boxes = {"subject": (12.6, 30.2, 210.9, 290.5), "object": (150.0, 80.4, 395.7, 299.0)}
    return points, image, boxes


def test_reference_state_dict_names_and_shapes(model):
    sd = model.net.state_dict()
    assert {k.split(".")[0] for k in sd} == {"img_encoder", "point_encoder", "JRA", "ARM", "decoder"}
    assert not any(k.startswith("module.") for k in sd)
    want = {
        "img_encoder.model.conv1.weight": (64, 3, 7, 7),
        "img_encoder.model.bn1.running_var": (64,),
        "img_encoder.model.layer1.0.conv1.weight": (64, 64, 3, 3),
        "img_encoder.model.layer2.0.downsample.0.weight": (128, 64, 1, 1),
        "img_encoder.model.layer2.0.downsample.1.running_mean": (128,),
        "img_encoder.model.layer4.1.bn2.weight": (512,),
        "img_encoder.model.fc.weight": (1000, 512),  # unused by the reference, but in its checkpoints
        "img_encoder.model.fc.bias": (1000,),
        "point_encoder.sa1.conv_blocks.0.0.weight": (32, 6, 1, 1),
        "point_encoder.sa1.bn_blocks.2.2.running_var": (128,),
        "point_encoder.sa2.conv_blocks.1.1.weight": (196, 128, 1, 1),
        "point_encoder.sa3.conv_blocks.0.0.weight": (128, 515, 1, 1),
        "JRA.to_common.0.weight": (1024, 512, 1),
        "JRA.to_common.1.running_mean": (1024,),
        "JRA.to_common.3.weight": (512, 1024, 1),
        "JRA.to_common.4.weight": (512,),
        "JRA.i_atten.query.weight": (512, 512),
        "JRA.p_atten.key.bias": (512,),
        "JRA.joint_atten.value.weight": (512, 512),
        "JRA.joint_atten.ln.weight": (512,),
        "ARM.cross_atten.proj_q.weight": (512, 512),
        "ARM.cross_atten.proj_sk.weight": (512, 512),
        "ARM.cross_atten.proj_sv.bias": (512,),
        "ARM.cross_atten.proj_ek.weight": (512, 512),
        "ARM.cross_atten.proj_ev.weight": (512, 512),
        "ARM.cross_atten.layernorm.weight": (512,),
        "ARM.fusion.0.weight": (512, 1024, 1),
        "ARM.fusion.1.running_var": (512,),
        "decoder.fp3.mlp_convs.0.weight": (768, 1024, 1),
        "decoder.fp3.mlp_bns.1.weight": (512,),
        "decoder.fp2.mlp_convs.0.weight": (768, 832, 1),
        "decoder.fp1.mlp_convs.0.weight": (512, 518, 1),
        "decoder.fp1.mlp_bns.1.running_mean": (512,),
        "decoder.out_head.0.weight": (64, 512),
        "decoder.out_head.2.running_mean": (64,),
        "decoder.out_head.5.weight": (1, 64),
        "decoder.cls_head.0.weight": (256, 1024),
        "decoder.cls_head.1.running_var": (256,),
        "decoder.cls_head.3.weight": (17, 256),
        "decoder.cls_head.4.weight": (17,),
    }
    for key, shape in want.items():
        assert key in sd, key
        assert tuple(sd[key].shape) == shape, (key, tuple(sd[key].shape))
    modules = {k.rsplit(".", 1)[0] for k in sd if k.startswith(("JRA.", "ARM.", "decoder.o", "decoder.c"))}
    assert modules == {
        "JRA.to_common.0", "JRA.to_common.1", "JRA.to_common.3", "JRA.to_common.4",
        *(f"JRA.{a}.{p}" for a in ("i_atten", "p_atten", "joint_atten") for p in ("query", "key", "value", "ln")),
        *(f"ARM.cross_atten.{p}" for p in ("proj_q", "proj_sk", "proj_sv", "proj_ek", "proj_ev", "layernorm")),
        "ARM.fusion.0", "ARM.fusion.1", "decoder.out_head.0", "decoder.out_head.2", "decoder.out_head.5",
        "decoder.cls_head.0", "decoder.cls_head.1", "decoder.cls_head.3", "decoder.cls_head.4"}
    assert {k.split(".")[1] for k in sd if k.startswith("decoder.")} == {"fp3", "fp2", "fp1", "out_head", "cls_head"}


def test_checkpoint_round_trip_through_the_public_loader(model, ckpt, query):
    points, image, boxes = query
    loaded = create_model("iagnet", checkpoint=ckpt)
    assert loaded.name == "iagnet" and loaded.inputs == frozenset({"image", "boxes"})
    a = model.predict(points, image=image, boxes=boxes, seed=42)
    b = loaded.predict(points, image=image, boxes=boxes, seed=42)
    assert np.array_equal(a, b)


def test_checkpoint_is_required_and_options_are_checked(ckpt):
    with pytest.raises(ModelError, match=r"iagnet=PATH/TO/IAG_Seen\.pt"):
        create_model("iagnet")
    with pytest.raises(ModelError, match="does not take text_encoder"):
        create_model("iagnet", checkpoint=ckpt, text_encoder="x")


def test_command_line_spec(ckpt):
    from affviz.models.registry import open_model

    m = open_model(f"iagnet={ckpt}")
    assert m.name == "iagnet[IAG_Seen]" and m.checkpoint == ckpt


def test_wrong_checkpoint_names_the_keys(model, tmp_path):
    sd = dict(model.net.state_dict())
    del sd["decoder.cls_head.3.bias"], sd["JRA.i_atten.ln.weight"]
    sd["decoder.extra.weight"] = torch.zeros(3)
    path = tmp_path / "bad.pt"
    torch.save({"model": sd, "optimizer": {}, "Epoch": 0}, path)
    with pytest.raises(ModelError) as info:
        create_model("iagnet", checkpoint=path)
    msg = str(info.value)
    assert "decoder.cls_head.3.bias" in msg and "JRA.i_atten.ln.weight" in msg and "decoder.extra.weight" in msg
    assert "bad.pt" in msg


# Output shape, range, seeds, other point counts, untouched inputs and global generators:
# tests/test_port_contract.py (every registered model).


def test_forward_does_not_scale_the_callers_boxes(model, query):
    points, image, boxes = query
    sub, obj = reference_boxes(boxes, image.shape[1], image.shape[0])
    sub, obj = sub[None], obj[None]
    before = (sub.clone(), obj.clone())
    xyz, _, _ = reference_points(points)
    with torch.no_grad():
        probs, logits = model.net(reference_image(image)[None], xyz, sub, obj, start_index=0)
    assert torch.equal(sub, before[0]) and torch.equal(obj, before[1])  # the reference scales them in place
    assert probs.shape == (1, 2048) and logits.shape == (1, 17)


def test_fps_starts_are_the_reference_draws_after_manual_seed(model, query):
    from affviz.models._reference_pointnet2 import RefPointNet2Encoder

    points = query[0]
    xyz, _, _ = reference_points(points)
    ref = RefPointNet2Encoder().eval()
    ref.load_state_dict(model.net.point_encoder.state_dict())
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(5)  # the reference: seed_torch(s), then torch.randint per SA layer (sa1, sa2, sa3)
        want = ref(xyz)
        got = model.net.point_encoder(xyz, generator=fps_generator(5))
    for (wx, wp), g in zip(want[1:], got[1:]):
        assert torch.equal(wx, g.xyz)
        torch.testing.assert_close(g.points, wp, rtol=1e-4, atol=1e-4)


def test_boxes_as_the_piad_loader():
    # 640 x 480 image: corners truncated to int32, scaled by 224/640 and 224/480 inside the int32 array.
    sub, obj = reference_boxes({"subject": (100.9, 50.7, 300.2, 400.9), "object": [10.2, 20.9, 630.5, 470.1]},
                               640, 480)
    assert sub.tolist() == [35.0, 23.0, 105.0, 186.0]
    assert obj.tolist() == [3.0, 9.0, 220.0, 219.0]
    assert sub.dtype == torch.float32
    sub, _ = reference_boxes({"object": (1, 2, 3, 4)}, 224, 224)
    assert sub.tolist() == [0.0, 0.0, 0.0, 0.0]  # a missing subject box: the reference's zeros
    with pytest.raises(AffvizError, match="object box"):
        reference_boxes({"subject": (1, 2, 3, 4)}, 224, 224)
    with pytest.raises(AffvizError, match="unknown box names"):
        reference_boxes({"object": (1, 2, 3, 4), "hand": (1, 2, 3, 4)}, 224, 224)
    with pytest.raises(AffvizError, match="finite"):
        reference_boxes({"object": (1, 2, float("nan"), 4)}, 224, 224)


def test_region_features_follow_the_reference(model):
    # 224-pixel boxes -> x 7/224: object [1, 2, 5, 6] (ROI x2 + 0.5), subject [0.5, 0.25, 2.0, 3.0].
    f = torch.randn(1, 512, 7, 7)
    img = torch.zeros(1, 3, 224, 224)
    obj = torch.tensor([[32.0, 64.0, 160.0, 192.0]])
    sub = torch.tensor([[16.0, 8.0, 64.0, 96.0]])
    f_obj, f_sub, f_scene = model.net.region_features(img, f, sub, obj)
    torch.testing.assert_close(f_obj, roi_align(f, torch.tensor([[0, 1.0, 2.0, 5.5, 6.0]]), 4, sampling_ratio=4))
    torch.testing.assert_close(f_sub, roi_align(f, torch.tensor([[0, 0.5, 0.25, 2.0, 3.0]]), 4, sampling_ratio=4))
    keep = torch.ones(1, 1, 7, 7)
    keep[..., 2:6, 1:5] = 0  # object cells: int(v + 0.5) -> rows 2..6, cols 1..5 (ends exclusive)
    keep[..., 0:3, 1:2] = 0  # subject cells: rows int(0.75)..int(3.5), cols int(1.0)..int(2.5)
    torch.testing.assert_close(f_scene, roi_align(f * keep, torch.tensor([[0, 0.0, 0, 6, 6]]), 4, sampling_ratio=2))


def test_image_and_points_preprocessing():
    x = reference_image(np.full((224, 224, 3), 255, np.uint8))
    want = (1.0 - torch.tensor([0.485, 0.456, 0.406])) / torch.tensor([0.229, 0.224, 0.225])
    torch.testing.assert_close(x[:, 5, 7], want)
    assert reference_image(np.zeros((50, 80, 3), np.uint8)).shape == (3, 224, 224)
    pts = np.random.default_rng(0).normal(size=(2048, 3)).astype(np.float32) + 5
    xyz, idx, n = reference_points(pts)
    assert idx is None and n == 2048 and xyz.shape == (1, 3, 2048) and xyz.dtype == torch.float32
    c = pts.astype(np.float64) - pts.astype(np.float64).mean(0)
    np.testing.assert_array_equal(xyz[0].numpy(), (c / np.linalg.norm(c, axis=1).max()).T.astype(np.float32))
    with pytest.raises(AffvizError, match="coincide"):
        reference_points(np.ones((2048, 3), np.float32))


def test_predict_affordance_and_missing_inputs(model, query):
    points, image, boxes = query
    probs = model.predict_affordance(points, image=image, boxes=boxes)
    assert len(probs) == 17 and "wrap_grasp" in probs and abs(sum(probs.values()) - 1) < 1e-5
    with pytest.raises(AffvizError, match="image"):
        model.predict(points, boxes=boxes)
    with pytest.raises(AffvizError, match="object box"):
        model.predict(points, image=image)


def test_a_batch_gives_each_sample_its_own_output(model, query):
    # Masks and ROI boxes are built per sample (batch index in the ROI rows): a batch of 2 equals two runs of 1.
    points, image, boxes = query
    imgs = torch.stack([reference_image(image), reference_image(image[::-1].copy())])
    xyz = torch.cat([reference_points(points)[0], reference_points(points[::-1].copy())[0]])
    sub1, obj1 = reference_boxes(boxes, image.shape[1], image.shape[0])
    sub2, obj2 = reference_boxes({"object": (0, 0, 100, 120)}, image.shape[1], image.shape[0])
    sub, obj = torch.stack([sub1, sub2]), torch.stack([obj1, obj2])
    with torch.no_grad():
        both, logits = model.net(imgs, xyz, sub, obj, start_index=0)
        for i in range(2):
            one, one_logits = model.net(imgs[i:i + 1], xyz[i:i + 1], sub[i:i + 1], obj[i:i + 1], start_index=0)
            torch.testing.assert_close(both[i:i + 1], one, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(logits[i:i + 1], one_logits, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(both[0], both[1])
