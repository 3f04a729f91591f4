"""Tests of rimeo_ppl.errors: one hierarchy, messages naming the field and value, pickling."""

from __future__ import annotations

import pickle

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
