"""The viewer's dataset metrics kept on disk (affviz.metrics_cache, used by DatasetTables): rows are reused by a
restarted server, an edit re-scores only its task, another checkpoint or seeds is another key, an interrupted
scoring resumes, and a damaged cache file is set aside with a warning and rebuilt."""
from pathlib import Path

import numpy as np

from affviz.app.server import App
from affviz.app.tables import ALL
from affviz.formats import open_dataset
from affviz.metrics_cache import FILE, MetricsCache, default_path, path_fingerprint
from tests.fixtures import laso as fx_laso
from tests.hang import HANG_S
from tests.test_nothing_lost import make_read_only  # noqa: F401 — the fixture


class CheckpointRamp:
    """A model whose answer depends on its checkpoint's first byte (a ramp along that axis): real weights read from
    a real file, so another checkpoint is another answer."""

    inputs = frozenset({"text"})

    def __init__(self, checkpoint: Path):
        self.checkpoint = Path(checkpoint)
        self.axis = self.checkpoint.read_bytes()[0] % 3
        self.name = "ckramp"

    def predict(self, points, *, text=None, image=None, boxes=None, knowledge=None, seed=0):
        v = np.asarray(points, dtype=np.float64)[:, self.axis]
        return ((v - v.min()) / (np.ptp(v) + 1e-12)).astype(np.float32)


def ramp(checkpoint=None, **kwargs):
    return CheckpointRamp(checkpoint)


def _app(root: Path, checkpoint: Path) -> tuple[App, str]:
    app = App(open_dataset(root), [f"tests.test_metrics_cache:ramp={checkpoint}"])
    assert app.wait_for_models(HANG_S)
    (name,) = app.models
    return app, name


def _score_all(app: App, name: str):
    work = app.tables.scoring([name], ALL)
    while not work.finished:
        work.step()
    return work


def _folder(tmp_path: Path) -> tuple[Path, Path, int]:
    root = tmp_path / "laso"
    fx_laso.make_laso(root)
    ck = tmp_path / "a.pt"
    ck.write_bytes(b"\x00weights")
    return root, ck, len(open_dataset(root).tasks())


def test_a_restarted_server_reuses_every_row_and_scores_nothing(tmp_path):
    root, ck, n = _folder(tmp_path)
    app, name = _app(root, ck)
    first = _score_all(app, name)
    assert first.total == n and app.tables.scored == n and (root / ".affviz" / FILE).exists()
    rows = {r["task"]: r for r in app.tables.rows(name, ALL)}

    again, name2 = _app(root, ck)   # a second App on the same folder: another server, after a restart
    work = _score_all(again, name2)
    assert work.total == 0 and work.reused == n and again.tables.scored == 0
    assert {r["task"]: r for r in again.tables.rows(name2, ALL)} == rows
    assert again.tables.groups([name2], ALL) == app.tables.groups([name], ALL)


def test_a_label_edit_rescores_exactly_that_task(tmp_path):
    root, ck, n = _folder(tmp_path)
    app, name = _app(root, ck)
    _score_all(app, name)
    task = app.dataset.tasks()[1]
    same = [t.id for t in app.dataset.tasks() if (t.sample_id, t.affordance) == (task.sample_id, task.affordance)]
    values = np.zeros(app.dataset.sample(task.sample_id).num_points, np.float32)
    values[:10] = 1.0
    app.dataset.save_labels(task.sample_id, task.affordance, values)
    app.dataset.flush()

    again, name2 = _app(root, ck)
    work = _score_all(again, name2)
    assert work.total == len(same) and again.tables.scored == len(same)
    assert {t.id for _, t in work._todo} == set(same)
    edited = [r for r in again.tables.rows(name2, ALL) if r["task"] == task.id]
    old = [r for r in app.tables.rows(name, ALL) if r["task"] == task.id]
    assert edited and old and edited[0]["auc"] != old[0]["auc"]   # scored against the new labels
    # and the server that made the edit scores it again too (its in-memory row was dropped or is stale)
    app.broadcast_saved(task.sample_id, task.affordance, "test")
    assert _score_all(app, name).total == len(same)


def test_another_checkpoint_or_seeds_is_another_key(tmp_path):
    root, ck, n = _folder(tmp_path)
    app, name = _app(root, ck)
    _score_all(app, name)
    (tmp_path / "retrained").mkdir()
    other = tmp_path / "retrained" / "a.pt"   # the same label (the checkpoint's stem), other weights
    other.write_bytes(b"\x01weights")
    assert path_fingerprint(other) != path_fingerprint(ck)
    again, name2 = _app(root, other)
    assert name2 == name and _score_all(again, name2).total == n
    cache = MetricsCache(default_path(root))
    fp = path_fingerprint(ck)
    assert len(cache.load(name, fp, (0,))) == n and cache.load(name, fp, (0, 1)) == {} and \
        cache.load(name, fp, (1,)) == {}


def test_an_interrupted_scoring_resumes_from_what_was_stored(tmp_path):
    root, ck, n = _folder(tmp_path)
    app, name = _app(root, ck)
    work = app.tables.scoring([name], ALL)
    work.step(budget_s=0.0)   # one task, then the server stops
    work.step(budget_s=0.0)
    assert work.done == 2 < n
    again, name2 = _app(root, ck)
    assert _score_all(again, name2).total == n - 2


def test_a_damaged_cache_is_set_aside_with_a_warning_and_rebuilt(tmp_path, capsys):
    root, ck, n = _folder(tmp_path)
    (root / ".affviz").mkdir()
    (root / ".affviz" / FILE).write_bytes(b"this is not a database" * 100)
    app, name = _app(root, ck)
    assert _score_all(app, name).total == n
    err = capsys.readouterr().err
    assert "metrics cache" in err and "cannot be read" in err
    assert list((root / ".affviz").glob("metrics.damaged-*.sqlite"))
    again, name2 = _app(root, ck)
    assert _score_all(again, name2).total == 0


def test_a_read_only_dataset_keeps_its_metrics_in_the_user_cache(tmp_path, monkeypatch, make_read_only):
    root, ck, n = _folder(tmp_path)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    make_read_only(root)
    assert default_path(root).is_relative_to(tmp_path / "cache")
    app, name = _app(root, ck)
    assert _score_all(app, name).total == n and not (root / ".affviz").exists()
    again, name2 = _app(root, ck)
    assert _score_all(again, name2).total == 0


def test_a_read_only_server_writes_nothing_in_the_dataset(tmp_path, monkeypatch):
    root, ck, n = _folder(tmp_path)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    app = App(open_dataset(root), [f"tests.test_metrics_cache:ramp={ck}"], read_only=True)
    assert app.wait_for_models(HANG_S)
    assert _score_all(app, next(iter(app.models))).total == n
    assert not (root / ".affviz").exists() and list((tmp_path / "cache" / "affviz" / "metrics").glob("*.sqlite"))


def test_the_sort_groups_and_ranges_kept_follow_every_change_of_the_rows(tmp_path):
    """What the lists and tables ask for on every switch is computed once per version of the rows: a new row, or a
    row dropped by an edit, is seen by the next call."""
    root, ck, n = _folder(tmp_path)
    app, name = _app(root, ck)
    _score_all(app, name)
    tables = app.tables
    option = f"{name} · AUC worst first"
    pairs = sorted({(r["sample_id"], r["affordance"]) for r in tables.rows(name, ALL)})
    first = tables.sorted_pairs(pairs, option)
    assert tables.sorted_pairs(pairs, option) == first and tables.groups([name], ALL) is tables.groups([name], ALL)
    worst = first[-1]   # the best-scored pair becomes the worst
    for r in [r for r in tables.rows(name, ALL) if (r["sample_id"], r["affordance"]) == worst]:
        tables.put_rows(name, {r["task"]: {**r, "auc": -1.0}})
    assert tables.sorted_pairs(pairs, option)[0] == worst
    assert tables.score_text(option, worst).startswith(f"{name} AUC -100.0")
    before = sum(len(g.pairs) for g in tables.range_groups(name, ALL))
    tables.labels_changed(*worst)
    assert tables.score_text(option, worst).endswith("not evaluated (compute the metrics on this sample's split)")
    assert sum(len(g.pairs) for g in tables.range_groups(name, ALL)) == before   # (-1 was in no range)
    overall = tables.groups([name], ALL)[0]
    assert overall.label.startswith("overall") and worst not in overall.pairs
