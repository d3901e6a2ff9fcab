"""What ``affviz info`` reports about a dataset: counts per split, vocabulary, labelled samples, problems."""
from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable

import numpy as np

from affviz.core.errors import AffvizError
from affviz.core.metrics import POSITIVE
from affviz.core.sample import ImageGrid, InteractionImage
from affviz.formats.dataset import Dataset


def describe(ds: Dataset, *, progress: Callable[[Iterable], Iterable] | None = None) -> dict:
    """A JSON-ready summary of ``ds``. ``progress`` wraps the per-sample loop (e.g. tqdm) for big datasets.

    ``labelled[aff]`` counts samples with at least one point >= 0.5 for that affordance; ``questions`` and
    ``images`` count the (class, affordance) pairs that have any. Samples that cannot be read are listed as problems,
    and so is every interaction image that does not decode in full, is too large, or has a box without area or
    reaching outside it (each image is decoded once).
    """
    samples_per_split: Counter = Counter()
    labelled: Counter = Counter()
    pairs_labelled: set[tuple[str, str]] = set()
    pairs_with_questions: set[tuple[str, str]] = set()
    pairs_with_images: set[tuple[str, str]] = set()
    read_errors: list[dict] = []
    images: dict[int, InteractionImage] = {}   # every interaction image once (samples of a class share theirs)
    grids: list[ImageGrid] = []                 # 2D samples: the picture each is
    grid_sizes: Counter = Counter()
    grids_with_instructions = 0
    ids = ds.ids
    for sid in (progress(ids) if progress else ids):
        try:
            s = ds.sample(sid)
        except AffvizError as exc:
            read_errors.append({"file": exc.file, "entry": exc.entry, "message": exc.problem, "fix": exc.fix})
            continue
        for img in s.images:
            images.setdefault(id(img), img)
        if s.grid is not None:
            grids.append(s.grid)
            grid_sizes[f"{s.grid.width} x {s.grid.height}"] += 1
            grids_with_instructions += any(s.questions.values())
        samples_per_split[s.split] += 1
        for aff, values in s.labels.items():
            if np.any(values >= POSITIVE):
                labelled[aff] += 1
                pairs_labelled.add((s.object_class, aff))
        for aff, qs in s.questions.items():
            if qs:
                pairs_with_questions.add((s.object_class, aff))
        for img in s.images:
            pairs_with_images.add((img.object_class or s.object_class, img.affordance))
    tasks = {split: ds.tasks(split) for split in ds.splits}
    for t in (t for ts in tasks.values() for t in ts):
        if t.image is not None:
            images.setdefault(id(t.image), t.image)
    todo = list(images.values())
    for img in (progress(todo) if progress and todo else todo):
        _check_image(img, read_errors)
    for grid in (progress(grids) if progress and grids else grids):
        _check_grid(grid, read_errors)
    # Read after the loops: backends record problems they find while reading samples, boxes and images.
    problems = [p.as_dict() for p in ds.problems]
    problems += [e for e in read_errors if e not in problems]
    tasks_per_split = {split: len(ts) for split, ts in tasks.items()}
    image_tasks = [t for ts in tasks.values() for t in ts if t.image is not None]
    extra = {"images": {"count": len(grids), "sizes": dict(grid_sizes.most_common()),
                        "with_instructions": grids_with_instructions}} if grids else {}
    return {
        "path": str(ds.root),
        "format": ds.format,
        "samples": len(ds),
        "samples_per_split": {sp: samples_per_split.get(sp, 0) for sp in ds.splits},
        "tasks_per_split": tasks_per_split,
        "classes": ds.classes,
        "affordances": ds.affordances,
        "labelled": {a: labelled.get(a, 0) for a in ds.affordances},
        "pairs": {
            "labelled": len(pairs_labelled),
            "labelled_with_questions": len(pairs_labelled & pairs_with_questions),
            "labelled_without_questions": sorted(f"{c}/{a}" for c, a in pairs_labelled - pairs_with_questions),
            "with_images": len(pairs_with_images),
        },
        # GREAT and QueryMe need the knowledge text (hk/ok) beside the image: how many image tasks have it.
        "knowledge": {"image_tasks": len(image_tasks),
                      "with_knowledge": sum(t.knowledge is not None for t in image_tasks)},
        "unsaved_edits": len(ds.unsaved),
        "problems": problems,
        **extra,
    }


def _check_grid(grid: ImageGrid, errors: list[dict]) -> None:
    """A 2D sample's picture decodes in full at the size its format read from the header."""
    from affviz.core.images import check_image

    try:
        size = check_image(grid.path)
    except AffvizError as exc:
        errors.append({"file": exc.file, "entry": exc.entry, "message": exc.problem, "fix": exc.fix})
        return
    if size != (grid.width, grid.height):
        errors.append({"file": str(grid.path), "entry": None, "message": f"decodes to {size[0]} x {size[1]}, "
                       f"not the {grid.width} x {grid.height} of its header", "fix": "restore the image"})


def _check_image(img: InteractionImage, errors: list[dict]) -> None:
    """Check one interaction image (its file decodes in full; its boxes fit it). The formats' lazily read images
    (``verify``) record what they find in the dataset's problems; any other image's problem goes to ``errors``."""
    verify = getattr(img, "verify", None)
    if verify is not None:
        verify()
        return
    from affviz.core.images import check_image
    from affviz.formats.piad import box_problem

    try:
        size = check_image(img.path)
    except AffvizError as exc:
        errors.append({"file": exc.file, "entry": exc.entry, "message": exc.problem, "fix": exc.fix})
        return
    for name, box in (("subject", img.subject_box), ("object", img.object_box)):
        why = box_problem(box, size) if box is not None else None
        if why:
            errors.append({"file": str(img.box_file or img.path), "entry": None,
                           "message": f"the {name} box {box} {why}", "fix": "correct the box"})


def format_summary(info: dict) -> str:
    """The human-readable form of ``describe``'s result."""
    lines = [f"{info['path']}: {info['format']} dataset, {info['samples']} samples"]
    lines.append("split        samples    tasks")
    for split in info["tasks_per_split"]:
        lines.append(f"  {split:<10} {info['samples_per_split'].get(split, 0):>7} {info['tasks_per_split'][split]:>8}")
    lines.append(f"classes ({len(info['classes'])}): {', '.join(info['classes'])}")
    if "images" in info:   # a 2D dataset: its samples are images
        im = info["images"]
        sizes = ", ".join(f"{size}: {n}" for size, n in im["sizes"].items())
        lines.append(f"{im['count']} images ({sizes}), {im['with_instructions']} with instructions")
    lines.append(f"affordances ({len(info['affordances'])}), samples with points >= 0.5:")
    width = max((len(a) for a in info["affordances"]), default=0)
    for a in info["affordances"]:
        lines.append(f"  {a:<{width}} {info['labelled'][a]:>7}")
    pairs = info["pairs"]
    lines.append(f"(class, affordance) pairs labelled: {pairs['labelled']}, with questions: "
                 f"{pairs['labelled_with_questions']}, with interaction images: {pairs['with_images']}")
    knowledge = info.get("knowledge") or {}
    if knowledge.get("image_tasks"):
        lines.append(f"image tasks with knowledge text (GREAT, QueryMe): {knowledge['with_knowledge']} of "
                     f"{knowledge['image_tasks']}")
    if info["unsaved_edits"]:
        lines.append(f"{info['unsaved_edits']} journaled edits are not yet written into the dataset files "
                     "(they are shown; the next save writes them)")
    if info["problems"]:
        lines.append(f"problems ({len(info['problems'])}):")
        for p in info["problems"]:
            where = p["file"] or ""
            if p["entry"] is not None:
                where += f" entry {p['entry']}"
            lines.append(f"  {where}: {p['message']}" + (f" — {p['fix']}" if p.get("fix") else ""))
    else:
        lines.append("no problems found")
    return "\n".join(lines)
