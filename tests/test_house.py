"""House rules of the package's shape, read from its source with ast: the library never imports
the CLI, and no two modules need each other to import."""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGE = REPO / "graspaudit"
ENTRY_POINT = "graspaudit.__main__"  #: ``python -m graspaudit``: the one module outside cli/ that may reach it


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _resolve(name: str) -> str | None:
    """The graspaudit module an imported name lives in (``graspaudit.x.y.Name`` -> ``graspaudit.x.y``)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _type_checking(node: ast.If) -> bool:
    return "TYPE_CHECKING" in ast.unparse(node.test)


def imports(module: str) -> tuple[set[str], set[str]]:
    """(module-level, deferred) graspaudit modules ``module`` imports: deferred ones inside a function
    body; ``if TYPE_CHECKING:`` blocks, which never run, count as neither."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    top: set[str] = set()
    deferred: set[str] = set()

    def visit(node: ast.AST, inside_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _type_checking(child):
                for other in child.orelse:
                    visit(ast.Module([other], []), inside_function)
                continue
            names: list[str] = []
            if isinstance(child, ast.Import):
                names = [alias.name for alias in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = package.split(".")[: len(package.split(".")) - (child.level - 1)]
                    base = ".".join(anchor + ([child.module] if child.module else []))
                names = [base] + [f"{base}.{alias.name}" for alias in child.names]
            for name in names:
                target = _resolve(name) if name.startswith("graspaudit") else None
                if target and target != module:
                    (deferred if inside_function else top).add(target)
            visit(child, inside_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))

    visit(ast.parse(path.read_text(), str(path)), False)
    return top, deferred - top


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return found


GRAPH = {m: imports(m) for m in MODULES}


def test_the_walk_finds_imports_of_every_kind():
    # the parser reads the forms the package uses; a test that saw no imports would pass anything
    top, deferred = GRAPH["graspaudit.models.adapter"]
    assert {"graspaudit.grasp", "graspaudit.contract", "graspaudit.errors"} <= top
    assert "graspaudit.plugins" in GRAPH["graspaudit.cli"][1] | GRAPH["graspaudit.cli"][0]
    assert "graspaudit.qfaap.learned" in GRAPH["graspaudit.default_plugins.builtin_segmenters"][1]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_nothing_outside_the_cli_imports_the_cli():
    offenders = {m: sorted(t for t in top | deferred if t == "graspaudit.cli" or t.startswith("graspaudit.cli."))
                 for m, (top, deferred) in GRAPH.items()
                 if not (m == "graspaudit.cli" or m.startswith("graspaudit.cli.")) and m != ENTRY_POINT}
    assert {m: t for m, t in offenders.items() if t} == {}


def test_no_import_circle_among_module_level_imports():
    assert cycles({m: top for m, (top, _) in GRAPH.items()}) == []


def test_no_import_circle_even_through_imports_deferred_into_functions():
    # a deferred import that closes a circle hides a shared piece in the wrong module
    # (grasp <-> models.adapter, qfaap.segment <-> qfaap.learned were two): move it to its owner
    assert cycles({m: top | deferred for m, (top, deferred) in GRAPH.items()}) == []


#: the top-level modules graspaudit may import beyond the standard library: its declared
#: dependencies (pyproject's ``dependencies``) under their import names, and what those bring
#: (protobuf with mcap-protobuf-support, lz4 and zstandard with mcap, pybullet_data with
#: pybullet). typer now vendors its own click and no longer installs it: importing click worked
#: in a long-lived environment and broke a clean one.
DECLARED = {"torch", "numpy", "typer", "rich", "pluggy", "cv2", "mcap", "mcap_ros2", "mcap_protobuf", "pybullet",
            "pybullet_data", "google", "lz4", "zstandard", "graspaudit"}


def test_every_import_is_the_standard_library_or_a_declared_dependency():
    import sys

    found: dict[str, set[str]] = {}
    for module, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module else [])
            for name in names:
                found.setdefault(name.split(".")[0], set()).add(module)
    strangers = {root: sorted(where) for root, where in found.items()
                 if root not in sys.stdlib_module_names and root not in DECLARED}
    assert not strangers, f"imports of undeclared packages: {strangers}"
