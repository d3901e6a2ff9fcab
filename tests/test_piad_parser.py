"""PIAD's fast point-file parser (``piad.parse_points``): the values equal ``np.loadtxt``'s (and Python ``float``'s,
which the exact reader uses) on every file it accepts, it accepts the release's spellings at C speed, and a broken
file reports the very problem the exact token-by-token reader reports."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from affviz import FormatError
from affviz.formats import piad
from affviz.formats.dataset import Dataset
from tests.fixtures.piad import build_piad, point_values

N = piad.NUM_POINTS
SHAPE_ID = "0f" * 16


def reference(data: bytes) -> np.ndarray:
    """What the issue compares with: numpy's own text reader on the 20 numeric columns, as float32 (the dtype the
    samples hold). It cannot read bare CR line ends, so those become LF first."""
    lf = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    return np.loadtxt(io.BytesIO(lf), usecols=range(2, 22), comments=None).astype(np.float32)


def same(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal bit for bit: -0.0 is not 0.0, and NaN equals NaN."""
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def text(values: np.ndarray, *, fmt=lambda v: str(np.float32(v)), sep: str = " ", head_sep: str = " ",
         lead: str = "", end: str = " \n", tail: str = "", cls: str = "Bag") -> bytes:
    rows = (f"{lead}{SHAPE_ID}{head_sep}{cls}{head_sep}" + sep.join(fmt(v) for v in row) + end for row in values)
    return ("".join(rows) + tail).encode("ascii")


@pytest.fixture(scope="module")
def values() -> np.ndarray:
    v = point_values(np.random.default_rng(7)).astype(np.float64)
    v[3, 0], v[4, 5], v[5, 6] = -0.0, -0.0, 1e-07             # negative zeros and a value float32 prints with e-07
    v[6, 1], v[7, 2] = 3.4028234663852886e38, -1.17549435e-38  # float32's largest and smallest normal
    return v


@pytest.fixture(scope="module")
def shared_fx(tmp_path_factory):
    """One dataset for the tests below: each writes the files it needs before it opens the dataset."""
    return build_piad(tmp_path_factory.mktemp("broken") / "p")


# Each case: a spelling of the same numbers; the fast path must accept it (not hand it to the slow reader).
SPELLINGS = {
    "release": {},
    "several spaces": {"sep": "   ", "head_sep": "  "},
    "tabs": {"sep": "\t", "head_sep": "\t", "end": "\t\n"},
    "mixed tabs and spaces": {"sep": " \t ", "head_sep": "\t "},
    "leading spaces": {"lead": "   "},
    "no trailing space": {"end": "\n"},
    "crlf": {"end": " \r\n"},
    "cr": {"end": "\r"},
    "trailing blank lines": {"tail": "\n\n   \n\t\n"},
    "no final newline": {"end": "\n", "tail": "<strip>"},
    "scientific": {"fmt": lambda v: f"{v:.8e}"},
    "capital exponent with plus": {"fmt": lambda v: f"{v:+.6E}"},
    "float64 repr": {"fmt": lambda v: repr(float(v))},
    "integers where whole": {"fmt": lambda v: str(int(v)) if float(v).is_integer() else str(np.float32(v))},
    "leading dot and trailing dot": {"fmt": lambda v: (str(np.float32(v)).replace("0.", ".", 1) if abs(v) < 1
                                                       else f"{v:.0f}.")},
}


@pytest.mark.parametrize("case", SPELLINGS)
def test_every_spelling_reads_fast_and_equals_loadtxt(case, values):
    options = dict(SPELLINGS[case])
    strip = options.get("tail") == "<strip>"
    options.pop("tail", None) if strip else None
    data = text(values, **options)
    data = data.rstrip(b"\n") if strip else data
    got = piad.parse_points(data)
    assert got is not None, f"{case}: left to the slow reader"
    parsed, shape_id, cls = got
    assert same(parsed, reference(data))
    assert (shape_id, cls) == (SHAPE_ID, "Bag")
    if case in ("release", "several spaces", "tabs", "crlf", "trailing blank lines"):
        assert same(parsed, values.astype(np.float32))       # what was written, exactly


def test_nan_inf_and_negative_zero_are_read_as_float_reads_them(values):
    v = values.copy()
    v[10, 3], v[11, 4], v[12, 0] = np.nan, np.inf, -np.inf
    spellings = {np.nan: ["nan", "NaN", "-nan"], np.inf: ["inf", "Infinity"], -np.inf: ["-inf", "-INF"]}
    cycle = {k: iter(s * 10) for k, s in spellings.items()}

    def fmt(x):
        for k in spellings:
            if (np.isnan(x) and np.isnan(k)) or x == k:
                return next(cycle[k])
        return str(np.float32(x))
    data = text(v, fmt=fmt)
    parsed, _, _ = piad.parse_points(data)
    assert same(parsed, reference(data))
    tokens = [line.split()[2:] for line in data.splitlines()]
    assert same(parsed, np.array([[float(t) for t in row] for row in tokens]).astype(np.float32))
    assert np.signbit(parsed[3, 0]) and np.isnan(parsed[10, 3]) and parsed[12, 0] == -np.inf


@settings(max_examples=12, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1),
       sep=st.sampled_from([" ", "  ", "\t", " \t", "\x0b", "\x0c "]),
       end=st.sampled_from(["\n", " \n", "\r\n", " \r\n", "\r", "  \n"]),
       tail=st.sampled_from(["", "\n", "\n \n\n", " \t"]),
       fmt=st.sampled_from(["float32", "repr", "e", "g17"]))
def test_random_files_equal_loadtxt(seed, sep, end, tail, fmt):
    rng = np.random.default_rng(seed)
    v = rng.normal(scale=10.0 ** rng.integers(-8, 8), size=(N, 20))    # all magnitudes, all digits of a double
    v[rng.random(v.shape) < 0.3] = 0.0
    formats = {"float32": lambda x: str(np.float32(x)), "repr": lambda x: repr(float(x)), "e": lambda x: f"{x:e}",
               "g17": lambda x: f"{x:.17g}"}
    data = text(v, fmt=formats[fmt], sep=sep, head_sep=sep, end=end, tail=tail)
    got = piad.parse_points(data)
    assert got is not None
    assert same(got[0], reference(data))
    exact = np.array([[float(t) for t in line.split()[2:]] for line in data.splitlines() if line.strip()])
    assert same(got[0], exact.astype(np.float32))           # loadtxt and float() agree through float64


def test_lines_that_start_differently_are_read_exactly(shared_fx, tmp_path, values):
    # Not the release's layout (one shape per file), so the fast path declines; the exact reader gives the same.
    lines = text(values).splitlines(keepends=True)
    lines[100] = lines[100].replace(b" Bag ", b"  Bag ")
    data = b"".join(lines)
    assert piad.parse_points(data) is None
    parsed, shape_id, cls = piad.open(shared_fx.root)._parse(data, tmp_path / "x.txt")
    assert same(parsed, reference(data)) and (shape_id, cls) == (SHAPE_ID, "Bag")


def test_a_spelling_only_float_accepts_is_read_by_the_exact_reader(shared_fx, tmp_path, values):
    data = text(values, fmt=lambda v: "1_0" if v == 0 else str(np.float32(v)))   # PEP 515 underscores
    assert piad.parse_points(data) is None
    parsed, _, _ = piad.open(shared_fx.root)._parse(data, tmp_path / "x.txt")
    assert (parsed == 10.0).sum() == (values == 0).sum()


def test_the_fixtures_point_files_read_fast(tmp_path):
    for setting in ("Seen", "Unseen"):
        fx = build_piad(tmp_path / setting, setting=setting)
        ds = Dataset(piad.open(fx.root, setting=setting))
        for sid, path in fx.points.items():
            data = path.read_bytes()
            parsed, shape_id, cls = piad.parse_points(data)
            assert same(parsed, reference(data)) and same(parsed, fx.arrays[sid])
            assert shape_id == fx.shape_ids[sid] and cls == Path(sid).name.split("_")[-2]
            s = ds.sample(sid)
            assert same(s.points, fx.arrays[sid][:, :3])
            assert all(same(s.labels[a], fx.arrays[sid][:, 3 + j]) for j, a in enumerate(ds.affordances))


# --- broken files: the fast path declines and the message is the exact reader's ---------------------------------------
def _broken(values: np.ndarray) -> dict[str, tuple[bytes, str, str | None]]:
    """name -> (file bytes, the message, the entry)."""
    good = text(values).splitlines(keepends=True)

    def with_line(i: int, line: bytes) -> bytes:
        return b"".join(good[:i] + [line] + good[i + 1:])
    tokens = good[6].split()
    wrong_count = "values, expected 22 (shape id, class, x y z, 17 scores)"
    return {
        "short row": (with_line(6, b" ".join(tokens[:-1]) + b" \n"), f"has 21 {wrong_count}", "line 7"),
        "long row": (with_line(9, b" ".join(tokens + [b"0.5"]) + b" \n"), f"has 23 {wrong_count}", "line 10"),
        "not a number": (with_line(30, b" ".join(tokens[:8] + [b"0.5x"] + tokens[9:]) + b" \n"),
                         "has a value that is not a number", "line 31"),
        "a word": (with_line(2047, b" ".join(tokens[:4] + [b"abc"] + tokens[5:]) + b" \n"),
                   "has a value that is not a number", "line 2048"),
        "empty file": (b"", "has 0 point lines, expected 2048 (one per point)", None),
        "blank file": (b"\n \n\n", "has 0 point lines, expected 2048 (one per point)", None),
        "19 columns": (text(values[:, :17]), f"has 19 {wrong_count}", "line 1"),
        "missing lines": (b"".join(good[:2000]), "has 2000 point lines, expected 2048 (one per point)", None),
        "extra line": (b"".join(good + good[:1]), "has 2049 point lines, expected 2048 (one per point)", None),
        "blank line inside": (with_line(500, b"\n" + good[500]), "has 2049 point lines, expected 2048 (one per point)",
                              None),
        "whitespace line inside": (with_line(500, b"  \t\n"), f"has 0 {wrong_count}", "line 501"),
        "ragged: one short, one long": (
            b"".join(good[:3] + [b" ".join(tokens[:-1]) + b"\n"] + good[4:7] + [b" ".join(tokens + [b"1"]) + b"\n"]
                     + good[8:]), f"has 21 {wrong_count}", "line 4"),
        "a NUL byte": (with_line(12, good[12].replace(b" ", b"\x00", 3)), f"has 19 {wrong_count}", "line 13"),
        "separator only numpy splits on": (with_line(12, good[12].replace(b" ", b"\x1f ", 4)),
                                           "has a value that is not a number", "line 13"),
    }


@pytest.mark.parametrize("case", list(_broken(np.zeros((N, 20)))))
def test_broken_files_report_the_exact_readers_problem(case, shared_fx, values):
    data, message, entry = _broken(values)[case]
    assert piad.parse_points(data) is None
    fx = shared_fx
    sid = fx.train_ids[2]
    fx.points[sid].write_bytes(data)
    backend = piad.open(fx.root)
    with pytest.raises(FormatError) as exact:
        backend._parse_exact(data, fx.points[sid])
    ds = Dataset(piad.open(fx.root))
    with pytest.raises(FormatError) as got:
        ds.sample(sid)
    assert (got.value.problem, got.value.entry, got.value.fix) == (exact.value.problem, exact.value.entry,
                                                                   exact.value.fix)
    assert (got.value.problem, got.value.entry) == (message, entry)
    assert got.value.file.endswith("Point_Train_Chair_3.txt")
    [p] = [p for p in ds.problems if p.file and Path(p.file).name == "Point_Train_Chair_3.txt"]
    assert (p.message, p.entry) == (message, entry)


def test_nan_and_out_of_range_scores_are_problems_not_parse_errors(shared_fx, values):
    fx = shared_fx
    sid = fx.train_ids[0]
    v = values.copy()
    v[41, 1] = np.nan                                      # a coordinate: the sample cannot be shown
    fx.points[sid].write_bytes(text(v))
    v = values.copy()
    v[99, 3 + 2] = np.nan                                  # the 'lift' column
    v[7, 3 + 5], v[8, 3 + 5] = 1.5, -0.25                  # the 'sit' column
    other = fx.train_ids[1]
    fx.points[other].write_bytes(text(v))
    for data in (fx.points[sid].read_bytes(), fx.points[other].read_bytes()):
        assert piad.parse_points(data) is not None        # read fast; the checks after parsing find them
    ds = Dataset(piad.open(fx.root))
    with pytest.raises(FormatError, match="1 of 2048 points have NaN or infinite coordinates") as exc:
        ds.sample(sid)
    assert exc.value.entry == "line 42"
    s = ds.sample(other)
    assert "lift" not in s.labels and "sit" not in s.labels and "grasp" in s.labels
    problems = {(p.message, p.entry) for p in ds.problems if Path(p.file).name == Path(other).name}
    assert problems == {("the 'lift' column has NaN or infinite scores; the sample is shown without it", "line 100"),
                        (("the 'sit' column has 2 scores outside [0, 1] (range [-0.25, 1.5]); the sample is shown "
                          "without it"), "line 8")}


# --- PIADv2: np.save's plain header read without numpy's literal_eval ----------------------------------------------
def _save(path: Path, arr: np.ndarray, **kw) -> Path:
    with path.open("wb") as f:
        np.lib.format.write_array(f, arr, allow_pickle=False, **kw)
    return path


def test_plain_npy_files_read_as_np_load_reads_them(tmp_path):
    from affviz.formats import piadv2

    rng = np.random.default_rng(3)
    base = rng.random((N, 4))
    cases = {
        "f4": (base.astype("<f4"), {}, True),
        "f8": (base, {}, True),
        "f2": (base.astype("<f2"), {}, True),
        "int32": ((base * 100).astype("<i4"), {}, True),
        "an extra column": (rng.random((N, 5)).astype("<f4"), {}, True),
        "big-endian": (base.astype(">f4"), {}, False),
        "fortran order": (np.asfortranarray(base.astype("<f4")), {}, False),
        "version 2.0 header": (base.astype("<f4"), {"version": (2, 0)}, False),
        "other shape": (rng.random((N, 3)).astype("<f4"), {}, False),
    }
    for name, (arr, kw, fast) in cases.items():
        path = _save(tmp_path / f"{name}.npy", arr, **kw)
        got = piadv2._plain_npy(path)
        assert (got is not None) == fast, name
        if fast:
            want = np.load(path)
            assert got.dtype == want.dtype and got.shape == want.shape and got.tobytes() == want.tobytes(), name
    whole = _save(tmp_path / "whole.npy", base.astype("<f4")).read_bytes()
    (tmp_path / "short.npy").write_bytes(whole[:-4])
    (tmp_path / "long.npy").write_bytes(whole + b"\0" * 4)
    assert piadv2._plain_npy(tmp_path / "short.npy") is None and piadv2._plain_npy(tmp_path / "long.npy") is None


def test_piadv2_samples_from_either_reader_are_the_same(tmp_path):
    from affviz.formats import piadv2
    from tests.fixtures.piadv2 import build_piadv2

    fx = build_piadv2(tmp_path / "v2")
    first = next(iter(fx.points))
    _save(fx.points[first], np.asfortranarray(fx.arrays[first]))   # the same numbers, a header the fast path leaves
    assert piadv2._plain_npy(fx.points[first]) is None
    ds = Dataset(piadv2.open(fx.root))
    for sid, arr in fx.arrays.items():
        assert piadv2._plain_npy(fx.points[sid]) is not None or sid == first
        s = ds.sample(sid)
        assert same(s.points, arr[:, :3].astype(np.float32))
        assert [same(v, arr[:, 3].astype(np.float32)) for v in s.labels.values()] == [True]
    last = fx.points[list(fx.points)[-1]]
    last.write_bytes(last.read_bytes()[:-8])
    with pytest.raises(FormatError, match="is truncated"):
        Dataset(piadv2.open(fx.root)).sample(list(fx.points)[-1])
