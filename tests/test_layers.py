"""The library does not import the paper's domains (domains depend on rimeo_ppl, never the
reverse): every import statement of every module under rimeo_ppl/, at module level or in
a function, is read from the source.  (The experiments' registry names its domains by
module path, data it imports at run time: the hook, not a dependency.)"""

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
