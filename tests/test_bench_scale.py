"""``affviz bench scale``'s dataset builders (benchmarks/scale.py) at a tiny size: each writes a folder in its real
layout that ``open_dataset`` opens with the counts asked for and no problem (``affviz info``'s scan included), and a
second build finds it in the cache and writes nothing."""
from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import pytest

from affviz.benchmarks import scale
from affviz.formats import open_dataset
from affviz.formats.summary import describe

TINY = 0.004   # of the published sizes: a few dozen files per layout

FORMATS = {"laso": "laso", "piad": "piad", "piadv2": "piadv2", "native-100k": "affviz", "native-1m": "affviz"}


def tree(root: Path) -> dict[str, int]:
    """Every file under ``root`` with its modification time (ns)."""
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


@pytest.mark.parametrize("layout", scale.LAYOUTS)
def test_a_built_dataset_opens_in_its_real_layout_with_the_asked_counts_and_no_problem(tmp_path, layout):
    built = scale.build(layout, fraction=TINY, cache=tmp_path, progress=False)
    assert built.built
    samples, tasks = scale.expected_counts(layout, TINY)
    assert (built.samples, built.tasks) == (samples, tasks)
    ds = open_dataset(built.path)
    assert ds.format == FORMATS[layout]
    assert (len(ds), len(ds.tasks())) == (samples, tasks)
    info = describe(ds)
    assert ds.problems == [] and info["problems"] == []
    assert sum(info["samples_per_split"].values()) == samples
    s = ds.sample(ds.ids[-1])
    assert s.points.shape == ((100_000 if layout == "native-100k" else 1_000_000 if layout == "native-1m" else 2048), 3)
    assert s.labels and all(0.0 <= v.min() and v.max() <= 1.0 for v in s.labels.values())


def test_the_second_build_is_the_cached_folder_untouched(tmp_path):
    first = scale.build("piad", fraction=TINY, cache=tmp_path, progress=False)
    before = tree(tmp_path)
    again = scale.build("piad", fraction=TINY, cache=tmp_path, progress=False)
    assert not again.built and again.path == first.path
    assert tree(tmp_path) == before                      # nothing written, nothing removed
    assert [p.name for p in tmp_path.iterdir()] == [first.path.name]   # no partial folder left beside it


def test_an_unfinished_build_is_not_reused(tmp_path):
    built = scale.build("laso", fraction=TINY, cache=tmp_path, progress=False)
    (built.path / "COMPLETE").unlink()                   # as if the run was killed before the end
    again = scale.build("laso", fraction=TINY, cache=tmp_path, progress=False)
    assert again.built and (again.path / "COMPLETE").is_file()


def test_the_cache_folder_comes_from_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(scale.CACHE_ENV, str(tmp_path / "elsewhere"))
    built = scale.build("native-100k", fraction=TINY, progress=False)
    assert built.path.parent == tmp_path / "elsewhere" and built.path.name == f"native-100k-f{TINY:g}-v1"


def test_piad_text_has_the_release_layout_and_reads_back_as_written():
    rng = np.random.default_rng(3)
    values = scale.piad_values(rng, 64)
    values[0, 3:] = 0.0
    values[1, :3] = [-0.5, 0.0, 0.999999999]
    text = scale.piad_point_text("ab" * 16, "Mug", values)
    lines = text.split(b"\n")
    assert lines[-1] == b"" and len(lines) == 65
    assert all(line.startswith(b"ab" * 16 + b" Mug ") and line.endswith(b" ") and b"  " not in line
               for line in lines[:-1])
    assert lines[0].split()[5:] == [b"0.0"] * 17          # zero scores as numpy prints a float32 zero
    assert lines[1].split()[2:5] == [b"-0.50000000", b"0.0", b"1.00000000"]
    back = np.loadtxt(io.BytesIO(text), usecols=range(2, 22))
    np.testing.assert_allclose(back[:, :3], values[:, :3], atol=5e-9)
    np.testing.assert_allclose(back[:, 3:], values[:, 3:], atol=5e-7)


def test_npy_files_written_in_bulk_are_what_numpy_reads(tmp_path):
    a = np.random.default_rng(4).random((2048, 4)).astype("<f4")
    scale.write_npy(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", a)
    assert (tmp_path / "a.npy").read_bytes() == (tmp_path / "b.npy").read_bytes()
    assert os.path.getsize(tmp_path / "a.npy") == 128 + a.nbytes


@pytest.mark.parametrize("layout", scale.LAYOUTS)
def test_two_builds_write_the_same_bytes(tmp_path, layout):
    a = scale.build(layout, fraction=TINY, cache=tmp_path / "a", progress=False).path
    b = scale.build(layout, fraction=TINY, cache=tmp_path / "b", progress=False).path
    files = sorted(str(p.relative_to(a)) for p in a.rglob("*") if p.is_file() and p.name != "COMPLETE")
    assert files == sorted(str(p.relative_to(b)) for p in b.rglob("*") if p.is_file() and p.name != "COMPLETE")
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
