"""Declarative validation of learner options (and seeds).

Each learner class lists its options' defaults in ``_options`` and a check per option in
``_option_checks`` (merged along the class hierarchy, then with :data:`SHARED_CHECKS` for
options shared by several learners, matched by name).  A check is a callable
``check(value, name, mdp) -> value`` that returns the normalized value (JSON-serializable,
so that ``save`` can write it) or raises :class:`~rimeo_ppl.errors.LearnerOptionError`
naming the option and the value.  Every option's bad values are thus rejected when the
learner is constructed, never later in a session.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch

from ..errors import LearnerOptionError, MDPValidationError
from ..mdp import TabularMDP, check_horizon

__all__ = [
    "SHARED_CHECKS",
    "Check",
    "boolean",
    "choice",
    "horizon_option",
    "integer",
    "optional",
    "real",
    "check_seed",
]

Check = Callable[[Any, str, TabularMDP], Any]

#: Integer options that set an amount of work (iterations, samples) are capped here: a
#: value above it would never finish.
MAX_WORK = 10_000_000


def _fail(name: str, message: str, value: Any) -> LearnerOptionError:
    return LearnerOptionError(name, message, value=value)


def _number(value: Any, name: str) -> float:
    if isinstance(value, (bool, np.bool_)):
        raise _fail(name, "expected a number, not a bool", value)
    if torch.is_tensor(value) or isinstance(value, np.ndarray):
        if value.ndim != 0 or value.dtype in (torch.bool, np.bool_) or (
                torch.is_tensor(value) and value.is_complex()) or (
                isinstance(value, np.ndarray) and value.dtype.kind not in "iuf"):
            raise _fail(name, "expected a real number", value)
        return float(value)
    if not isinstance(value, (int, float, np.integer, np.floating)):
        raise _fail(name, "expected a number", value)
    return float(value)


def real(low: float | None = None, high: float | None = None, *, low_open: bool = False,
         high_open: bool = False) -> Check:
    """A finite real number in ``[low, high]`` (open ends as asked); returns a float."""
    lo_b, hi_b = ("(" if low_open else "["), (")" if high_open else "]")
    where = f" in {lo_b}{'-inf' if low is None else low}, {'inf' if high is None else high}{hi_b}"

    def check(value, name, mdp):
        x = _number(value, name)
        if not math.isfinite(x):
            raise _fail(name, "expected a finite number" + where, value)
        if low is not None and (x < low or (low_open and x == low)):
            raise _fail(name, "expected a number" + where, value)
        if high is not None and (x > high or (high_open and x == high)):
            raise _fail(name, "expected a number" + where, value)
        return x

    check.doc = "number" + where
    return check


def integer(low: int = 0, high: int = MAX_WORK) -> Check:
    """An int (not a bool, not a float, even an integral one) in ``[low, high]``."""

    def check(value, name, mdp):
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise _fail(name, f"expected an int in [{low}, {high}]", value)
        if not low <= value <= high:
            raise _fail(name, f"expected an int in [{low}, {high}]", value)
        return int(value)

    check.doc = f"int in [{low}, {high}]"
    return check


def boolean() -> Check:
    def check(value, name, mdp):
        if not isinstance(value, (bool, np.bool_)):
            raise _fail(name, "expected True or False", value)
        return bool(value)

    check.doc = "bool"
    return check


def choice(*values: str) -> Check:
    def check(value, name, mdp):
        if not isinstance(value, str) or value not in values:
            raise _fail(name, f"expected one of {list(values)}", value)
        return value

    check.doc = " | ".join(repr(v) for v in values)
    return check


def optional(inner: Check) -> Check:
    """``None`` or a value accepted by ``inner``."""

    def check(value, name, mdp):
        return None if value is None else inner(value, name, mdp)

    check.doc = f"None or {getattr(inner, 'doc', 'value')}"
    return check


def horizon_option() -> Check:
    """``None`` (the demonstration length), ``"mdp"`` or a positive int horizon (capped
    like :class:`~rimeo_ppl.TabularMDP`'s)."""

    def check(value, name, mdp):
        if value is None or (isinstance(value, str) and value == "mdp"):
            return value
        try:
            return check_horizon(value, name, num_states=mdp.num_states,
                                 num_actions=mdp.num_actions)
        except MDPValidationError as exc:
            detail = str(exc).split(": ", 1)[-1].rsplit(" (got ", 1)[0]
            raise _fail(name, f"expected None, 'mdp' or a positive int: {detail}",
                        value) from None

    check.doc = "None | 'mdp' | positive int"
    return check


def probability_vector(*, open_interval: bool, size: str = "M") -> Check:
    """A number or a vector ``[M]`` (``M`` = observation features) of probabilities in
    ``(0, 1)`` (``open_interval``) or ``[0, 1]``; returns a float or a list of floats."""
    lo_b, hi_b = ("(", ")") if open_interval else ("[", "]")

    def check(value, name, mdp):
        M = mdp.num_obs_features
        if isinstance(value, (bool, np.bool_, str, bytes)) or value is None:
            raise _fail(name, f"expected a number or [{M}] numbers in {lo_b}0, 1{hi_b}", value)
        try:
            if torch.is_tensor(value) and value.layout != torch.strided:
                value = value.to_dense()
            arr = (value.detach().cpu().numpy() if torch.is_tensor(value)
                   else np.asarray(value))
        except Exception:
            raise _fail(name, f"expected a number or [{M}] numbers", value) from None
        if arr.dtype.kind not in "iuf" or arr.ndim > 1 or (arr.ndim == 1 and
                                                           arr.shape[0] != M):
            raise _fail(name, f"expected a number or [{M}] numbers in {lo_b}0, 1{hi_b}", value)
        a = arr.astype(np.float64)
        bad = ~np.isfinite(a) | ((a <= 0) | (a >= 1) if open_interval else (a < 0) | (a > 1))
        if bad.any():
            raise _fail(name, f"expected numbers in {lo_b}0, 1{hi_b}", value)
        return float(a) if a.ndim == 0 else a.tolist()

    check.doc = f"number or [M] numbers in {lo_b}0, 1{hi_b}"
    return check


def positive_pair() -> Check:
    """Two positive finite numbers (e.g. a Beta prior); returns a tuple of floats."""

    def check(value, name, mdp):
        if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, Sequence) \
                and not (torch.is_tensor(value) or isinstance(value, np.ndarray)):
            raise _fail(name, "expected two positive numbers (alpha, beta)", value)
        if torch.is_tensor(value) and value.layout != torch.strided:
            value = value.to_dense()
        items = list(value.tolist() if hasattr(value, "tolist") else value)
        if len(items) != 2:
            raise _fail(name, "expected two positive numbers (alpha, beta)", value)
        out = tuple(real(0.0, low_open=True)(v, name, mdp) for v in items)
        return out

    check.doc = "(alpha > 0, beta > 0)"
    return check


def keyword_options(func: Callable, *, exclude: Sequence[str] = ()) -> Check:
    """A dict of keyword arguments for ``func``: known names only, each value of the type
    of its default (ints >= 0, numbers finite, positive for ``*tol*`` and ``*max_iter*``)."""

    def check(value, name, mdp):
        if not isinstance(value, Mapping):
            raise _fail(name, f"expected a dict of {func.__name__} options", value)
        params = {p.name: p for p in inspect.signature(func).parameters.values()
                  if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)
                  and p.name not in exclude and p.default is not p.empty}
        out = {}
        for key, v in value.items():
            if not isinstance(key, str) or key not in params:
                raise _fail(name, f"unknown {func.__name__} option {key!r}; known: "
                            f"{sorted(params)}", value)
            out[key] = _like_default(v, params[key].default, f"{name}[{key!r}]", key)
        return out

    check.doc = f"dict of {func.__name__} keyword options"
    return check


def _like_default(v, default, field: str, key: str):
    positive = "tol" in key or "max_iter" in key or key in ("history_size",)
    if isinstance(default, bool):
        return boolean()(v, field, None)
    if isinstance(default, int):
        return integer(1 if positive else 0)(v, field, None)
    if isinstance(default, float):
        return real(0.0, low_open=positive)(v, field, None)
    if isinstance(default, str):
        if not isinstance(v, str):
            raise _fail(field, "expected a string", v)
        return v
    if isinstance(default, tuple):
        if isinstance(v, (str, bytes)) or not isinstance(v, Sequence) or len(v) != len(
                default):
            raise _fail(field, f"expected {len(default)} numbers", v)
        return [real(0.0)(x, field, None) for x in v]
    if default is None:  # e.g. max_rounds: None or an int
        return None if v is None else integer(1 if positive else 0)(v, field, None)
    return v  # pragma: no cover - other defaults are passed through


def check_seed(seed: Any) -> int:
    """A learner's seed: a non-negative int below ``2**63`` (learners replay exactly, so a
    generator or ``None`` is not accepted)."""
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        raise LearnerOptionError("seed", "expected a non-negative int (learners take an int "
                                 "seed only, so that a resumed learner replays exactly)",
                                 value=seed)
    if not 0 <= seed < 2**63:
        raise LearnerOptionError("seed", "expected an int in [0, 2**63)", value=seed)
    return int(seed)


#: Checks of options shared by several learners, matched by name.
SHARED_CHECKS: dict[str, Check] = {
    "threads": optional(integer(1, 4096)),
    "horizon": horizon_option(),
    "irl_l2": optional(real(0.0)),
    "irl_tol": real(0.0, low_open=True),
    "irl_max_iter": integer(1),
}
