"""Your own problem as an experiment: ``rimeo experiment gym:FrozenLake-v1`` and
``rimeo experiment --problem module:attribute``.

:func:`load_problem` resolves a reference to a :class:`~rimeo_ppl.problem.TabularProblem`;
:func:`problem_experiment` makes the :class:`~rimeo_ppl.experiments.ExperimentSpec` that
runs it like a named experiment (the same files, figures, sweeps and executors).
"""

from __future__ import annotations

import importlib
import inspect
import os
import re
import sys
from collections.abc import Mapping
from typing import Any

from ..errors import MDPValidationError
from .spec import ExperimentSpec

__all__ = ["GYM_PREFIX", "PROBLEM_DEFAULTS", "load_problem", "problem_experiment",
           "problem_label"]

#: The prefix of a gymnasium environment id as an experiment name.
GYM_PREFIX = "gym:"

#: Sizes of an experiment on a user's problem (each overridable by the flags).  ``length``
#: is capped at a finite horizon.
PROBLEM_DEFAULTS: dict[str, Any] = {
    "methods": ("rimeo", "rifom", "rimeo-ml", "mlirl"),
    "runs": 10, "sessions": 10, "trajectories": 4, "length": 20, "noise": 0.1,
}


def load_problem(ref: str, *, discount: float | None = None,
                 make_kwargs: Mapping[str, Any] | None = None):
    """The :class:`~rimeo_ppl.problem.TabularProblem` of a reference.

    Args:
        ref: ``"gym:ID"`` (a discrete gymnasium environment through
            :func:`~rimeo_ppl.interop.from_gymnasium`, ``ID`` may be unversioned; a
            ``seals/...`` id through :func:`~rimeo_ppl.interop.from_seals`) or
            ``"module:attribute"`` (a ``TabularProblem``, or a function of no arguments
            returning one; ``module`` importable, e.g. a file ``mymodule.py`` in the
            current folder).
        discount: for ``gym:`` (default 0.95; seals: 1 with its finite horizon); a
            module's problem has its own.
        make_kwargs: ``gym.make`` keyword arguments for ``gym:`` (``{"map_name": "8x8"}``).

    Raises:
        MDPValidationError: ``field="problem"``, naming the reference and what was wrong.
    """
    from ..interop import from_gymnasium
    from ..problem import TabularProblem

    if not isinstance(ref, str) or ":" not in ref:
        raise MDPValidationError("problem", "expected 'gym:ENV_ID' or 'module:attribute'",
                                 value=ref)
    if ref.startswith(GYM_PREFIX):
        env_id = ref[len(GYM_PREFIX):]
        if env_id.startswith("seals/"):  # a seals tabular model (its own horizon)
            from ..extras import require
            from ..interop import from_seals, gymnasium_id

            gym = require("gymnasium", "seals", "Making a seals environment")
            require("seals", "seals", "Making a seals environment")
            return from_seals(gym.make(gymnasium_id(env_id), **dict(make_kwargs or {})),
                              discount=discount)
        return from_gymnasium(env_id, discount=0.95 if discount is None else discount,
                              make_kwargs=make_kwargs)
    if discount is not None or make_kwargs:
        raise MDPValidationError("problem", "discount and gym.make arguments apply to "
                                 "gym:ENV_ID only (a module's problem has its own)",
                                 value=ref)
    module_name, _, attr = ref.partition(":")
    if os.getcwd() not in sys.path and "" not in sys.path:  # the `rimeo` script's case
        sys.path.insert(0, os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise MDPValidationError("problem", f"cannot import module {module_name!r} ({exc})",
                                 value=ref) from None
    obj: Any = module
    for part in attr.split("."):
        if not part or not hasattr(obj, part):
            raise MDPValidationError("problem", f"module {module_name!r} has no attribute "
                                     f"{attr!r}", value=ref)
        obj = getattr(obj, part)
    if callable(obj) and not isinstance(obj, TabularProblem):
        try:
            inspect.signature(obj).bind()
        except TypeError:
            raise MDPValidationError("problem", f"{attr} needs arguments; expected a "
                                     "TabularProblem or a function of no arguments "
                                     "returning one", value=ref) from None
        except ValueError:  # no signature (a builtin): let the call say
            pass
        obj = obj()
    if not isinstance(obj, TabularProblem):
        raise MDPValidationError("problem", "expected a TabularProblem (rimeo_ppl.problem) "
                                 "or a function returning one", value=type(obj).__name__)
    return obj


def problem_label(problem) -> str:
    """A file-name-safe experiment name for a problem (``seals/CliffWorld7x4-v0`` ->
    ``seals-CliffWorld7x4-v0``)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", str(problem.name)).strip("-") or "problem"


def problem_experiment(problem, **overrides) -> ExperimentSpec:
    """The experiment of a problem: :data:`PROBLEM_DEFAULTS`, then ``overrides`` (``None``
    keeps the default), ``length`` at most a finite horizon."""
    sizes = {**PROBLEM_DEFAULTS, **{k: v for k, v in overrides.items() if v is not None}}
    horizon = problem.mdp().horizon
    if horizon is not None:
        if overrides.get("length") is not None and overrides["length"] > horizon:
            raise MDPValidationError("length", f"longer than the horizon {horizon} of "
                                     f"problem {problem.name!r}", value=overrides["length"])
        sizes["length"] = min(int(sizes["length"]), int(horizon))
    sizes.setdefault("name", problem_label(problem))
    return ExperimentSpec(domain=problem, **sizes)
