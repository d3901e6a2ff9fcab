"""The app's parts know each other in one direction: ``server → tab → {its parts} → edit controller → library``.

Read from the source with ``ast`` (nothing is imported): every ``import`` of an ``affviz.app`` module counts,
at the top, inside a function (a lazy import) or under ``if TYPE_CHECKING:``. Allowed, and only this: a
``TYPE_CHECKING`` import whose names are used in annotations only (a type named for a reader and the checker, no
knowledge at run time). The library (``affviz.core``, ``store``, ``formats``, ``models``, ``evaluation``, and
``demo``, ``paths``) never imports ``affviz.app``. No app module reaches into another's private names: neither
``from affviz.app.x import _name`` nor ``obj._attr`` where ``_attr`` belongs to another app module.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
APP = ROOT / "affviz" / "app"
LIBRARY = ("core", "store", "formats", "models", "evaluation.py", "demo", "paths.py")

# Higher imports lower, never the reverse nor sideways. A new module must be placed here (the test says so).
LAYER = {
    "server": 9,                                     # the viser app: one server, shared dataset and models
    "tab": 8,                                        # one browser tab
    "edit_panel": 7, "ask_panel": 7, "metrics_panel": 7, "export": 7, "urlstate": 7,   # the tab's parts
    "parts_panel": 7,                                # the tab's Parts folder (articulated samples)
    "actions_panel": 7,                              # the tab's Actions folder (actionability, proposals, Try it)
    "highlight_panel": 7,                            # the tab's Highlighter folder (a progressive model's live run)
    "hoi_view": 7,                                   # Ask → the lifted 3D interaction's pane (QueryMe's anchors)
    "edit_tools": 6, "edit_saving": 6,               # the edit panel's parts
    "tables": 6,                                     # the dataset metrics, computed (the metrics panel draws them)
    "edit_host": 5,                                  # the edit panel's door to its tab (protocols)
    "panel_host": 5,                                 # every folder's door to its tab (the protocols' base)
    "edit_geometry": 5,                              # the edit tools' hit mesh and outlines (no viser)
    "panes": 4,                                      # drawing the panes (the edit tools draw in its frame)
    "layout": 3, "legends": 3,                       # the panes' parts
    "posing": 3,                                     # an articulated sample posed (no viser)
    "edit_controller": 2,                            # editing without viser
    "executor": 1, "text": 1, "access": 1, "brush_cursor": 1, "viser_patches": 1,   # leaves: no app imports
    "__init__": 0,
}


def _app_modules() -> list[Path]:
    return sorted(APP.glob("*.py"))


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    inside: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.body:
                inside.update(id(n) for n in ast.walk(child))
    return inside


def _annotation_nodes(tree: ast.AST) -> set[int]:
    inside: set[int] = set()
    for node in ast.walk(tree):
        notes: list[ast.expr | None] = []
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            notes += [x.annotation for x in (*a.posonlyargs, *a.args, *a.kwonlyargs, a.vararg, a.kwarg)
                      if x is not None and x.annotation is not None]
            notes.append(node.returns)
        elif isinstance(node, ast.AnnAssign):
            notes.append(node.annotation)
        for note in notes:
            if note is not None:
                inside.update(id(n) for n in ast.walk(note))
    return inside


def _imports(path: Path) -> list[tuple[str, list[str], bool, int]]:
    """(module imported, names bound, whether only for annotations, line) of every affviz import in ``path``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    checking, annotations = _type_checking_nodes(tree), _annotation_nodes(tree)
    used_at_run_time = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and id(n) not in annotations}
    used_at_run_time |= {n.value.id for n in ast.walk(tree) if isinstance(n, ast.Attribute)
                         and isinstance(n.value, ast.Name) and id(n) not in annotations}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "affviz.app":   # from affviz.app import layout
                for a in node.names:
                    bound = a.asname or a.name
                    out.append((f"affviz.app.{a.name}", [bound],
                                id(node) in checking and bound not in used_at_run_time, node.lineno))
            elif node.module.startswith("affviz"):
                names = [a.asname or a.name for a in node.names]
                out.append((node.module, names,
                            id(node) in checking and not set(names) & used_at_run_time, node.lineno))
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("affviz"):
                    top = a.asname or a.name.split(".")[0]
                    out.append((a.name, [top], id(node) in checking and top not in used_at_run_time,
                                node.lineno))
    return out


def _app_name(module: str) -> str | None:
    parts = module.split(".")
    return parts[2] if len(parts) > 2 and parts[:2] == ["affviz", "app"] else None


def test_every_app_module_has_a_layer():
    unplaced = [p.stem for p in _app_modules() if p.stem not in LAYER]
    assert not unplaced, f"place these modules in tests/test_app_layers.py LAYER (who may import them): {unplaced}"


@pytest.mark.parametrize("path", _app_modules(), ids=lambda p: p.name)
def test_app_modules_import_only_downward(path):
    mine = LAYER.get(path.stem)
    if mine is None:
        pytest.skip("not placed (see test_every_app_module_has_a_layer)")
    wrong = []
    for module, _names, annotations_only, line in _imports(path):
        other = _app_name(module)
        if other is None or annotations_only:
            continue
        theirs = LAYER.get(other)
        if theirs is None or theirs >= mine:
            wrong.append(f"{path.name}:{line} imports {module} (layer {theirs}, its own {mine})")
    assert not wrong, "upward or sideways imports in affviz/app:\n" + "\n".join(wrong)


def test_the_library_never_imports_the_app():
    wrong = []
    for part in LIBRARY:
        base = ROOT / "affviz" / part
        for path in ([base] if base.suffix == ".py" else sorted(base.rglob("*.py"))):
            for module, _names, _annotations_only, line in _imports(path):   # none allowed, even for annotations
                if _app_name(module) is not None or module == "affviz.app":
                    wrong.append(f"{path.relative_to(ROOT)}:{line} imports {module}")
    assert not wrong, "the library imports affviz.app:\n" + "\n".join(wrong)


def _private_attributes(path: Path) -> set[str]:
    """The ``self._name`` attributes a module assigns (its own private state)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and isinstance(n.ctx, ast.Store)
            and isinstance(n.value, ast.Name) and n.value.id == "self" and n.attr.startswith("_")
            and not n.attr.startswith("__")}


def test_no_app_module_reaches_into_another_modules_private_names():
    owners: dict[str, set[str]] = {}
    for path in _app_modules():
        for attr in _private_attributes(path):
            owners.setdefault(attr, set()).add(path.stem)
    wrong = []
    for path in _app_modules():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and _app_name(node.module):
                wrong += [f"{path.name}:{node.lineno} imports {node.module}.{a.name}" for a in node.names
                          if a.name.startswith("_") and not a.name.startswith("__")]
            elif isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                on_self = isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")
                theirs = owners.get(node.attr, set())
                if not on_self and theirs and path.stem not in theirs:
                    wrong.append(f"{path.name}:{node.lineno} reads .{node.attr} of {'/'.join(sorted(theirs))}")
    assert not wrong, "private names used across affviz/app modules:\n" + "\n".join(sorted(set(wrong)))
