"""The house rules that code can check: no import circles between ami3 modules, the
instrument's facts (hole size, angle units) defined once, in ``ami3.instrument``, and a
docstring on every public name."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "ami3"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _runtime_nodes(tree: ast.AST):
    """Every node of ``tree`` except those under ``if TYPE_CHECKING:`` (typing only)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if (isinstance(child, ast.If) and isinstance(child.test, ast.Name)
                    and child.test.id == "TYPE_CHECKING"):
                stack.extend(child.orelse)
                continue
            stack.append(child)


def _imports() -> dict[str, set[str]]:
    """Every ami3 module -> the ami3 modules it imports at run time (at module level or
    in a function; imports for type checkers only are not edges)."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        found: set[str] = set()
        for node in _runtime_nodes(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                base = node.module
                for alias in node.names:  # "from ami3.simulate import calints_writer"
                    sub = f"{base}.{alias.name}"
                    found.add(sub if sub in modules else base)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def test_no_two_modules_import_each_other():
    graph = _imports()
    circles = sorted({tuple(sorted((a, b))) for a, deps in graph.items() for b in deps
                      if a in graph.get(b, set())
                      and not (a.startswith(b + ".") or b.startswith(a + "."))})
    assert circles == [], f"modules importing each other: {circles}"


def test_the_graph_sees_imports_inside_functions():
    """The check above is only as good as the graph: a known function-level import."""
    assert "ami3.modelling.response" in _imports()["ami3.modelling.data"]


def test_instrument_facts_are_defined_once():
    """No module outside ami3/instrument spells the hole size or mas per degree."""
    facts = {0.82: "HOLE_FLAT_TO_FLAT_M", 3.6e6: "MAS_PER_DEG / RAD_PER_MAS"}
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        if path.parent.name == "instrument":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if (isinstance(node, ast.Constant) and type(node.value) is float
                    and node.value in facts):
                offenders.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno}: "
                                 f"{node.value} (use ami3.instrument.{facts[node.value]})")
    assert offenders == [], "\n".join(offenders)


def _undocumented(tree: ast.AST, prefix: str = ""):
    """Public functions, classes and methods under ``tree`` without a docstring (nested
    functions are private to their parent and not listed)."""
    for node in ast.iter_child_nodes(tree):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            continue
        if node.name.startswith("_"):
            continue
        if ast.get_docstring(node) is None:
            yield f"{prefix}{node.name}"
        if isinstance(node, ast.ClassDef):
            yield from _undocumented(node, f"{prefix}{node.name}.")


def test_every_public_name_has_a_docstring():
    """Every public function, class and method in ami3 says what it is."""
    missing = [f"{path.relative_to(PACKAGE.parent)}: {name}"
               for path in sorted(PACKAGE.rglob("*.py"))
               for name in _undocumented(ast.parse(path.read_text(), str(path)))]
    assert missing == [], f"{len(missing)} public names without a docstring:\n" + "\n".join(missing)
