"""The import structure of `geoloc`, read from the source with `ast` (nothing is imported, so nothing is hidden by
import order): no import circle among its modules, no module importing a layer above its own, no private name
imported from another unit (module, or package taken whole), and never `annotator` (the app stands above the
whole library).

Every import counts, at module level and inside functions: a function-level import is still a dependency, only a
later one, and a circle through it is a circle a reader must untangle all the same. Imports under
`if TYPE_CHECKING:` are left out: they never run, and they name a type for an annotation only (the undo rules
annotate their `Session` argument that way).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GEOLOC = ROOT / "geoloc"

# The layers, lowest first. A unit is a top-level module of geoloc, or a subpackage taken whole (`session`,
# `nvdb`, `simulate`, `cli`, and `workflow`, a module or a package of modules: `geoloc.workflow.*` is one unit);
# `geoloc` is the package's own __init__. A unit may import its own layer or any layer below, never one above.
LAYERS: list[tuple[str, set[str]]] = [
    ("base: errors, conventions, geodesy, files",
     {"geoloc", "errors", "vocab", "status", "geodesy", "io", "world"}),
    ("sensors and recordings: camera models, rigs, tracks, frames, the ground",
     {"cameras", "rig", "track", "ground", "project", "annexb", "frames", "recording", "importer", "vegbilder",
      "evaluate", "review"}),
    ("estimation: one click, many clicks, calibration, tracking, matching, what a frame shows of them",
     {"locate", "latency", "triangulate", "calibration", "calibrate", "calibrate_geometry", "assist", "matching",
      "worklist", "overlay"}),
    ("stores and outside data: sessions, NVDB, reports, exports, plots, a session's calibration",
     {"session", "nvdb", "report", "export", "analysis", "plots", "session_calibration"}),
    ("the session workflow", {"workflow"}),
    ("above one session: campaigns of many drives, the drive simulator", {"campaign", "simulate"}),
    ("the command line", {"cli"}),
]
# `annotator` stands above all of these: it may import any of them, and none imports it.

LAYER_OF = {unit: i for i, (_, units) in enumerate(LAYERS) for unit in units}


def module_files() -> dict[str, Path]:
    """Every module of geoloc by dotted name (a package by its own name, for its __init__.py)."""
    out = {}
    for path in sorted(GEOLOC.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


MODULES = module_files()


def _type_checking_only(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """The Import / ImportFrom nodes of a module, at any depth, except under `if TYPE_CHECKING:`."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, ast.If) and _type_checking_only(node):
            stack.extend(node.orelse)
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        stack.extend(ast.iter_child_nodes(node))


def _known(name: str) -> str | None:
    """The geoloc module a dotted name lives in (its longest known prefix), or None for anything else."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def import_edges() -> dict[str, dict[str, list[tuple[int, str]]]]:
    """module -> {imported geoloc module: [(line, the imported name), ...]}; plus every import of annotator
    under the key 'annotator'."""
    edges: dict[str, dict[str, list[tuple[int, str]]]] = {m: {} for m in MODULES}
    for mod, path in MODULES.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in _imports(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [(a.name, a.name) for a in node.names]
            else:
                base = node.module or ""
                if node.level:  # relative: from the package, up level - 1
                    up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([base] if base else []))
                # `from geoloc import campaign` imports the module geoloc.campaign; `from geoloc.x import f`, geoloc.x
                targets = [(f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base, a.name)
                           for a in node.names]
            for target, name in targets:
                if target == "annotator" or target.startswith("annotator."):
                    edges[mod].setdefault("annotator", []).append((node.lineno, name))
                    continue
                known = _known(target)
                if known and known != mod:
                    edges[mod].setdefault(known, []).append((node.lineno, name))
    return edges


EDGES = import_edges()


def unit_of(module: str) -> str:
    return "geoloc" if module == "geoloc" else module.split(".")[1]


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_the_reader_sees_imports_at_every_depth():
    """The checks below are only as good as this reader: module-level, function-level and `from geoloc import x`
    imports all become edges, TYPE_CHECKING ones do not."""
    assert "geoloc.cli.common" in EDGES["geoloc.cli.locate"]  # module level
    assert "geoloc.locate" in EDGES["geoloc.cli.locate"]  # inside a function
    assert "geoloc.campaign" in EDGES["geoloc.cli.campaign"]  # `from geoloc import campaign`
    assert "geoloc.session.store" not in EDGES["geoloc.session.undo"]  # type annotations only
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle_among_geoloc_modules():
    graph = {m: set(targets) - {"annotator"} for m, targets in EDGES.items()}
    found = circles(graph)
    described = ["; ".join(f"{m} -> {sorted(set(graph[m]) & set(c))}" for m in c) for c in found]
    assert found == [], "import circles:\n" + "\n".join(described)


def test_every_module_has_a_layer():
    missing = sorted({unit_of(m) for m in MODULES} - set(LAYER_OF))
    assert missing == [], f"geoloc units with no layer in LAYERS (add each where it belongs): {missing}"
    stale = sorted(set(LAYER_OF) - {unit_of(m) for m in MODULES})
    assert stale == [], f"LAYERS names units that do not exist: {stale}"


def test_no_module_imports_a_layer_above_its_own():
    wrong = []
    for mod, targets in EDGES.items():
        here = LAYER_OF.get(unit_of(mod))
        for target, where in targets.items():
            if target == "annotator" or here is None:
                continue
            there = LAYER_OF.get(unit_of(target))
            if there is not None and there > here:
                wrong.append(f"{mod} (line {where[0][0]}, {LAYERS[here][0].split(':')[0]}) imports {target} "
                             f"({LAYERS[there][0].split(':')[0]})")
    assert wrong == [], "imports of a higher layer:\n" + "\n".join(wrong)


def test_geoloc_never_imports_annotator():
    wrong = [f"{m} line {line}" for m, t in EDGES.items() for line, _ in t.get("annotator", [])]
    assert wrong == [], f"the library imports the app: {wrong}"


def test_no_private_name_is_imported_from_another_unit():
    """`from geoloc.x import _name` couples a module to another's internals: what two units share is public. A
    package is one unit (as in LAYERS): its own modules may share its internals, which nothing outside it sees."""
    wrong = [f"{m} line {line}: {name} from {target}" for m, t in EDGES.items() for target, uses in t.items()
             if target != "annotator" and unit_of(target) != unit_of(m)
             for line, name in uses if name.startswith("_") and not name.startswith("__")]
    assert wrong == [], "private names imported across units:\n" + "\n".join(wrong)


@pytest.mark.parametrize("package", ["workflow"])
def test_a_package_is_one_unit_whatever_its_modules(package):
    """`geoloc.workflow` may be one module or a package of them: both are the one `workflow` unit."""
    assert unit_of(f"geoloc.{package}") == unit_of(f"geoloc.{package}.anything") == package
