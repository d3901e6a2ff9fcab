"""``queryme`` in the page: a real App and viser server on a subset of the bundled demo, driven by a websocket client.

The model is a checkpoint trained here for one epoch on that subset (``tests.test_queryme_model``'s ``demo_subset``
and ``TINY`` config), served as ``--model queryme=CKPT`` is (``App(dataset, ["queryme=CKPT"])``). The tests check
that its pane answers live with the scores ``predict`` gives run directly on the sample (the same image, its file,
the pair's knowledge text, the page's seed), that "Show the 3D interaction" draws its anchors, that an upload named
like a dataset image (relative to the server's working directory, or absolute) is never lifted with that image's
stored depth, and that a corrupt depth file is said in its pane while the server keeps serving. The page harness
(``Page``, ``until``) is ``tests.test_hoi_view``'s, the upload ``tests.test_security``'s.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import affviz
from affviz.app.hoi_view import HOI_KEY, SEED
from affviz.app.panes import pane_key
from affviz.core.images import read_image
from affviz.models.lifting import depth_path
from affviz.models.registry import open_model
from tests.hang import HANG_S
from tests.test_hoi_view import Page, until
from tests.test_queryme_model import TINY, demo_subset
from tests.test_security import upload

pytestmark = pytest.mark.usefixtures("one_torch_thread")

QM = "queryme[queryme]"          # the model's name for a checkpoint file queryme.pt
OTHER = "default-image"          # a shipped image model: the 3D interaction must skip it (no ``interaction``)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return demo_subset(tmp_path_factory.mktemp("qm-page") / "data")


@pytest.fixture(scope="module")
def ckpt(data, tmp_path_factory) -> Path:
    from affviz.models.queryme_training import train_queryme

    out = tmp_path_factory.mktemp("qm-page-weights")
    train_queryme(dataset=data, out=out, epochs=1, batch=4, lr=1e-3, config=TINY, threads=1, progress=False,
                  evaluate=False)
    return out / "queryme.pt"


@pytest.fixture(scope="module")
def direct(ckpt):
    """The same checkpoint, loaded apart from the page's."""
    return open_model(f"queryme={ckpt}")


def answered(page: Page, name: str, image_name: str):
    """Wait until ``name`` has answered the image called ``image_name``; its Answer."""
    ask = page.tab.ask
    return until(lambda: (a := ask.answers.get(name)) is not None and a.query == image_name and a, page.client,
                 f"{name} answers {image_name}")


def direct_scores(model, data: Path, sample, affordance: str, image_path: Path) -> np.ndarray:
    """``model.predict`` run directly on the sample with the image's pixels and file and the knowledge text the
    dataset gives the (sample, affordance) pair's tasks (the page's seed: 0)."""
    ds = affviz.open_dataset(data)
    tasks = [t for t in ds.tasks() if t.sample_id == sample.id and t.affordance == affordance]
    knowledge = [t.knowledge for t in tasks]
    assert knowledge and knowledge[0] and knowledge[0]["human"] and all(k == knowledge[0] for k in knowledge)
    return model.predict(ds.sample(sample.id).points, image=read_image(image_path), knowledge=knowledge[0],
                         image_path=image_path, seed=0)


def tree(root: Path) -> dict[str, tuple[int, int]]:
    """Every file under ``root``: (size, mtime in ns)."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")
            if p.is_file()}


@pytest.fixture(scope="module")
def page(data, ckpt):
    p = Page(data, [OTHER, f"queryme={ckpt}"])
    yield p
    p.close()


def test_queryme_answers_live_with_the_scores_predict_gives(page, data, direct):
    tab = page.tab
    assert QM in tab.ask.active_models() and OTHER in tab.ask.active_models()
    for index in range(min(2, len(tab.ask._image_list))):   # the first image, then another: the path follows
        if index:
            page.pick_image(index)
        info = tab.ask.image_info
        assert info is not None and tab.ask.image_file == info.path and depth_path(info.path).is_file()
        a = answered(page, QM, info.path.name)
        answered(page, OTHER, info.path.name)   # the other image model answers the same image
        np.testing.assert_array_equal(a.values, direct_scores(direct, data, tab.sample, tab.affordance,
                                                              info.path))
        until(lambda a=a: (v := tab.panes._views.get(pane_key(QM))) is not None and v.values is a.values,
              page.client, "the queryme pane drawn")
        view = tab.panes._views[pane_key(QM)]
        assert not view.caption.startswith("⚠") and view.caption.endswith(" ms") and view.query == info.path.name
        assert view.image is not None   # the picture it answered, in the pane
        # Settled (the page may ask again once it has drawn the sample): the status line says its time, no ⚠.
        until(lambda: not {QM, OTHER} & set(tab.ask.reasons), page.client, "every model answered")
        assert "⚠" not in tab.ask.status.content and "ms" in tab.ask.status.content


def test_the_3d_interaction_shows_querymes_anchors(page, direct):
    tab, hoi = page.tab, page.hoi
    page.toggle(True)
    try:
        nodes = page.drawn()
        got = hoi.cached(hoi._key()[0])
        assert got.model == QM   # the first ticked model is default-image: it offers no interaction
        cloud, anchors = direct.interaction(image=tab.ask.image, image_path=tab.ask.image_file, seed=SEED)
        assert anchors is not None and len(anchors) == TINY["n_hoi"]
        np.testing.assert_array_equal(got.anchors, anchors)
        assert len(got.points) == len(cloud) and len(nodes["anchors"].points) == len(anchors)
        caption = tab.panes._views[HOI_KEY].caption
        assert caption == f"anchors: {QM} · {len(anchors)} of {len(cloud)} points"
        assert QM in hoi.status.content.replace("\\", "")
    finally:
        page.toggle(False)


@pytest.mark.parametrize("absolute", [False, True], ids=["relative-to-cwd", "absolute"])
def test_an_upload_named_like_a_dataset_image_is_never_lifted_with_its_depth(data, ckpt, monkeypatch, absolute):
    monkeypatch.chdir(data)   # the server's working directory: "images/x.jpg" resolves to the dataset's image
    before = tree(data)
    p = Page(data, [f"queryme={ckpt}"])
    try:
        tab, ask, hoi = p.tab, p.tab.ask, p.hoi
        info = ask.image_info
        name = str(info.path) if absolute else str(info.path.relative_to(data))
        # The attack is real: the name finds the image's depth from the server's cwd, and the dataset image (the
        # same pixels) lifts with it.
        assert depth_path(Path(name)).is_file() and Path(name).resolve() == info.path.resolve()
        first = answered(p, QM, info.path.name)
        p.toggle(True)
        p.drawn()
        until(lambda: QM not in ask.reasons, p.client, "queryme settled")
        told = len(p.client.notifications())
        upload(p.client, name, info.path.read_bytes())
        until(lambda: ask.uploaded and ask.image_info.path == Path(name), p.client, "the upload shown")
        assert np.array_equal(ask.image, read_image(info.path))   # the same pixels: only the name differs
        # Either outcome ends the wait (an answer lifted with the depth, or the refusal): a regression fails here.
        until(lambda: ask.answers.get(QM, first) is not first or ask.reasons.get(QM, "").startswith("⚠"), p.client,
              "queryme answers or refuses the upload")
        assert ask.answers.get(QM) is None, "queryme answered an upload: its name reached the disk"
        reason = ask.reasons[QM]
        assert QM not in ask.answers and ask.image_file is None
        assert "cannot lift" in reason and "given without its path" in reason
        assert "none is stored beside it" in reason and "no depth model" in reason   # the ways it could lift
        assert name not in reason and info.path.name not in reason
        until(lambda: tab.panes._views[pane_key(QM)].caption.startswith("⚠ cannot lift"), p.client, "the pane")
        # The 3D interaction says so too, with the choices, and draws no cloud.
        key = hoi._key()[0]
        assert key[1] == ""   # asked without a file
        got = until(lambda: hoi.cached(key), p.client, "the 3D interaction lifts or refuses the upload")
        assert isinstance(got, str), "the upload was lifted: its name reached the disk"
        until(lambda: hoi.status.content.startswith("⚠"), p.client, "the 3D interaction refuses")
        status = hoi.status.content.replace("\\", "")
        assert "cannot lift" in status and "--depth-model" in status and "hoi_source" in status
        assert tab.panes._views[HOI_KEY].caption.startswith("⚠ cannot lift")
        assert not hoi.nodes and not [n for n in p.hoi_nodes() if n.endswith(("/cloud", "/anchors"))]
        until(lambda: any(t == "Cannot show the 3D interaction" for t, _ in p.client.notifications()[told:]),
              p.client, "the message")
    finally:
        p.close()
    assert tree(data) == before, "the upload wrote into the dataset folder"


@pytest.fixture
def corrupt_data(tmp_path) -> Path:
    return demo_subset(tmp_path / "data")


def pick_a_corrupt_image(p: Page) -> tuple[Path, Path, str]:
    """After a first answer: another image of the shown sample gets its depth file cut short (a copy that stopped
    half-way) and is picked. Returns (that image, its depth file, queryme's reason in the page)."""
    ask = p.tab.ask
    answered(p, QM, ask.image_info.path.name)
    index, info = next((i, im) for i, im in enumerate(ask._image_list) if im.path != ask.image_info.path)
    bad = depth_path(info.path)
    bad.write_bytes(bad.read_bytes()[:200])
    p.pick_image(index)
    reason = until(lambda: (r := ask.reasons.get(QM, "")).startswith("⚠") and r, p.client, "queryme says why")
    assert QM not in ask.answers and "not a readable .npz depth file" in reason
    until(lambda: p.tab.panes._views[pane_key(QM)].caption.startswith("⚠"), p.client, "the pane says why")
    return info.path, bad, reason


def test_a_corrupt_depth_file_is_said_and_the_next_sample_answers(corrupt_data, ckpt):
    p = Page(corrupt_data, [f"queryme={ckpt}"])
    try:
        tab, ask, hoi = p.tab, p.tab.ask, p.hoi
        p.toggle(True)
        image, bad, _ = pick_a_corrupt_image(p)
        until(lambda: hoi.status.content.startswith("⚠"), p.client, "the 3D interaction says why")
        status = hoi.status.content.replace("\\", "")
        assert f"{corrupt_data.name}/images/{bad.name}: not a readable .npz depth file" in status
        assert str(corrupt_data.parent) not in status   # the dataset by its name, no other server path
        assert not [n for n in p.hoi_nodes() if n.endswith(("/cloud", "/anchors"))]
        # Still serving: the next sample answers, and its 3D interaction draws.
        before = tab.sample.id
        p.client.click(p.client.widget("GuiButtonMessage", "Next sample"))
        until(lambda: tab.sample.id != before and ask.image_info is not None, p.client, "the next sample")
        if ask.image_info.path == image:   # (its first image is the broken one: another of its images)
            p.pick_image(next(i for i, im in enumerate(ask._image_list) if im.path != image))
        answered(p, QM, ask.image_info.path.name)
        p.drawn()
        until(lambda: QM not in ask.reasons, p.client, "queryme settled")
    finally:
        p.close()


def test_the_queryme_pane_names_the_corrupt_depth_file(corrupt_data, ckpt):
    p = Page(corrupt_data, [f"queryme={ckpt}"])
    try:
        _, bad, reason = pick_a_corrupt_image(p)
        assert bad.name in reason and bad.name in p.tab.ask.status.content.replace("\\", "")
    finally:
        p.close()


def test_affviz_serve_with_queryme_answers_and_lifts_no_upload_by_its_name(data, ckpt):
    """The command line's ``affviz serve DATA --model queryme=CKPT`` in its own process, as a visitor sees it."""
    import re
    import time

    from tests.fixtures.security import ServeProcess
    from tests.test_security import connect, markdown_of, wait_for_tab

    before = tree(data)
    victim = next(p for p in sorted((data / "images").glob("*.jpg")) if depth_path(p).is_file())
    srv = ServeProcess(data, "--model", f"queryme={ckpt}")
    try:
        c = connect(srv)
        wait_for_tab(c)
        line = re.compile(r"queryme\[queryme\]\*\*: (\d+ ms|⚠.*)")   # queryme's line in the Ask status
        c.wait_for(lambda m: (got := line.search(markdown_of(m).replace("\\", ""))) is not None and
                   got.group(1).endswith(" ms"))
        n = len(c.messages)
        upload(c, str(victim), victim.read_bytes())   # the server's own path of a dataset image, as the name
        # Either outcome ends the wait (an answer lifted with the depth, or the refusal): a regression fails here.
        deadline = time.monotonic() + HANG_S
        while not (said := [t for m in c.messages[n:] if line.search(t := markdown_of(m).replace("\\", ""))]):
            assert time.monotonic() < deadline and srv.alive(), "queryme never answered the upload"
            c.pump(0.1)
        said = said[0]
        assert "queryme[queryme]**: ⚠ cannot lift" in said and "given without its path" in said
        assert str(victim) not in said and str(data) not in said
        assert srv.alive(), srv.output[-3000:]
    finally:
        srv.stop()
    assert tree(data) == before, "the upload wrote into the dataset folder"
