"""A 2D dataset in the UMD layout for the viewer's browser tests, and a stand-in reader for it.

``write_umd(root)`` writes ``tools/knife_01/knife_01_0000000k_rgb.png`` + ``_label.mat`` (``gt_label``: UMD's
class map, 2 = cut) and ``instructions.csv``, as the team's UMD layout says. Each photo is blue above and green
below (so an upside-down view shows), the cut region the left third (so a mirrored one shows).

:class:`PictureModel` is a 2D grounding model. Until ``affviz.formats.umd`` exists,
``python -m tests.e2e.umd2d serve ...`` runs ``affviz`` with :class:`UmdFixture` registered first: a small
reader of exactly these files (labels from ``gt_label`` or an ``affviz_<aff>`` soft channel; a save rewrites the
``_label.mat`` through the store, keeping its other variables).
"""
from __future__ import annotations

import csv
import io
import sys
from pathlib import Path

import numpy as np
from PIL import Image

H, W = 32, 48                   # rows, columns: wider than high, so a turned picture shows
BLUE, GREEN = (40, 90, 220), (40, 180, 60)
CUT_COLS = W // 3               # the cut region: columns [0, CUT_COLS), every row
UMD_CLASSES = {1: "grasp", 2: "cut", 3: "scoop", 4: "contain", 5: "pound", 6: "support", 7: "wrap_grasp"}
INSTRUCTION = "Use the knife to cut"
IDS = ("tools/knife_01/knife_01_00000001", "tools/knife_01/knife_01_00000002")


def photo() -> np.ndarray:
    """(H, W, 3) uint8: blue above, green below."""
    img = np.zeros((H, W, 3), np.uint8)
    img[: H // 2] = BLUE
    img[H // 2:] = GREEN
    return img


def write_umd(root: Path) -> dict[str, Path]:
    """The fixture; {sample id: its ``_label.mat``}."""
    from scipy.io import savemat

    mats = {}
    for k, sid in enumerate(IDS):
        folder = root / Path(sid).parent
        folder.mkdir(parents=True, exist_ok=True)
        stem = Path(sid).name
        Image.fromarray(photo()).save(folder / f"{stem}_rgb.png")
        label = np.zeros((H, W), np.uint8)
        label[:, :CUT_COLS] = 2
        label[H - 4:, W - 6:] = 1 if k == 0 else 0     # a little grasp: another class to keep
        mats[sid] = folder / f"{stem}_label.mat"
        savemat(mats[sid], {"gt_label": label})
    with (root / "instructions.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["image", "instruction", "affordance", "split"])
        for sid in IDS:
            w.writerow([sid, INSTRUCTION, "cut", "test"])
            w.writerow([sid, "Hold the knife by its handle", "grasp", "test"])
    return mats


# --- a 2D grounding model for the panes ---------------------------------------------------------------------
class PictureModel:
    """A 2D model (``is_2d``) whose answer depends on the instruction: 1 on the left third of the picture for an
    instruction about cutting, on its bottom half otherwise."""

    name = "picture"
    inputs = frozenset({"text"})
    is_2d = True

    def predict(self, sample, question: str) -> np.ndarray:
        g = sample.grid
        mask = np.zeros((g.height, g.width), np.float32)
        if "cut" in question.lower():
            mask[:, : g.width // 3] = 1.0
        else:
            mask[g.height // 2:] = 1.0
        return mask.ravel()


def picture_model(**kwargs) -> PictureModel:
    return PictureModel()


# --- the stand-in reader (only while affviz.formats.umd does not exist) --------------------------------------
NAME = "umd-fixture"


def detect(root: Path) -> bool:
    return (root / "instructions.csv").is_file() and any(root.glob("*/*/*_label.mat"))


def open(root: Path, **options):  # noqa: A001 - the formats' entry point is called open
    return UmdFixture(Path(root))


def _backend():
    from affviz.formats.base import Backend

    return Backend


class UmdFixture(_backend()):  # type: ignore[misc]
    """Reads :func:`write_umd`'s files as 2D samples (points = pixels)."""

    format = NAME

    def __init__(self, root: Path):
        self.root = root
        self.affordances = list(UMD_CLASSES.values())
        self.classes = ["knife"]
        self.splits = ["test"]
        self.problems = []
        self._ids = sorted(str(p.relative_to(root))[: -len("_label.mat")] for p in root.glob("*/*/*_label.mat"))
        self._rows: dict[str, list[tuple[str, str]]] = {}
        with (root / "instructions.csv").open(encoding="utf-8") as f:
            for row in csv.DictReader(f):
                aff = "wrap_grasp" if row["affordance"] == "wrap-grasp" else row["affordance"]
                self._rows.setdefault(row["image"], []).append((aff, row["instruction"]))

    def _mat(self, sid: str) -> Path:
        return self.root / f"{sid}_label.mat"

    def sample_ids(self) -> list[str]:
        return list(self._ids)

    def read_sample(self, sample_id: str):
        from scipy.io import loadmat

        from affviz.core.sample import ImageGrid, Sample

        mat = loadmat(self._mat(sample_id))
        gt = np.asarray(mat["gt_label"])
        grid = ImageGrid(self.root / f"{sample_id}_rgb.png", gt.shape[0], gt.shape[1])
        labels = {}
        for k, aff in UMD_CLASSES.items():
            soft = mat.get(f"affviz_{aff}")
            labels[aff] = (np.asarray(soft, np.float32) if soft is not None else (gt == k).astype(np.float32)).ravel()
        questions: dict[str, list[str]] = {}
        for aff, text in self._rows.get(sample_id, []):
            questions.setdefault(aff, []).append(text)
        return Sample(sample_id, "knife", "test", grid.points(), labels=labels, questions=questions, grid=grid)

    def sample_split(self, sample_id: str) -> str:
        return "test"

    def sample_class(self, sample_id: str) -> str:
        return "knife"

    def tasks(self, split: str | None = None):
        from affviz.core.sample import Task

        if split not in (None, "test"):
            return []
        return [Task(f"{sid}:{aff}:{i}", sid, aff, "test", question=text)
                for sid in self._ids for i, (aff, text) in enumerate(self._rows.get(sid, []))]

    def target_files(self, sample_id: str, affordance: str) -> list[Path]:
        return [self._mat(sample_id)]

    def write_labels(self, changes, store) -> None:
        from scipy.io import loadmat, savemat

        for sid, channels in changes.items():
            path = self._mat(sid)
            mat = {k: v for k, v in loadmat(path).items() if not k.startswith("__")}
            gt = np.asarray(mat["gt_label"]).copy()
            for aff, values in channels.items():
                k = next(c for c, a in UMD_CLASSES.items() if a == aff)
                v = np.asarray(values, np.float32).reshape(gt.shape)
                gt[v >= 0.5] = k
                gt[(gt == k) & (v < 0.5)] = 0
                if np.isin(v, (0.0, 1.0)).all():
                    mat.pop(f"affviz_{aff}", None)
                else:
                    mat[f"affviz_{aff}"] = v
            mat["gt_label"] = gt

            def write(f, mat=mat) -> None:
                buf = io.BytesIO()
                savemat(buf, mat)
                f.write(buf.getvalue())

            store.replace(path, write)


def main(argv: list[str]) -> int:
    """``affviz`` with the stand-in reader sniffed first."""
    from affviz import formats
    from affviz.cli import main as affviz_main

    formats.FORMATS = {NAME: __name__, **formats.FORMATS}
    return affviz_main(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
