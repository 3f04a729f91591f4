"""Tests of rimeo_ppl.errors: one hierarchy, messages naming the field and value, pickling."""

from __future__ import annotations

import ast
import pickle
from pathlib import Path

import pytest

import rimeo_ppl
from rimeo_ppl import errors


def test_hierarchy():
    E = errors
    for cls in (E.MDPValidationError, E.DataValidationError, E.LearnerOptionError,
                E.UnknownOptionError, E.UnknownMethodError, E.UnattainableTargetError,
                E.LearnerStateError, E.ConvergenceError):
        assert issubclass(cls, E.RimeoError)
        assert getattr(rimeo_ppl, cls.__name__, cls) is cls
    for cls in (E.MDPValidationError, E.LearnerStateError):
        assert issubclass(cls, ValueError)
    assert issubclass(E.ConvergenceError, RuntimeError)
    assert issubclass(E.UnknownOptionError, TypeError)
    assert issubclass(E.UnknownMethodError, KeyError)
    for cls in (E.ConvergenceWarning, E.DemonstrationHorizonWarning):
        assert issubclass(cls, E.RimeoWarning) and issubclass(cls, UserWarning)
    # the old import paths still work
    from rimeo_ppl.data import DataValidationError
    from rimeo_ppl.learners import LearnerStateError
    from rimeo_ppl.mdp import MDPValidationError
    from rimeo_ppl.planning import ConvergenceError
    assert (DataValidationError, LearnerStateError, MDPValidationError, ConvergenceError) == (
        E.DataValidationError, E.LearnerStateError, E.MDPValidationError, E.ConvergenceError)


def test_messages_name_field_index_and_value():
    e = errors.MDPValidationError("seed", "expected an int", value=None)
    assert str(e) == "seed: expected an int (got None)" and e.value is None
    assert str(errors.MDPValidationError("x", "bad")) == "x: bad"
    long = errors.MDPValidationError("x", "bad", value=list(range(1000)))
    assert len(str(long)) < 300
    k = errors.UnknownMethodError("method", "unknown method", value="bogus")
    assert str(k) == "method: unknown method (got 'bogus')"  # not KeyError's repr quoting
    d = errors.DataValidationError("trajectories[2]", "bad action", 5, ("s", "a"))
    assert str(d) == "trajectories[2], step 5: bad action (got ('s', 'a'))"


@pytest.mark.parametrize("exc", [
    errors.LearnerOptionError("irl_l2", "must be >= 0", value=-1.0),
    errors.UnattainableTargetError("target_features", "no policy attains it", distance=2.0),
    errors.LearnerStateError("f.npz: corrupt", path="f.npz", field="file"),
    errors.UnknownMethodError("method", "unknown", value="x"),
])
def test_pickle_round_trip(exc):
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is type(exc) and str(back) == str(exc)
    assert back.__dict__ == exc.__dict__


def test_every_error_and_warning_is_exported_at_the_top_level():
    classes = [v for v in vars(errors).values() if isinstance(v, type)
               and issubclass(v, (errors.RimeoError, errors.RimeoWarning))
               and v.__module__ == errors.__name__]
    assert len(classes) >= 14
    for cls in classes:
        assert getattr(rimeo_ppl, cls.__name__, None) is cls, cls.__name__
        assert cls.__name__ in rimeo_ppl.__all__ and cls.__name__ in errors.__all__


# ---------------------------------------------------------------------- every raise is typed
ROOT = Path(rimeo_ppl.__file__).parent.parent
SOURCES = sorted([*(ROOT / "rimeo_ppl").rglob("*.py"), *(ROOT / "domains").rglob("*.py")])

#: Raises that are not a RimeoError by design: a protocol of Python or of a library
#: demands that exact type.
_ALLOWED = {
    "SystemExit",  # `raise SystemExit(main())`: a script's exit status
    "argparse.ArgumentTypeError",  # argparse's protocol for type= callables (exit 2)
    "gym.error.ResetNeeded",  # Gymnasium's protocol for environments
    "out['error']",  # threads.run_with_threads re-raises the worker's exception, whatever it is
    "outcome.exception",  # schedule re-raises a failed run's own exception, whatever it is
}



def _class_bases() -> dict[str, set[str]]:
    """Class name -> the names of its bases, over the library and the domains."""
    bases: dict[str, set[str]] = {}
    for path in SOURCES:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef):
                bases.setdefault(node.name, set()).update(
                    ast.unparse(b).rsplit(".", 1)[-1] for b in node.bases)
    return bases


def _derives(name: str, roots: set[str], bases: dict[str, set[str]], seen=()) -> bool:
    if name in roots:
        return True
    if name in seen or name not in bases:
        return False
    return any(_derives(b, roots, bases, (*seen, name)) for b in bases[name])


def _returns() -> dict[str, str]:
    """Function name -> its return annotation, over the library and the domains (error
    factories: ``def mdp_type_error(...) -> MDPValidationError``)."""
    return {n.name: ast.unparse(n.returns).strip("'\"") for path in SOURCES
            for n in ast.walk(ast.parse(path.read_text()))
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.returns}


def _raises(path: Path, returns: dict[str, str]):
    """``(line, what, verdict)`` per raise statement: verdict ``"ok"``, ``"check"`` (the
    named class must be a RimeoError) or ``"bad"``."""
    tree = ast.parse(path.read_text())
    parents = {c: p for p in ast.walk(tree) for c in ast.iter_child_nodes(p)}

    def enclosing(node, kinds):
        while node in parents:
            node = parents[node]
            if isinstance(node, kinds):
                yield node

    for node in ast.walk(tree):
        if not isinstance(node, ast.Raise) or node.exc is None:
            continue  # a bare `raise` re-raises
        exc = node.exc
        target = exc.func if isinstance(exc, ast.Call) else exc
        what = ast.unparse(target)
        fns = list(enclosing(node, (ast.FunctionDef, ast.AsyncFunctionDef)))
        fn = fns[0] if fns else None
        annotated = {a.arg: ast.unparse(a.annotation).removeprefix("type[").removesuffix("]")
                     for f in fns for a in f.args.args + f.args.kwonlyargs
                     if a.annotation is not None and ast.unparse(a.annotation).startswith(
                         "type[")}
        if isinstance(exc, ast.Name) and any(
                h.name == exc.id for h in enclosing(node, ast.ExceptHandler)):
            yield node.lineno, what, "ok"  # re-raise of the caught exception
        elif what == "NotImplementedError" and fn is not None and len(
                [s for s in fn.body if not (isinstance(s, ast.Expr) and isinstance(
                    s.value, ast.Constant))]) == 1:
            yield node.lineno, what, "ok"  # an interface method the subclasses override
        elif what == "AttributeError" and fn is not None and fn.name == "__getattr__":
            yield node.lineno, what, "ok"  # a module's lazy attributes (PEP 562)
        elif what in _ALLOWED:
            yield node.lineno, what, "ok"
        elif isinstance(target, ast.Name) and annotated.get(target.id):
            # a parameter `error: type[MDPValidationError]` of an enclosing function
            yield node.lineno, annotated[target.id], "check"
        elif isinstance(exc, ast.Call) and what in returns:
            yield node.lineno, returns[what], "check"  # an error factory
        elif isinstance(target, (ast.Name, ast.Attribute)) and not isinstance(exc, ast.Name):
            yield node.lineno, what.rsplit(".", 1)[-1], "check"
        else:
            yield node.lineno, what, "bad"


def _offenders() -> list[str]:
    bases, returns = _class_bases(), _returns()
    out = []
    for path in SOURCES:
        text = path.read_text()
        for line, what, verdict in _raises(path, returns):
            ok = verdict == "ok" or verdict == "check" and (
                _derives(what, {"RimeoError"}, bases)
                or _derives(what, {"KeyboardInterrupt"}, bases)  # a control-flow signal
                or what.startswith("_") and f"except {what}" in text)  # caught in its module
            if not ok:
                out.append(f"{path.relative_to(ROOT)}:{line}: {what}")
    return out


def test_every_raise_is_a_rimeo_error():
    """Every ``raise X(...)`` under rimeo_ppl/ and domains/ raises a RimeoError subclass,
    read from the source (the exceptions: ``_ALLOWED``, re-raises, interface methods'
    NotImplementedError, module ``__getattr__``, private signals caught in their module,
    KeyboardInterrupt subclasses)."""
    found = _offenders()
    assert found == [], "raise a RimeoError subclass (rimeo_ppl.errors)"


def test_the_raise_reader_flags_a_builtin_raise(tmp_path):
    path = tmp_path / "m.py"
    path.write_text("def f(x):\n    if x:\n        raise ValueError('bad')\n"
                    "    try:\n        g()\n    except OSError as exc:\n        raise exc\n")
    assert [v for _, _, v in _raises(path, {})] == ["check", "ok"]
    assert not _derives("ValueError", {"RimeoError"}, _class_bases())
    assert _derives("DataValidationError", {"RimeoError"}, _class_bases())
