"""Every error and warning the library raises on purpose (user guide: docs/errors.md).

All errors derive from :class:`RimeoError`, so ``except rimeo_ppl.RimeoError`` catches
everything the library raises deliberately; each also derives from the matching built-in
(``ValueError`` for bad input and unusable files, ``RuntimeError`` for a solver that did
not converge), so existing ``except ValueError`` code keeps working.

* :class:`MDPValidationError` (``ValueError``): an argument is invalid; names the
  ``field``, the ``index`` (if any) and the offending ``value``.  Raised before any state
  changes.
  * :class:`DataValidationError`: trajectory data (in memory or in a file).
  * :class:`LearnerOptionError`: a learner option or the learner's ``seed``
    (``field`` = the option's name);
    :class:`UnknownOptionError` (also ``TypeError``) for a misspelt option,
    :class:`UnknownMethodError` (also ``KeyError``) for an unknown method key.
  * :class:`UnattainableTargetError`: MaxEnt IRL was asked to match feature
    expectations that no policy of the MDP has.
* :class:`LearnerStateError` (``ValueError``): a saved learner state cannot be used
  (missing, truncated, corrupt, foreign, another version, class or MDP, inconsistent).
* :class:`ConvergenceError` (``RuntimeError``): an iterative solver did not reach its
  documented tolerance within its cap.
* :class:`UnsupportedError` (``NotImplementedError``): valid inputs in a combination the
  library does not implement (autograd through the sparse infinite-horizon solve).
* :class:`rimeo_ppl.extras.MissingExtraError` (``ImportError``): an optional dependency
  is not installed.

Warnings derive from :class:`RimeoWarning` (``UserWarning``):
:class:`ConvergenceWarning` (a result is returned with ``converged=False``),
:class:`DemonstrationHorizonWarning` (short demonstrations are compared with
infinite-horizon occupancies), :class:`RegularizedFitWarning` (``maxent_irl``'s
default fell back from exact matching to a ridge) and :class:`MCMCDiagnosticsWarning`
(``run_mcmc`` with fewer samples than its diagnostics need).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = [
    "CacheError",
    "ConvergenceError",
    "ConvergenceWarning",
    "CorruptFileError",
    "DataValidationError",
    "DemonstrationHorizonWarning",
    "LearnerOptionError",
    "LearnerStateError",
    "MCMCDiagnosticsWarning",
    "NoConfidenceWarning",
    "MDPValidationError",
    "RegularizedFitWarning",
    "RimeoError",
    "RimeoWarning",
    "SimulationError",
    "UnattainableTargetError",
    "UnknownMethodError",
    "UnknownOptionError",
    "UnsupportedError",
]


class RimeoError(Exception):
    """Base class of every error rimeo_ppl raises deliberately."""


class _Unset:
    """No offending value given (``None`` itself can be the offending value)."""

    def __repr__(self) -> str:  # pragma: no cover - never shown
        return "<unset>"


_UNSET: Any = _Unset()


class MDPValidationError(RimeoError, ValueError):
    """Invalid input, naming the offending field, index and value.

    ``MDPValidationError(text)`` with a single argument rebuilds an error from its full
    message (what ``pickle`` and ``pyro.poutine.trace`` do); ``field``, ``index`` and
    ``value`` are then ``None`` unless restored (pickle restores them).
    """

    def __init__(self, field: str, message: str | None = None, index: Any = None,
                 value: Any = _UNSET):
        if message is None:
            ValueError.__init__(self, field)
            self.field = self.index = self.value = None
            return
        self.field = field
        self.index = index
        self.value = None if value is _UNSET else value
        text = f"{self._where(field, index)}: {message}"
        if value is not _UNSET:
            text += f" (got {_fmt_value(value)})"
        ValueError.__init__(self, text)

    @staticmethod
    def _where(field: str, index: Any) -> str:
        return f"{field}" if index is None else f"{field}[{_fmt_index(index)}]"

    def __str__(self) -> str:  # one plain message, also for the KeyError subclass
        return str(self.args[0]) if self.args else ""


class DataValidationError(MDPValidationError):
    """Invalid trajectory data, naming the field (with the trajectory), the step and the value.

    Messages read ``"trajectories[3], step 2: action not allowed in its state (got ...)"``;
    ``index`` is always a time step (the trajectory is part of ``field``).
    """

    @staticmethod
    def _where(field: str, index: Any) -> str:
        return field if index is None else f"{field}, step {index}"


class LearnerOptionError(MDPValidationError):
    """A learner option (or the learner's ``seed``) has a bad value; ``field`` is its name."""


class UnknownOptionError(LearnerOptionError, TypeError):
    """A learner got an option it does not have (also a ``TypeError``, like any unexpected
    keyword argument)."""


class UnknownMethodError(LearnerOptionError, KeyError):
    """``make_learner`` got an unknown method key (also a ``KeyError``)."""


class UnattainableTargetError(MDPValidationError):
    """MaxEnt IRL target feature expectations that no policy of the MDP attains.

    ``distance`` is the sup-norm distance from the target to the nearest attainable
    feature expectations (from a linear program over occupancy measures), ``nearest``
    that point ``[K]`` (``None`` if the error was found without the linear program).
    """

    def __init__(self, field: str, message: str | None = None, index=None, value=_UNSET, *,
                 distance: float | None = None, nearest: torch.Tensor | None = None):
        super().__init__(field, message, index, value)
        self.distance = distance
        self.nearest = nearest


class LearnerStateError(RimeoError, ValueError):
    """A saved learner state cannot be used (missing, truncated, corrupt, foreign file, or
    another version, class or MDP, or arrays inconsistent with the learner).

    ``path`` is the file and ``field`` what is wrong (``"file"``, ``"header.options"``,
    ``"state/theta"``, ...) when known.  Loading never returns a partially restored learner.
    """

    def __init__(self, message: str, *, path: Any = None, field: str | None = None):
        ValueError.__init__(self, message)
        self.path = None if path is None else str(path)
        self.field = field


class CorruptFileError(RimeoError, ValueError):
    """:func:`rimeo_ppl.data.read_npz` found a file that is not a valid ``.npz`` (callers
    such as ``load`` turn it into their own typed error)."""


class ConvergenceError(RimeoError, RuntimeError):
    """An iterative solver did not reach its documented tolerance within its cap."""


class SimulationError(RimeoError, RuntimeError):
    """A domain simulator left its MDP, or was used out of order (the message says how)."""


class CacheError(RimeoError, OSError):
    """A recording cache entry could not be written or published."""


class UnsupportedError(RimeoError, NotImplementedError):
    """Valid inputs in a combination the library does not implement; the message says
    which and what works instead."""


class RimeoWarning(UserWarning):
    """Base class of rimeo_ppl's warnings."""


class ConvergenceWarning(RimeoWarning):
    """A solver returned a result that did not meet its tolerance (``converged=False``)."""


class RegularizedFitWarning(RimeoWarning):
    """``maxent_irl`` with the default ``l2=None`` could not match the target exactly and
    used a ridge; the message names the ridge and the remaining error."""


class MCMCDiagnosticsWarning(RimeoWarning):
    """``run_mcmc`` drew too few samples per chain for its diagnostics (NaN ``n_eff`` and
    ``r_hat``)."""


class NoConfidenceWarning(RimeoWarning):
    """A session had no confidence score for a learner whose ``P*`` learns only from
    scores (RIMEO, Eqs. 7-8): ``P*`` stays where it is; ``rimeo-ml`` learns the
    observation model from the observations alone."""


class DemonstrationHorizonWarning(RimeoWarning):
    """Demonstrations much shorter than the MDP's (infinite) horizon are matched against
    infinite-horizon occupancies; fitting in ``mdp.with_horizon(L)`` is usually meant."""


def _fmt_index(index: Any) -> str:
    if isinstance(index, tuple):
        return ", ".join(str(int(i)) if _is_int(i) else str(i) for i in index)
    return str(int(index)) if _is_int(index) else str(index)


def _is_int(x: Any) -> bool:
    if isinstance(x, bool):
        return False
    return isinstance(x, (int, np.integer)) or (
        torch.is_tensor(x) and x.numel() == 1 and not x.is_floating_point())


def _fmt_value(value: Any, limit: int = 200) -> str:
    """``repr`` of an offending value, shortened (a long list or a big tensor)."""
    try:
        text = repr(value)
    except Exception:  # pragma: no cover - a value whose repr fails
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."
