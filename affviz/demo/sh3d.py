"""Reading Sweet Home 3D furniture catalogues (Debian ``sweethome3d-furniture``) and their OBJ models.

A catalogue is a ``.sh3f`` file: a zip holding ``PluginFurnitureCatalog.properties`` (Java properties: one block of
``name#N``, ``category#N``, ``model#N``, ``creator#N``, ``width#N`` / ``depth#N`` / ``height#N`` in cm,
``modelRotation#N`` ... per model) and one folder per model with its OBJ, MTL, textures and, for BlendSwap models,
a licence file naming the title, author and source page. Models are y-up, in arbitrary units: Sweet Home 3D scales
each axis to the catalogue sizes, and so do we (:func:`to_metres_z_up`).

:func:`read_obj` keeps, for every triangle, the OBJ object (``o``, else ``g``) and material (``usemtl``) it came
from, as the key ``"object|material"``: those names are the parts the demo labels are derived from.
"""
from __future__ import annotations

import html
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from affviz.core.errors import FormatError

PROPERTIES = "PluginFurnitureCatalog.properties"

# Licence of each catalogue of the Debian package (its copyright file), used where a model has no licence file.
CATALOGUE_LICENCES = {
    "BlendSwap-CC-0": "CC0-1.0",
    "BlendSwap-CC-BY": "CC-BY-3.0",
    "KatorLegaz": "CC-BY-3.0-US",
    "Reallusion": "CC-BY-3.0-US",
    "Scopia": "CC-BY-3.0",
}
# Rights holders as the Debian copyright file names them (BlendSwap models name their author themselves).
CATALOGUE_HOLDERS = {
    "KatorLegaz": "Andrew Kator & Jennifer Legaz, http://www.katorlegaz.com",
    "Reallusion": "Reallusion, http://www.reallusion.com",
    "Scopia": "Scopia Visual Interfaces Systems, s.l., http://www.scopia.es",
}
LICENCE_URLS = {
    "CC0-1.0": "https://creativecommons.org/publicdomain/zero/1.0/",
    "CC-BY-3.0": "https://creativecommons.org/licenses/by/3.0/",
    "CC-BY-3.0-US": "https://creativecommons.org/licenses/by/3.0/us/",
}
PACKAGE_URL = "http://www.sweethome3d.com/importModels.jsp"


# --- catalogues ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CatalogueModel:
    """One row of a catalogue. ``model`` is the OBJ's path inside the catalogue (posix, no leading ``/``)."""

    catalogue: str                 # the .sh3f file's stem, e.g. "Scopia"
    index: int                     # N of the ``key#N`` properties
    id: str
    name: str
    category: str
    creator: str
    model: str
    size_cm: tuple[float, float, float]          # width (x), depth (z), height (y) as in the catalogue
    model_rotation: tuple[float, ...] | None     # 3x3 row-major, applied before scaling
    licence: str                   # SPDX-like id: CC0-1.0, CC-BY-3.0, CC-BY-3.0-US
    author: str
    title: str | None = None       # the work's title on its source page (BlendSwap), when known
    url: str | None = None         # the source page, when known
    licence_file: str | None = None

    @property
    def folder(self) -> str:
        return str(PurePosixPath(self.model).parent)

    @property
    def stem(self) -> str:
        """The model's folder name, e.g. ``coffee-mug`` (what the selection refers to)."""
        return PurePosixPath(self.model).parent.name


class CatalogueFiles:
    """The files of one catalogue: a ``.sh3f`` zip, or a folder where one was unzipped."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.name = self.path.stem if self.path.is_file() else self.path.name
        self._zip = zipfile.ZipFile(self.path) if self.path.is_file() else None
        if self._zip is not None:
            self._names = sorted(n for n in self._zip.namelist() if not n.endswith("/"))
        else:
            self._names = sorted(p.relative_to(self.path).as_posix() for p in self.path.rglob("*") if p.is_file())

    def close(self) -> None:
        if self._zip is not None:
            self._zip.close()

    def names(self, folder: str = "") -> list[str]:
        """Files directly inside ``folder`` (posix, relative to the catalogue root), sorted."""
        prefix = f"{folder.strip('/')}/" if folder.strip("/") else ""
        return [n for n in self._names if n.startswith(prefix) and "/" not in n[len(prefix):]]

    def read(self, name: str) -> bytes:
        name = name.lstrip("/")
        try:
            if self._zip is not None:
                return self._zip.read(name)
            return (self.path / name).read_bytes()
        except (KeyError, OSError) as exc:
            raise FormatError(f"{name} is not in this catalogue", file=self.path,
                              fix="re-extract the Debian package (see docs/demo.md)") from exc


def find_catalogues(source: Path) -> list[Path]:
    """The catalogues below ``source``: ``*.sh3f`` files, or folders holding an unzipped one, sorted by name."""
    source = Path(source)
    found = {p.stem: p for p in sorted(source.rglob("*.sh3f")) if p.is_file()}
    for props in sorted(source.rglob(PROPERTIES)):
        found.setdefault(props.parent.name, props.parent)
    return [found[k] for k in sorted(found)]


def parse_properties(text: str) -> dict[str, str]:
    """Java ``.properties`` text (already decoded) → dict: comments, ``=``/``:``, continuations, ``\\uXXXX``."""
    out: dict[str, str] = {}
    lines = iter(text.splitlines())
    for line in lines:
        s = line.lstrip()
        if not s or s[0] in "#!":
            continue
        while s.endswith("\\") and not s.endswith("\\\\"):  # a trailing backslash continues the line
            s = s[:-1] + next(lines, "").lstrip()
        m = re.match(r"((?:[^=:\s\\]|\\.)+)\s*[=:\s]\s*(.*)$", s)
        key, value = (m.group(1), m.group(2)) if m else (s, "")
        out[_unescape(key)] = _unescape(value)
    return out


def _unescape(s: str) -> str:
    s = re.sub(r"\\u([0-9a-fA-F]{4})", lambda m: chr(int(m.group(1), 16)), s)
    return re.sub(r"\\(.)", lambda m: {"t": "\t", "n": "\n", "r": "\r"}.get(m.group(1), m.group(1)), s)


def _licence_from_text(text: str, default: str) -> str:
    if re.search(r"\bZero\b|CC0|Public Domain", text, re.I):
        return "CC0-1.0"
    if re.search(r"Attribution", text, re.I):
        return default if default.startswith("CC-BY") else "CC-BY-3.0"
    return default


def model_licence(files: CatalogueFiles, folder: str) -> dict[str, str]:
    """What a model's own licence file says (BlendSwap ``BLENDSWAP_LICENSE.txt`` or ``NNNNN - ... License.html``).

    Returns any of ``title``, ``author``, ``licence_text``, ``url``, ``licence_file``; empty if there is none.
    """
    info: dict[str, str] = {}
    for name in files.names(folder):
        base = PurePosixPath(name).name.lower()
        if "license" not in base and "licence" not in base:
            continue
        text = files.read(name).decode("utf-8", "replace")
        if base.endswith((".html", ".htm")):
            text = re.sub(r"(?s)<style.*?</style>", " ", text)
            text = html.unescape(re.sub(r"<[^>]+>", " ", text))
        text = re.sub(r"\s+", " ", text)
        # BLENDSWAP_LICENSE.txt: Thank you for downloading "T" by A Released under L Downloaded from URL
        m = re.search(r'downloading "(.*?)" by (.*?) Released under (.*?) Downloaded from (\S+)', text)
        if m:
            info.update(title=m.group(1), author=m.group(2), licence_text=m.group(3), url=m.group(4))
        # Newer html: NNNNN - T - Downloaded from Blend Swap ... Released under L You are ... Created by: A
        m = re.search(r"^\s*(\d+) - (.*?) - Downloaded from Blend Swap .*? Released under "
                      r"(Creative Commons [A-Za-z0-9. ]*?(?:\(Public Domain\))?) You are", text)
        if m:
            info.update(title=m.group(2), licence_text=m.group(3),
                        url=f"http://www.blendswap.com/blends/view/{m.group(1)}")
            a = re.search(r"Created by: (.*?) (?:Modified by|Help us|$)", text)
            if a:
                info["author"] = a.group(1).strip()
        # Older html: T by A - NNNNN - Creative Commons License ... under the following license: L You can use
        m = re.search(r"^\s*(.*?) by (.*?) - (\d+) - Creative Commons License .*? under the following license: "
                      r"(.*?) You can use", text)
        if m:
            info.update(title=m.group(1), author=m.group(2), licence_text=m.group(4),
                        url=f"http://www.blendswap.com/blends/view/{m.group(3)}")
        info["licence_file"] = name
    if "licence_text" in info:
        info["licence_text"] = re.sub(r" Modified by.*", "", info["licence_text"])
    return info


def read_catalogue(files: CatalogueFiles) -> list[CatalogueModel]:
    """Every model row of a catalogue, with its licence (the model's own licence file wins over the catalogue's)."""
    text = files.read(PROPERTIES).decode("latin-1")  # Java properties files are ISO-8859-1
    props = parse_properties(text)
    default_licence = CATALOGUE_LICENCES.get(files.name) or _licence_from_text(props.get("license", ""), "unknown")
    rows = []
    for index in sorted({int(k.split("#")[1]) for k in props if re.fullmatch(r"model#\d+", k)}):
        def get(key: str, default: str = "", index: int = index) -> str:   # this model's key
            return props.get(f"{key}#{index}", default)

        try:
            size = (float(get("width")), float(get("depth")), float(get("height")))
        except ValueError as exc:
            raise FormatError(f"model #{index} has no numeric width/depth/height", file=files.path,
                              entry=f"{PROPERTIES} model#{index}") from exc
        rotation = tuple(float(x) for x in get("modelRotation").split()) or None
        if rotation is not None and len(rotation) != 9:
            raise FormatError(f"modelRotation#{index} is not 9 numbers", file=files.path, entry=PROPERTIES)
        model = get("model").lstrip("/")
        lic = model_licence(files, str(PurePosixPath(model).parent))
        rows.append(CatalogueModel(
            catalogue=files.name, index=index, id=get("id"), name=get("name"), category=get("category"),
            creator=get("creator"), model=model, size_cm=size, model_rotation=rotation,
            licence=_licence_from_text(lic.get("licence_text", ""), default_licence),
            author=lic.get("author") or get("creator") or files.name, title=lic.get("title"), url=lic.get("url"),
            licence_file=lic.get("licence_file")))
    return rows


# --- OBJ models ---------------------------------------------------------------------------------------------
@dataclass
class ObjModel:
    """A triangulated OBJ. ``vertices`` (V, 3) float64, ``faces`` (F, 3) int64, ``keys`` (F,) ``"object|material"``."""

    vertices: np.ndarray
    faces: np.ndarray
    keys: np.ndarray

    def select(self, keep: np.ndarray) -> ObjModel:
        """The faces where ``keep`` (F,) is true, with unused vertices dropped (order kept)."""
        faces = self.faces[keep]
        used = np.unique(faces)
        remap = np.full(len(self.vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        return ObjModel(self.vertices[used], remap[faces], self.keys[keep])


def read_obj(data: bytes, *, name: str = "model.obj") -> ObjModel:
    """Parse OBJ text: ``v``, ``f`` (polygons fan-triangulated, negative indices resolved), ``o``/``g``/``usemtl``."""
    verts: list[tuple[float, float, float]] = []
    faces: list[tuple[int, int, int]] = []
    keys: list[str] = []
    obj = group = material = ""
    for line in data.decode("utf-8", "replace").splitlines():
        if line.startswith("v "):
            p = line.split()
            verts.append((float(p[1]), float(p[2]), float(p[3])))
        elif line.startswith("f "):
            idx = []
            for tok in line.split()[1:]:
                i = int(tok.split("/")[0])
                idx.append(i - 1 if i > 0 else len(verts) + i)
            key = f"{obj or group}|{material}"
            for k in range(1, len(idx) - 1):
                faces.append((idx[0], idx[k], idx[k + 1]))
                keys.append(key)
        elif line.startswith("o "):
            obj = line[2:].strip()
        elif line.startswith("g "):
            group = line[2:].strip()
        elif line.startswith("usemtl "):
            material = line[7:].strip()
    if not faces:
        raise FormatError("no faces in the OBJ", file=name)
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise FormatError("a face refers to a vertex that does not exist", file=name)
    return ObjModel(v, f, np.asarray(keys, dtype=object))


def to_metres_z_up(vertices: np.ndarray, row: CatalogueModel, *, uniform: bool = False) -> np.ndarray:
    """Sweet Home 3D model units → metres, z up (x right, y back, z up; the model's front faces -y).

    As Sweet Home 3D does: apply ``modelRotation``, then scale each axis to the catalogue width (x), height (y)
    and depth (z); ``uniform`` scales all three by the height's factor instead (models whose catalogue box is not
    the model's, e.g. a worktop overhang). Then (x, y, z)_sh3d → (x, -z, y): the y-up model's front (+z) faces -y.
    Centred on x and y, floor at z = 0.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if row.model_rotation is not None:
        v = v @ np.asarray(row.model_rotation, dtype=np.float64).reshape(3, 3).T
    lo, hi = v.min(0), v.max(0)
    extent = hi - lo
    width, depth, height = row.size_cm
    want = np.array([width, height, depth])
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(extent > 1e-12, want / extent, np.nan)
    if uniform or not np.all(np.isfinite(scale)):
        scale[:] = scale[1] if np.isfinite(scale[1]) else np.nanmedian(scale)
    v = (v - (lo + hi) / 2) * scale / 100.0
    v = np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)
    return recentre(v)


def recentre(v: np.ndarray) -> np.ndarray:
    """Centre the bounding box on x and y and put the lowest point at z = 0."""
    lo, hi = v.min(0), v.max(0)
    return v - np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])
