"""The incremental IRL session API shared by every learner (Defn 3.1, Section 5.1).

A learner holds an MDP and a *state*: a flat dict of tensors (the sufficient statistic
``alpha_{1:i}`` and ``theta^{i}``), whose size does not grow with the number of sessions.
``learner.session(trajectories)`` validates the batch *before* touching the state, computes
a new state, and only then replaces the old one, so a failed call leaves the learner
exactly as it was; the returned :class:`SessionResult` holds copies, so changing it never
changes the learner.  Options are checked when the learner is built
(:mod:`rimeo_ppl.learners.options`).  ``save``/``load`` write and read the state
atomically in a versioned ``.npz`` (arrays only, no pickle) with a JSON header and a
checksum; ``load`` checks every array against the learner's own initial state and raises
:class:`LearnerStateError` for anything it cannot trust (docs/errors.md).
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import torch

from ..data import (
    DataValidationError,
    NoisyTrajectory,
    ObservedBatch,
    Trajectory,
    _as_path,
    _digest,
    atomic_write,
    observed_batch,
    read_npz,
    trajectory_list,
)
from ..errors import (
    CorruptFileError,
    LearnerOptionError,
    LearnerStateError,
    MDPValidationError,
    NoConfidenceWarning,
    UnknownOptionError,
)
from ..mdp import TabularMDP, check_horizon, mdp_type_error
from ..threads import run_with_threads
from .options import SHARED_CHECKS, Check, check_seed

__all__ = ["IncrementalLearner", "LearnerStateError", "STATE_RULES", "STATE_TABLES",
           "SessionResult", "STATE_VERSION"]

#: Version of the saved learner-state format (2 adds the state checksum; 1 is still read).
STATE_VERSION = 2
_READABLE_VERSIONS = (1, 2)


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


#: Rules for the values of state arrays, by name (shared by the learners that use the
#: name): ``"count"`` a non-negative integer scalar, ``"nonneg"`` non-negative, ``"positive"``
#: positive, ``"unit"`` in [0, 1].  Every float array must also be finite.
STATE_RULES: dict[str, str] = {
    "num_sessions": "count",
    "num_trajectories": "count",
    "reliability": "unit",
    "conf_sums": "nonneg",
    "conf_counts": "nonneg",
    "constraint_counts": "nonneg",
    "constraint_conf_sums": "nonneg",
    "freq_activations": "nonneg",
    "freq_steps": "nonneg",
    "freq_session_frequencies": "nonneg",
    "freq_trajectories": "nonneg",
    "beta_alpha": "positive",
    "beta_beta": "positive",
    "counts": "nonneg",
    "em_agree": "nonneg",
    "em_disagree": "nonneg",
    "conf_square": "nonneg",
    "conf_steps": "nonneg",
    "scale": "nonneg",
    "labelled_steps": "nonneg",
}


#: Sparse tables in the state: arrays whose first dimension grows with the data (at most
#: ``bound(mdp)`` rows), which must all have the same number of rows; the ``keys`` array
#: holds strictly increasing integers in ``[0, bound)``.
STATE_TABLES: dict[str, dict[str, Any]] = {
    "constraint": {"arrays": ("constraint_keys", "constraint_counts", "constraint_conf_sums"),
                   "keys": "constraint_keys", "bound": lambda mdp: mdp.num_pairs ** 2},
}


class IncrementalLearner:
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
        if not isinstance(mdp, TabularMDP):
            raise mdp_type_error(mdp)
        self.mdp = mdp
        self.seed = check_seed(seed)
        self._planning_cache: dict[int, TabularMDP] = {}
        self.options = self._check_options(options)
        self.state: dict[str, torch.Tensor] = self.initial_state()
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

    def initial_state(self) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def _session(self, batch: ObservedBatch, trajectories: Sequence[Trajectory],
                 state: dict[str, torch.Tensor], generator: torch.Generator
                 ) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        raise NotImplementedError

    # ------------------------------------------------------------ planning horizon
    @staticmethod
    def horizon_code(option) -> int:
        """The state's ``horizon`` entry for a ``horizon`` option: -1 = the MDP's own,
        0 = the demonstration length, not fixed yet, ``H > 0`` = that horizon."""
        if not (option is None or (isinstance(option, str) and option == "mdp")
                or (isinstance(option, (int, np.integer)) and not isinstance(option, bool)
                    and option > 0)):
            raise LearnerOptionError("horizon", "expected None, 'mdp' or a positive int",
                                     value=option)
        return -1 if option == "mdp" else (0 if option is None else int(option))

    def planning_mdp(self, state: dict | None = None) -> TabularMDP:
        """The MDP in which the reward is fitted: the finite-horizon version of ``mdp`` with
        the demonstration horizon, or ``mdp`` itself (``horizon="mdp"``); see
        :mod:`rimeo_ppl.learners.robust` for why."""
        h = int((self.state if state is None else state)["horizon"])
        if h < 0 or (h == 0 and self.mdp.horizon is not None) or h == self.mdp.horizon:
            return self.mdp
        if h == 0:
            raise MDPValidationError("horizon", "not fixed yet: run a session first")
        if h not in self._planning_cache:
            self._planning_cache[h] = self.mdp.with_horizon(h)
        return self._planning_cache[h]

    def planning_policy(self, state: dict | None = None) -> torch.Tensor:
        """The soft-optimal policy of ``state["theta"]`` in the planning MDP, every step
        (``[H, S, A]`` for a demonstration horizon, ``[S, A]`` for an infinite one)."""
        from ..planning import soft_policy

        state = self.state if state is None else state
        return soft_policy(self.planning_mdp(state), state["theta"])

    def policy(self, state: dict | None = None) -> torch.Tensor:
        """The learned policy, shaped as the learner's MDP: ``[S, A]`` when ``mdp.horizon``
        is None (the first step of the planning policy), else ``[H, S, A]`` (the same
        rule as :attr:`SessionResult.policy`; see :meth:`planning_policy`)."""
        return self.reported_policy(self.planning_policy(state))

    def reported_policy(self, policy: torch.Tensor) -> torch.Tensor:
        """``policy`` in the reported shape: its first step ``[S, A]`` for an
        infinite-horizon MDP, all of it for a finite one."""
        if self.mdp.horizon is None and policy.dim() == 3:
            return policy[0]
        return policy

    def fix_horizon(self, batch: ObservedBatch, state: dict) -> TabularMDP:
        """Fix the demonstration horizon on the first session (in ``state``) and return the
        planning MDP; raises for trajectories longer than it (before any state change)."""
        if int(state["horizon"]) == 0:
            L = int(batch.lengths.max())
            if self.mdp.horizon is None:
                check_horizon(L, "trajectories", num_states=self.mdp.num_states,
                              num_actions=self.mdp.num_actions)
            state["horizon"] = (torch.tensor(-1) if self.mdp.horizon is not None
                                else batch.lengths.max().clone())
        mdp = self.planning_mdp(state)
        if mdp.horizon is not None and int(batch.lengths.max()) > mdp.horizon:
            n = int(batch.lengths.argmax())
            raise DataValidationError(
                f"trajectories[{n}]", f"longer than the learner's demonstration horizon "
                f"{mdp.horizon} (fixed by the first session; pass horizon=... to the learner)",
                value=int(batch.lengths[n]))
        return mdp

    # ------------------------------------------------------------ session API
    @property
    def num_sessions(self) -> int:
        return int(self.state["num_sessions"])

    @property
    def theta(self) -> torch.Tensor:
        """A copy of the current reward weights ``[K]``."""
        return self.state["theta"].detach().clone()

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
                                          trajectories, dict(self.state),
                                          self.session_generator(index))
        new_state["num_sessions"] = torch.tensor(index)
        seconds = time.perf_counter() - t0
        new_state = {k: v.detach().clone() for k, v in new_state.items()}
        self.state = new_state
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
    def expected_state_shape(self, name: str, state: dict[str, torch.Tensor],
                             initial: torch.Tensor) -> tuple[int, ...]:
        """The shape ``state[name]`` must have (default: that of the initial state, or a
        row count of its own for the sparse tables of ``STATE_TABLES``); learners whose
        state shape is fixed by the first session override this."""
        for table in STATE_TABLES.values():
            if name in table["arrays"]:
                first = state.get(table["arrays"][0])
                rows = first.shape[0] if torch.is_tensor(first) and first.dim() else 0
                return (rows, *initial.shape[1:])
        return tuple(initial.shape)

    def _check_tables(self, state: dict[str, torch.Tensor]) -> None:
        for table in STATE_TABLES.values():
            key = table["keys"]
            if key not in state:
                continue
            keys, bound = state[key], int(table["bound"](self.mdp))
            where = f"state/{key}"
            if keys.shape[0] > bound or (keys.numel() and (
                    int(keys.min()) < 0 or int(keys.max()) >= bound
                    or bool((keys[1:] <= keys[:-1]).any()))):
                raise LearnerStateError(f"{where}: expected at most {bound} strictly "
                                        f"increasing keys in [0, {bound})", field=where)

    def check_state(self, state: dict[str, Any]) -> None:
        """Raise :class:`LearnerStateError` unless ``state`` could be a state of this
        learner: the names, dtypes and shapes of :meth:`initial_state`, finite values,
        the value rules of ``STATE_RULES``, session counts, the horizon entry consistent
        with the options, and a state with no sessions equal to the initial one."""
        ref = self.initial_state()
        missing, extra = sorted(set(ref) - set(state)), sorted(set(state) - set(ref))
        if missing or extra:
            raise LearnerStateError(f"state arrays missing {missing}, unexpected {extra}",
                                    field="state")
        for name in ("horizon", "num_sessions", "num_trajectories"):
            if name in ref:
                self._check_array(name, state[name], ref[name], tuple(ref[name].shape))
        self._check_horizon_entry(state)
        for name, value in state.items():
            self._check_array(name, value, ref[name],
                              self.expected_state_shape(name, state, ref[name]))
        self._check_tables(state)
        n_sess = int(state["num_sessions"]) if "num_sessions" in state else None
        if n_sess is not None and "num_trajectories" in state and \
                int(state["num_trajectories"]) < n_sess:
            raise LearnerStateError(f"num_trajectories={int(state['num_trajectories'])} is "
                                    f"less than num_sessions={n_sess}",
                                    field="state/num_trajectories")
        if n_sess == 0:
            for name, value in state.items():
                if not torch.equal(value, ref[name]):
                    raise LearnerStateError(f"num_sessions=0 but state/{name} differs from "
                                            "the initial state", field=f"state/{name}")

    def _check_array(self, name: str, value: Any, ref: torch.Tensor,
                     shape: tuple[int, ...]) -> None:
        where = f"state/{name}"
        if not torch.is_tensor(value):
            raise LearnerStateError(f"{where}: expected a tensor", field=where)
        if value.dtype != ref.dtype:
            raise LearnerStateError(f"{where}: dtype {value.dtype}, expected {ref.dtype}",
                                    field=where)
        if tuple(value.shape) != tuple(shape):
            raise LearnerStateError(f"{where}: shape {tuple(value.shape)}, expected "
                                    f"{tuple(shape)}", field=where)
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise LearnerStateError(f"{where}: values must be finite", field=where)
        rule = STATE_RULES.get(name)
        bad = None
        if rule == "count":
            bad = value < 0
        elif rule == "nonneg":
            bad = value < 0
        elif rule == "positive":
            bad = value <= 0
        elif rule == "unit":
            bad = (value < 0) | (value > 1)
        if bad is not None and bool(bad.any()):
            desc = {"count": "a non-negative count", "nonneg": "non-negative",
                    "positive": "positive", "unit": "in [0, 1]"}[rule]
            v = value[bad][0].item() if value.dim() else value.item()
            raise LearnerStateError(f"{where}: values must be {desc} (got {v!r})",
                                    field=where)

    def _check_horizon_entry(self, state: dict[str, torch.Tensor]) -> None:
        if "horizon" not in state:
            return
        code, n = int(state["horizon"]), int(state.get("num_sessions", torch.tensor(1)))
        opt = self.options.get("horizon")
        expected = self.horizon_code(opt)
        if expected == 0:  # fixed by the first session
            if n == 0:
                ok = code == 0
            elif self.mdp.horizon is not None:
                ok = code == -1
            else:
                ok = code > 0
        else:
            ok = code == expected
        if ok and code > 0:
            try:
                check_horizon(code, num_states=self.mdp.num_states,
                              num_actions=self.mdp.num_actions)
            except MDPValidationError:
                ok = False
        if not ok:
            raise LearnerStateError(f"state/horizon={code} does not fit the option "
                                    f"horizon={opt!r} with num_sessions={n} and this MDP "
                                    f"(horizon {self.mdp.horizon})", field="state/horizon")

    # ------------------------------------------------------------ persistence
    def _header(self) -> dict:
        return {
            "format_version": STATE_VERSION,
            "class": type(self).__name__,
            "method": self.method,
            "seed": self.seed,
            "options": _jsonable(self.options),
            "mdp": {"num_states": self.mdp.num_states, "num_actions": self.mdp.num_actions,
                    "num_reward_features": self.mdp.num_reward_features,
                    "num_obs_features": self.mdp.num_obs_features,
                    "fingerprint": self.mdp.fingerprint()},
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write the state atomically (:func:`rimeo_ppl.data.atomic_write`) as a versioned
        ``.npz``: the state arrays and a JSON header with their checksum."""
        path = _as_path(path)
        arrays = {f"state/{k}": v.detach().cpu().numpy() for k, v in self.state.items()}
        header = self._header()
        header["state_sha256"] = _digest(sorted(arrays.items()))
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        atomic_write(path, lambda fh: np.savez(fh, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike, mdp: TabularMDP, **objects
             ) -> IncrementalLearner:
        """Restore a learner saved by :meth:`save` for the same MDP.

        ``objects``: option values a file cannot hold (e.g. ``obs_model=`` a model
        instance); each must be the one saved (the learner's saved description of it).

        Checks the file (a readable ``.npz`` without pickle, with a well-formed header),
        the format version, the learner class, that ``mdp`` matches the saved one (shapes
        and fingerprint), the saved options (as at construction), the checksum, and every
        state array against the learner's own initial state (:meth:`check_state`).
        Raises :class:`LearnerStateError` naming what is wrong (``MDPValidationError``
        for a bad ``mdp`` or ``path`` argument); never returns a partial learner.
        """
        if not isinstance(mdp, TabularMDP):
            raise mdp_type_error(mdp)
        path = _as_path(path)

        def fail(message: str, where: str = "file") -> LearnerStateError:
            return LearnerStateError(f"{path}: {message}", path=path, field=where)

        if not path.exists():
            raise fail("file not found")
        if not path.is_file():
            raise fail("not a regular file")
        try:
            raw = read_npz(path)
        except FileNotFoundError as exc:  # removed meanwhile
            raise fail("file not found") from exc
        except CorruptFileError as exc:
            raise fail(f"not a learner state file or corrupt ({exc})") from None
        except OSError as exc:
            raise fail(f"cannot read ({exc})") from exc
        header = _parse_header(raw, fail)
        target = _resolve_class(cls, header["class"], fail)
        if header["method"] != target.method:
            raise fail(f"header method {header['method']!r} does not match class "
                       f"{header['class']} ({target.method!r})", "header.method")
        saved = header["mdp"]
        now = {"num_states": mdp.num_states, "num_actions": mdp.num_actions,
               "num_reward_features": mdp.num_reward_features,
               "num_obs_features": mdp.num_obs_features}
        for k, v in now.items():
            if saved[k] != v:
                raise fail(f"saved for an MDP with {k}={saved[k]}, this MDP has {v}",
                           f"header.mdp.{k}")
        if saved["fingerprint"] != mdp.fingerprint():
            raise fail("the MDP's fingerprint differs from the saved one (same shapes, "
                       "different transitions/features)", "header.mdp.fingerprint")
        for key in objects:
            if key not in header["options"]:
                raise MDPValidationError(key, f"not an option of the saved {target.__name__}")
        try:
            learner = target(mdp, seed=header["seed"], **{**header["options"], **objects})
        except (MDPValidationError, TypeError, ValueError) as exc:
            raise fail(f"the saved options or seed are not valid for {target.__name__} "
                       f"({exc})", "header.options") from exc
        given = _jsonable(learner.options)
        for key in objects:
            if given[key] != header["options"][key]:
                raise fail(f"the given {key} differs from the saved one", f"header.options.{key}")
        others = sorted(k for k in raw if k != "header" and not k.startswith("state/"))
        if others:
            raise fail(f"unexpected arrays {others}", "state")
        arrays = {k: v for k, v in raw.items() if k.startswith("state/")}
        if header["format_version"] >= 2 and header.get("state_sha256") != _digest(
                sorted(arrays.items())):
            raise fail("state checksum mismatch: the file is corrupt or was edited",
                       "header.state_sha256")
        state = {}
        for k, v in arrays.items():
            if v.dtype.kind not in "biuf" or v.dtype.byteorder not in "=|":
                raise fail(f"{k}: unsupported dtype {v.dtype}", k)
            state[k[len("state/"):]] = torch.from_numpy(v)
        try:
            learner.check_state(state)
        except LearnerStateError as exc:
            raise LearnerStateError(f"{path}: {exc}", path=path, field=exc.field) from None
        learner.state = state
        return learner


def _parse_header(raw: dict[str, np.ndarray], fail) -> dict:
    """The JSON header of a state file, checked for the keys and types ``load`` uses."""
    if "header" not in raw:
        raise fail("not a learner state file (no header)", "header")
    h = raw["header"]
    if h.dtype != np.uint8 or h.ndim != 1:
        raise fail("malformed header array", "header")
    try:
        header = json.loads(h.tobytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError, RecursionError):
        raise fail("the header is not valid JSON", "header") from None
    if not isinstance(header, dict):
        raise fail("the header is not a JSON object", "header")
    version = header.get("format_version")
    if type(version) is not int or version not in _READABLE_VERSIONS:
        raise fail(f"format_version {version!r} is not supported (this version reads "
                   f"{', '.join(map(str, _READABLE_VERSIONS))})", "header.format_version")
    types = {"class": str, "method": str, "seed": int, "options": dict, "mdp": dict}
    for key, typ in types.items():
        if key not in header:
            raise fail(f"the header has no {key!r}", f"header.{key}")
        if type(header[key]) is not typ:
            raise fail(f"header {key!r} must be a {typ.__name__}, got "
                       f"{type(header[key]).__name__}", f"header.{key}")
    for key in ("num_states", "num_actions", "num_reward_features", "num_obs_features"):
        if type(header["mdp"].get(key)) is not int:
            raise fail(f"header mdp.{key} must be an int", f"header.mdp.{key}")
    if type(header["mdp"].get("fingerprint")) is not str:
        raise fail("header mdp.fingerprint must be a string", "header.mdp.fingerprint")
    if version >= 2 and type(header.get("state_sha256")) is not str:
        raise fail("the header has no state checksum", "header.state_sha256")
    return header


def _resolve_class(cls, name: str, fail):
    from . import LEARNER_CLASSES

    if cls is not IncrementalLearner and name == cls.__name__:
        return cls
    if name not in LEARNER_CLASSES:
        raise fail(f"unknown learner class {name!r}", "header.class")
    target = LEARNER_CLASSES[name]
    if cls is not IncrementalLearner and not issubclass(target, cls):
        raise fail(f"holds a {name}, not a {cls.__name__}", "header.class")
    return target


def _jsonable(options: dict) -> dict:
    out = {}
    for k, v in options.items():
        if torch.is_tensor(v):
            v = v.tolist()
        elif isinstance(v, np.ndarray):
            v = v.tolist()
        json.dumps(v)  # raises for options that cannot be saved
        out[k] = v
    return out

