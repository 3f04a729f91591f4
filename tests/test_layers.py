"""The library does not import the paper's domains (domains depend on rimeo_ppl, never the
reverse): every import statement of every module under rimeo_ppl/, at module level or in
a function, is read from the source.  (The experiments' registry names its domains by
module path, data it imports at run time: the hook, not a dependency.)  And the import
graph of the library, read the same way, has no cycle."""

import ast
from pathlib import Path

import rimeo_ppl

PACKAGE = Path(rimeo_ppl.__file__).parent


def _imports(path: Path, package: Path):
    tree = ast.parse(path.read_text(), str(path))
    rel = path.relative_to(package).with_suffix("").parts  # e.g. ("experiments", "plots")
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # resolve a relative import against the module's package
                base = ["rimeo_ppl", *rel[:len(rel) - node.level]]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            yield node.lineno, name
            for alias in node.names:  # `from . import domains`
                yield node.lineno, f"{name}.{alias.name}"
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(
                node.func, "id", None)) == "import_module" and node.args and isinstance(
                node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
            yield node.lineno, node.args[0].value  # importlib.import_module("...")


def domain_imports(package: Path) -> list[str]:
    """``path:line: module`` of every import of a domain under ``package``."""
    sources = [p for p in package.rglob("*.py") if "domains" not in p.relative_to(package).parts]
    assert len(sources) > 30
    return [f"{p.relative_to(package)}:{line}: {name}" for p in sources
            for line, name in _imports(p, package)
            if name == "rimeo_ppl.domains" or name.startswith("rimeo_ppl.domains.")]


def test_no_module_of_the_library_imports_a_domain():
    assert domain_imports(PACKAGE) == []


# ---------------------------------------------------------------------- import cycles
def _module_name(path: Path, package: Path) -> str:
    parts = path.relative_to(package.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _type_checking_lines(tree: ast.AST) -> set[int]:
    """Lines of the ``if TYPE_CHECKING:`` blocks (imports for annotations only)."""
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                lines.update(range(sub.lineno, (sub.end_lineno or sub.lineno) + 1))
    return lines


def _targets(node: ast.AST, rel: tuple[str, ...]) -> list[str]:
    """The modules an import statement names: ``from p import x`` names ``p.x`` when that
    may be a module, and ``p`` (resolved later to the longest existing module)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:
        base = ".".join(["rimeo_ppl", *rel[:len(rel) - node.level]] + ([base] if base else []))
    return [f"{base}.{alias.name}" for alias in node.names]


def import_graph(package: Path) -> dict[str, set[str]]:
    """Module -> the library modules it imports (module level or in a function, and
    ``import_module("...")`` calls; not the ``TYPE_CHECKING`` ones).  ``from p import x``
    imports the module ``p.x`` if there is one, else ``p``; the packages above a module
    (which Python initializes first anyway) are not edges."""
    paths = {_module_name(p, package): p for p in package.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in paths.items():
        tree = ast.parse(path.read_text(), str(path))
        skip = _type_checking_lines(tree)
        rel = path.relative_to(package).with_suffix("").parts
        names = [t for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))
                 and node.lineno not in skip for t in _targets(node, rel)]
        names += [t for line, t in _imports(path, package) if line not in skip and not any(
            isinstance(n, (ast.Import, ast.ImportFrom)) and n.lineno == line
            for n in ast.walk(tree))]  # importlib.import_module("...")
        found = set()
        for target in names:
            while target not in paths and "." in target:
                target = target.rsplit(".", 1)[0]
            if target in paths and target != name and not name.startswith(target + "."):
                found.add(target)
        graph[name] = found
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_cycle_and_the_graph_reads_function_imports():
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    graph = import_graph(PACKAGE)
    assert "rimeo_ppl.validate" in graph["rimeo_ppl.mdp"]
    assert "rimeo_ppl.models.pair_hmm" in graph["rimeo_ppl.inference.forward_backward"]
    assert "rimeo_ppl.planning" in graph["rimeo_ppl.learners.base"]  # a function's import


def test_the_core_has_no_import_cycle():
    cycles = [c for c in import_cycles(import_graph(PACKAGE))
              if not any(m.startswith("rimeo_ppl.experiments") for m in c)]
    assert cycles == []


def test_experiments_have_no_import_cycle():
    assert import_cycles(import_graph(PACKAGE)) == []
