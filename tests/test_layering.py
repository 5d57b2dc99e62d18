"""Only ``tacodata/dataset/`` knows the LeRobot file layout (issue 14, item 4).

The check reads every other module of ``tacodata/`` and ``viewer/`` with ``ast`` and flags, in
code (docstrings and comments are prose, not code, and are skipped):

- a string that names a layout path: ``meta/``, ``data/`` or ``videos/`` as a path prefix or
  segment (``"meta/tacodata/x"``, ``f"{root}/videos/..."``), anything with ``chunk-``, or
  ``info.json``;
- a path joined from a layout segment: ``p / "meta"``, ``p / "data"``, ``p / "videos"``,
  ``p / "info.json"``.

A word such as ``recipe["data"]`` or ``"metadata/"`` is not a path and passes. Code outside the
layer asks it instead: ``is_dataset``, ``lineage_parent``, ``Dataset.sidecar_path``,
``Dataset.video_file``. ``ALLOWED`` lists the exceptions, each with its reason.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCANNED = [ROOT / "tacodata", ROOT / "viewer"]
LAYER = ROOT / "tacodata" / "dataset"
PATH_TEXT = re.compile(r"(?<![\w.\-])(meta|data|videos)/|chunk-|info\.json")
SEGMENTS = {"meta", "data", "videos", "info.json"}
# (file relative to the repository, the string) -> why it is not a dataset path.
ALLOWED = {
    ("viewer/log.py", "/videos/"): "a Rerun entity path (the recording's video assets), not a file in a dataset",
}


def _docstrings(tree: ast.AST) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                ids.add(id(first.value))
    return ids


def offenders(rel: str, source: str) -> list[str]:
    """``file:line: what`` for each piece of layout knowledge in ``source``."""
    tree = ast.parse(source, filename=rel)
    skip = _docstrings(tree)
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in skip:
            if PATH_TEXT.search(node.value) and (rel, node.value) not in ALLOWED:
                found.append(f"{rel}:{node.lineno}: {node.value!r}")
        elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.Div):
            for side in (node.left, node.right):
                if isinstance(side, ast.Constant) and side.value in SEGMENTS:
                    found.append(f"{rel}:{node.lineno}: path segment {side.value!r}")
    return found


def all_offenders() -> list[str]:
    out = []
    for base in SCANNED:
        for path in sorted(base.rglob("*.py")):
            if LAYER not in path.parents:
                out += offenders(path.relative_to(ROOT).as_posix(), path.read_text())
    return sorted(set(out))


def test_the_check_finds_layout_knowledge():
    """The check itself can fail: it flags each kind of layout knowledge and passes prose."""
    code = '''"""Reads meta/info.json (a docstring: prose)."""
x = root / "meta" / "info.json"
y = f"{root}/videos/{cam}/chunk-000"
z = recipe["data"]
w = "metadata/"
'''
    lines = sorted(int(f.split(":")[1]) for f in offenders("tacodata/sample.py", code))
    # line 2: "meta" and "info.json" as segments, "info.json" as a name; line 3: "/videos/" and "/chunk-000"
    assert lines == [2, 2, 2, 3, 3]
    assert offenders("viewer/log.py", 'e = "/videos/" + name') == []  # an allowed exception
    assert offenders("viewer/other.py", 'e = "/videos/" + name') != []


def test_no_module_outside_the_dataset_layer_knows_layouts():
    found = all_offenders()
    assert not found, "layout knowledge outside tacodata/dataset/:\n" + "\n".join(found)


# ---- imports run one way (issue 14, item 5) -------------------------------------------------------------
# The command modules import the dataset layer when a command runs: the CLI imports every one of
# them to build --help, and numpy + pyarrow would add about 0.25 s to it.
LAZY_OK = {"tacodata/commands"}
# Modules still to move (their owners were asked; each entry names why it is here).
PENDING = {
    "tacodata/policy/modeling_taco.py": "policy (issue 16) owns it",
    "tacodata/policy/training.py": "policy (issue 16) owns it",
    "tacodata/sim/record.py": "policy (issue 16) owns it",
    "tacodata/sim/env.py": "policy (issue 16) owns it",
}
# What the dataset layer may import of tacodata: the layers below it.
BELOW_DATASET = {"tacodata", "tacodata.errors", "tacodata.stats", "tacodata._quiet"}


def _imports(tree: ast.AST):
    """(module imported, inside a function?) for every import statement."""
    found = []

    def visit(node, nested):
        for child in ast.iter_child_nodes(node):
            inner = nested or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                found.extend((a.name, inner) for a in child.names)
            elif isinstance(child, ast.ImportFrom) and child.module and not child.level:
                found.append((child.module, inner))
            visit(child, inner)

    visit(tree, False)
    return found


def lazy_dataset_imports(rel: str, source: str) -> list[str]:
    return [f"{rel}: imports {m} inside a function" for m, nested in _imports(ast.parse(source))
            if nested and (m == "tacodata.dataset" or m.startswith("tacodata.dataset."))]


def test_the_import_checks_can_fail():
    code = "import tacodata.dataset as td\n\ndef f():\n    from tacodata.dataset.sidecar import rows_to_table\n"
    assert lazy_dataset_imports("tacodata/x.py", code) == ["tacodata/x.py: imports tacodata.dataset.sidecar "
                                                           "inside a function"]
    assert lazy_dataset_imports("tacodata/x.py", "import tacodata.dataset as td\n") == []


def test_modules_import_the_dataset_layer_at_the_top():
    found = []
    for base in SCANNED:
        for path in sorted(base.rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if LAYER in path.parents or rel in PENDING or any(rel.startswith(p + "/") for p in LAZY_OK):
                continue
            found += lazy_dataset_imports(rel, path.read_text())
    assert not found, "\n".join(found)


def test_the_dataset_layer_imports_nothing_above_it():
    found = []
    for path in sorted(LAYER.rglob("*.py")):
        for module, _ in _imports(ast.parse(path.read_text())):
            if module.startswith("tacodata") and not module.startswith("tacodata.dataset") \
                    and module not in BELOW_DATASET:
                found.append(f"{path.relative_to(ROOT)}: imports {module}")
    assert not found, "\n".join(found)
