"""The experiments package in four rooms with arrows one way, read from the source: every
import statement of rimeo_ppl/experiments/*.py (at module level or in a function) goes to
a module of the same room or of a room below, and the module graph has no cycle."""

import ast
from pathlib import Path

import rimeo_ppl.experiments as experiments

PACKAGE = Path(experiments.__file__).parent
#: The rooms, lowest first: a module imports from its own room or the ones before it.
ROOMS = {
    "spec": {"spec", "grid", "problems"},
    "results": {"summary", "results", "plots", "report"},
    "unit": {"runner"},
    "orchestration": {"executors", "schedule", "sweep"},
    "entry": {"cli", "__init__"},
}
RANK = {m: i for i, mods in enumerate(ROOMS.values()) for m in mods}


def imported_modules(path: Path) -> set[str]:
    """The modules of this package that ``path`` imports (``__init__``: the package)."""
    modules = {p.stem for p in PACKAGE.glob("*.py")}
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and (node.level == 1 or node.module and (
                node.module + ".").startswith("rimeo_ppl.experiments.")):
            rest = node.module if node.level else node.module[len("rimeo_ppl.experiments"):]
            rest = (rest or "").lstrip(".")
            if rest:  # from .spec import X, from rimeo_ppl.experiments.spec import X
                found.add(rest.split(".")[0])
            else:  # from . import runner (a module) or run_demo (the package's)
                found |= {a.name if a.name in modules else "__init__" for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[2] for a in node.names
                      if a.name.startswith("rimeo_ppl.experiments.")}
    return found - {path.stem}


def graph() -> dict[str, set[str]]:
    return {p.stem: imported_modules(p) for p in sorted(PACKAGE.glob("*.py"))}


def test_every_module_has_a_room():
    assert set(graph()) == set(RANK)


def test_arrows_point_down_or_within_a_room():
    up = [f"{m} ({room_of(m)}) imports {t} ({room_of(t)})"
          for m, targets in graph().items() for t in targets if RANK[t] > RANK[m]]
    assert up == []


def test_no_import_cycle():
    g, state, cycles = graph(), {}, []

    def visit(m, path):
        state[m] = "open"
        for t in sorted(g[m]):
            if state.get(t) == "open":
                cycles.append(" -> ".join(path[path.index(t):] + [t]))
            elif t not in state:
                visit(t, path + [t])
        state[m] = "done"

    for m in sorted(g):
        if m not in state:
            visit(m, [m])
    assert cycles == []


def test_the_reader_sees_relative_and_absolute_imports(tmp_path):
    src = tmp_path / "x.py"
    src.write_text("from .spec import A\nfrom . import runner\nimport rimeo_ppl.experiments.plots"
                   "\ndef f():\n    from rimeo_ppl.experiments import run_one\n")
    assert imported_modules(src) == {"spec", "runner", "plots", "__init__"}


def room_of(module: str) -> str:
    return next(room for room, mods in ROOMS.items() if module in mods)
