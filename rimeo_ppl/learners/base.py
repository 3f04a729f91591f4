"""The incremental IRL session API shared by every learner (Defn 3.1, Section 5.1).

A learner holds an MDP and a *state* (:mod:`rimeo_ppl.learners.state`: a frozen dataclass
of checked statistics, ``alpha_{1:i}`` and ``theta^{i}``) whose size does not grow with
the number of sessions.  ``learner.session(trajectories)`` validates the batch *before*
touching the state, computes a new state, and only then replaces the old one; the
returned :class:`SessionResult` holds copies.  Options are checked when the learner is
built (:mod:`rimeo_ppl.learners.options`); ``save``/``load``
(:mod:`rimeo_ppl.learners.saving`) write and read the state atomically, checksummed.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np
import torch

from ..data import (
    DataValidationError,
    NoisyTrajectory,
    ObservedBatch,
    Trajectory,
    observed_batch,
    trajectory_list,
)
from ..errors import LearnerStateError, MDPValidationError, NoConfidenceWarning, UnknownOptionError
from ..mdp import TabularMDP, mdp_type_error
from ..threads import run_with_threads
from . import saving
from .horizon import PlanningHorizon, check_horizon_code
from .options import SHARED_CHECKS, Check, check_seed
from .saving import STATE_VERSION
from .state import LearnerState

__all__ = ["IncrementalLearner", "LearnerStateError", "SessionResult", "STATE_VERSION"]


@dataclass(frozen=True)
class SessionResult:
    """What one session returns (copies: changing them never changes the learner).

    Attributes:
        session: 1-based index of the session.
        theta: reward weights ``theta^i`` ``[K]``.
        policy: the soft-optimal policy for ``theta^i``: ``[S, A]`` for an
            infinite-horizon MDP (``mdp.horizon`` None; the first step of the policy
            planned over the demonstration horizon), ``[H, S, A]`` for a finite one.
        reliability: ``P*`` ``[M]`` (``None`` for methods without an observation model).
        log_likelihood: mean over this session's trajectories of
            ``log P(xi_o | theta^i, P*_i)`` (Lemma 1's session log-likelihood).
        seconds: wall time of the session.
        diagnostics: method-specific details (solver residuals, iterations, ...).
    """

    session: int
    theta: torch.Tensor
    policy: torch.Tensor
    reliability: torch.Tensor | None
    log_likelihood: float
    seconds: float
    diagnostics: dict[str, Any] = field(default_factory=dict)


def _copy(x):
    """A deep copy of tensors inside dicts, lists and tuples (other values as they are)."""
    if torch.is_tensor(x):
        return x.detach().clone()
    if isinstance(x, np.ndarray):
        return x.copy()
    if isinstance(x, dict):
        return {k: _copy(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_copy(v) for v in x)
    return x


class IncrementalLearner(PlanningHorizon):
    """Base class: validation, the state swap, timing, save/load.

    Subclasses set ``method`` (the CLI key), implement :meth:`initial_state` and
    :meth:`_session` (a pure function of the old state and the batch returning the new
    state and the result fields), list their constructor options' defaults in
    ``_options`` and a check per option in ``_option_checks``
    (:mod:`rimeo_ppl.learners.options`; options shared by several learners are found in
    ``SHARED_CHECKS`` by name).  Bad values raise
    :class:`~rimeo_ppl.errors.LearnerOptionError` naming the option at construction.
    """

    method: ClassVar[str] = "base"
    requires_noisy: ClassVar[bool] = True
    #: What the confidence scores feed, for learners that learn nothing without them
    #: (a session with no score at all warns); ``None``: scores are optional.
    needs_scores_for: ClassVar[str | None] = None

    def __new__(cls, *args, **kwargs):
        # Checked here, before any subclass __init__ touches the MDP (RIMEO(None) must be
        # a typed error, not an AttributeError).  No arguments: unpickling / copying.
        if args or kwargs:
            mdp = args[0] if args else kwargs.get("mdp")
            if not isinstance(mdp, TabularMDP):
                raise mdp_type_error(mdp)
            if "seed" in kwargs:
                check_seed(kwargs["seed"])
        return super().__new__(cls)

    def __init__(self, mdp: TabularMDP, *, seed: int = 0, **options):
        self.mdp = mdp  # checked by __new__
        self.seed = check_seed(seed)
        self._planning_cache: dict[int, TabularMDP] = {}
        self.options = self._check_options(options)
        self.state: LearnerState = self.initial_state()
        self.history: list[SessionResult] = []

    # ------------------------------------------------------------ to override
    #: ``threads``: intra-op threads of a session (default 1: robust on a shared machine;
    #: ``None``: the caller's setting); see :mod:`rimeo_ppl.threads`.
    _options: ClassVar[dict[str, Any]] = {"threads": 1}
    _option_checks: ClassVar[dict[str, Check]] = {}
    #: Removed options, with the one value they may still be given (saved files).
    _retired: ClassVar[dict[str, Any]] = {}

    @classmethod
    def option_checks(cls) -> dict[str, Check]:
        """The check of every option: ``_option_checks`` merged along the class hierarchy
        (a subclass's entry wins), then ``SHARED_CHECKS`` for the remaining names."""
        out: dict[str, Check] = {}
        for klass in reversed(cls.__mro__):
            out.update(klass.__dict__.get("_option_checks", {}))
        return {name: out.get(name, SHARED_CHECKS.get(name)) for name in cls._options
                if name in out or name in SHARED_CHECKS}

    def _check_options(self, options: dict) -> dict:
        for name, kept in self._retired.items():
            if name in options and options.pop(name) != kept:
                raise UnknownOptionError(name, f"{type(self).__name__}: option {name!r} was "
                                         f"removed; the learner always does {name}={kept!r}")
        unknown = set(options) - set(self._options)
        if unknown:
            raise UnknownOptionError(
                sorted(unknown)[0], f"{type(self).__name__}: unknown option(s) "
                f"{sorted(unknown)}; known: {sorted(self._options)}")
        merged = {**self._options, **options}
        checks = self.option_checks()
        return {name: (checks[name](value, name, self.mdp) if name in checks else value)
                for name, value in merged.items()}

    def initial_state(self) -> LearnerState:
        raise NotImplementedError

    def _session(self, batch: ObservedBatch, trajectories: Sequence[Trajectory],
                 state: LearnerState, generator: torch.Generator
                 ) -> tuple[LearnerState, dict[str, Any]]:
        raise NotImplementedError

    # ------------------------------------------------------------ session API
    @property
    def num_sessions(self) -> int:
        return self.state.num_sessions

    @property
    def theta(self) -> torch.Tensor:
        """A copy of the current reward weights ``[K]``."""
        return self.state.theta.detach().clone()

    def validate(self, trajectories: Sequence[Trajectory]) -> ObservedBatch:
        """Check a session's data against the MDP (raises before any state change)."""
        trajectories = trajectory_list(trajectories)
        if not trajectories:
            raise DataValidationError("trajectories", "empty session: a session needs at "
                                      "least one trajectory")
        for n, t in enumerate(trajectories):
            if isinstance(t, (list, tuple)) and t and all(
                    isinstance(x, Trajectory) for x in t):
                raise DataValidationError(
                    f"trajectories[{n}]", "expected a Trajectory, got a list of them: a "
                    "session is one list (simulate returns (noisy, truth): pass noisy)",
                    value=f"{type(t).__name__} of {len(t)}")
            if not isinstance(t, Trajectory):
                raise DataValidationError(f"trajectories[{n}]", "expected a Trajectory",
                                          value=type(t).__name__)
        if self.requires_noisy:
            for n, t in enumerate(trajectories):
                if not isinstance(t, NoisyTrajectory):
                    raise DataValidationError(
                        f"trajectories[{n}]", f"{type(self).__name__} learns from perceived "
                        "demonstrations: expected a NoisyTrajectory (states, actions, "
                        "confidence; the scores may be missing: NoisyTrajectory(states, "
                        "actions)), not a plain Trajectory of true pairs",
                        value=type(t).__name__)
            if self.needs_scores_for and not any(t.has_confidence for t in trajectories):
                warnings.warn(f"{type(self).__name__}: no confidence scores in this session "
                              f"({len(trajectories)} trajectories): {self.needs_scores_for} "
                              "learns nothing from it (rimeo-ml and rimeo-bayes learn P* "
                              "without scores)", NoConfidenceWarning, stacklevel=3)
        return observed_batch(self.mdp, trajectories)

    def session_generator(self, session_index: int) -> torch.Generator:
        """The random stream of session ``i``: a pure function of (seed, i), so that a
        resumed learner draws exactly what an uninterrupted one would."""
        if isinstance(session_index, (bool, np.bool_)) or not isinstance(
                session_index, (int, np.integer)) or session_index < 0:
            raise MDPValidationError("session_index", "expected a non-negative int",
                                     value=session_index)
        return torch.Generator().manual_seed(
            (1_000_003 * self.seed + 7919 * session_index + 1) % 2**64)

    def session(self, trajectories: Sequence[Trajectory]) -> SessionResult:
        """Run one I2RL session on ``trajectories`` and return its result."""
        trajectories = trajectory_list(trajectories)
        batch = self.validate(trajectories)
        t0 = time.perf_counter()
        index = self.num_sessions + 1
        new_state, out = run_with_threads(self.options["threads"], self._session, batch,
                                          trajectories, self.state,
                                          self.session_generator(index))
        seconds = time.perf_counter() - t0
        self.state = replace(new_state, num_sessions=index).detached()
        self.history.append(SessionResult(session=index, seconds=seconds, **_copy(out)))
        return SessionResult(session=index, seconds=seconds, **_copy(out))

    def fit(self, sessions: Sequence[Sequence[Trajectory]]) -> list[SessionResult]:
        """Run one session per element of ``sessions``."""
        if isinstance(sessions, Trajectory) or sessions is None or isinstance(
                sessions, (str, bytes, dict)):
            raise DataValidationError("sessions", "expected a list of sessions (lists of "
                                      "trajectories)", value=type(sessions).__name__)
        return [self.session(s) for s in sessions]

    # ------------------------------------------------------------ state checks
    #: State fields that may differ from the initial state before the first session.
    _calibrated: ClassVar[tuple[str, ...]] = ()

    def check_state(self, state: LearnerState) -> None:
        """Raise :class:`LearnerStateError` unless ``state`` could be a state of this
        learner: its kind, the horizon code consistent with the options, every field's
        own check against the MDP, and a state with no sessions equal to the initial one
        (but for :attr:`_calibrated` fields)."""
        ref = self.initial_state()
        if type(state) is not type(ref):
            raise LearnerStateError(f"a {type(state).__name__}, expected a "
                                    f"{type(ref).__name__}", field="state")
        check_horizon_code(state, self.mdp, self.options.get("horizon"))
        state.check(self.mdp)
        if state.num_sessions == 0:
            mine, initial = state.to_arrays(), ref.to_arrays()
            for name, value in mine.items():
                if not name.startswith(self._calibrated) and not torch.equal(
                        value, initial[name]):
                    raise LearnerStateError(f"num_sessions=0 but state/{name} differs from "
                                            "the initial state", field=f"state/{name}")

    # ------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> None:
        """Write the state atomically as a versioned, checksummed ``.npz``
        (:func:`rimeo_ppl.learners.saving.save`)."""
        saving.save(self, path)

    @classmethod
    def load(cls, path: str | os.PathLike, mdp: TabularMDP, **objects
             ) -> IncrementalLearner:
        """Restore a learner saved by :meth:`save` for the same MDP
        (:func:`rimeo_ppl.learners.saving.load`); ``objects``: option values a file cannot
        hold (e.g. ``obs_model=`` a model instance), each the one saved."""
        return saving.load(cls, path, mdp, objects)
