"""The incremental IRL session API shared by every learner (Defn 3.1, Section 5.1).

A learner holds an MDP and a *state*: a flat dict of tensors (the sufficient statistic
``alpha_{1:i}`` and ``theta^{i}``), whose size does not grow with the number of sessions.
``learner.session(trajectories)`` validates the batch *before* touching the state, computes
a new state, and only then replaces the old one, so a failed call leaves the learner
exactly as it was.  ``save``/``load`` write and read the state atomically in a versioned
``.npz`` (arrays only, no pickle) with a JSON header.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from ..data import DataValidationError, ObservedBatch, Trajectory, atomic_write, observed_batch
from ..mdp import MDPValidationError, TabularMDP

__all__ = ["IncrementalLearner", "LearnerStateError", "SessionResult", "STATE_VERSION"]

#: Version of the saved learner-state format.
STATE_VERSION = 1


class LearnerStateError(ValueError):
    """A saved learner state cannot be used (version, class, MDP mismatch, corrupt file)."""


@dataclass(frozen=True)
class SessionResult:
    """What one session returns.

    Attributes:
        session: 1-based index of the session.
        theta: reward weights ``theta^i`` ``[K]``.
        policy: the soft-optimal policy for ``theta^i`` ``[S, A]`` (``[H, S, A]`` for a
            finite horizon).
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


class IncrementalLearner:
    """Base class: validation, the state swap, timing, save/load.

    Subclasses set ``method`` (the CLI key), implement :meth:`initial_state` and
    :meth:`_session` (a pure function of the old state and the batch returning the new
    state and the result fields), and list their constructor options in ``_options``.
    """

    method: ClassVar[str] = "base"
    requires_noisy: ClassVar[bool] = True

    def __init__(self, mdp: TabularMDP, *, seed: int = 0, **options):
        if not isinstance(mdp, TabularMDP):
            raise MDPValidationError("mdp", "expected a TabularMDP", value=type(mdp).__name__)
        self.mdp = mdp
        self.seed = int(seed)
        self._planning_cache: dict[int, TabularMDP] = {}
        self.options = self._check_options(options)
        self.state: dict[str, torch.Tensor] = self.initial_state()
        self.history: list[SessionResult] = []

    # ------------------------------------------------------------ to override
    _options: ClassVar[dict[str, Any]] = {}

    def _check_options(self, options: dict) -> dict:
        unknown = set(options) - set(self._options)
        if unknown:
            raise TypeError(f"{type(self).__name__}: unknown option(s) {sorted(unknown)}; "
                            f"known: {sorted(self._options)}")
        return {**self._options, **options}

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
        if not (option is None or option == "mdp"
                or (isinstance(option, int) and not isinstance(option, bool) and option > 0)):
            raise MDPValidationError("horizon", "expected None, 'mdp' or a positive int",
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

    def policy(self, state: dict | None = None) -> torch.Tensor:
        """The soft-optimal policy of ``state["theta"]`` in the planning MDP (``[H, S, A]``
        for a demonstration horizon, ``[S, A]`` for an infinite one)."""
        from ..planning import soft_policy

        state = self.state if state is None else state
        return soft_policy(self.planning_mdp(state), state["theta"])

    def fix_horizon(self, batch: ObservedBatch, state: dict) -> TabularMDP:
        """Fix the demonstration horizon on the first session (in ``state``) and return the
        planning MDP; raises for trajectories longer than it (before any state change)."""
        if int(state["horizon"]) == 0:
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
        return self.state["theta"]

    def validate(self, trajectories: Sequence[Trajectory]) -> ObservedBatch:
        """Check a session's data against the MDP (raises before any state change)."""
        if isinstance(trajectories, Trajectory):
            raise DataValidationError("trajectories", "expected a list of trajectories, got "
                                      "one trajectory")
        trajectories = list(trajectories)
        if not trajectories:
            raise DataValidationError("trajectories", "empty session: a session needs at "
                                      "least one trajectory")
        if self.requires_noisy:
            for n, t in enumerate(trajectories):
                if getattr(t, "confidence", None) is None:
                    raise DataValidationError(f"trajectories[{n}]", "expected a "
                                              "NoisyTrajectory with confidence scores",
                                              value=type(t).__name__)
        return observed_batch(self.mdp, trajectories)

    def session_generator(self, session_index: int) -> torch.Generator:
        """The random stream of session ``i``: a pure function of (seed, i), so that a
        resumed learner draws exactly what an uninterrupted one would."""
        return torch.Generator().manual_seed(1_000_003 * self.seed + 7919 * session_index + 1)

    def session(self, trajectories: Sequence[Trajectory]) -> SessionResult:
        """Run one I2RL session on ``trajectories`` and return its result."""
        trajectories = list(trajectories) if not isinstance(trajectories, Trajectory) \
            else trajectories
        batch = self.validate(trajectories)
        t0 = time.perf_counter()
        index = self.num_sessions + 1
        new_state, out = self._session(batch, trajectories, dict(self.state),
                                       self.session_generator(index))
        new_state["num_sessions"] = torch.tensor(index)
        seconds = time.perf_counter() - t0
        result = SessionResult(session=index, seconds=seconds, **out)
        self.state = new_state
        self.history.append(result)
        return result

    def fit(self, sessions: Sequence[Sequence[Trajectory]]) -> list[SessionResult]:
        """Run one session per element of ``sessions``."""
        return [self.session(s) for s in sessions]

    # ------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> None:
        """Write the state atomically (temporary file + rename) as a versioned ``.npz``."""
        path = Path(path)
        header = {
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
        arrays = {f"state/{k}": v.detach().cpu().numpy() for k, v in self.state.items()}
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        atomic_write(path, lambda fh: np.savez(fh, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike, mdp: TabularMDP) -> IncrementalLearner:
        """Restore a learner saved by :meth:`save` for the same MDP.

        Checks the format version, the learner class and that ``mdp`` matches the saved one
        (shapes and fingerprint); raises :class:`LearnerStateError` otherwise.
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                header = json.loads(bytes(z["header"]).decode())
                arrays = {k[len("state/"):]: torch.from_numpy(np.array(z[k]))
                          for k in z.files if k.startswith("state/")}
        except FileNotFoundError as exc:
            raise LearnerStateError(f"{path}: file not found") from exc
        except (OSError, KeyError, ValueError) as exc:
            raise LearnerStateError(f"{path}: not a learner state file ({exc})") from exc
        if header.get("format_version") != STATE_VERSION:
            raise LearnerStateError(f"{path}: format_version {header.get('format_version')} "
                                    f"is not supported (expected {STATE_VERSION})")
        target = cls
        if cls is IncrementalLearner or header["class"] != cls.__name__:
            from . import LEARNER_CLASSES

            if header["class"] not in LEARNER_CLASSES:
                raise LearnerStateError(f"{path}: unknown learner class {header['class']!r}")
            target = LEARNER_CLASSES[header["class"]]
            if cls is not IncrementalLearner and not issubclass(target, cls):
                raise LearnerStateError(f"{path}: holds a {header['class']}, not a "
                                        f"{cls.__name__}")
        saved = header["mdp"]
        now = {"num_states": mdp.num_states, "num_actions": mdp.num_actions,
               "num_reward_features": mdp.num_reward_features,
               "num_obs_features": mdp.num_obs_features}
        for k, v in now.items():
            if saved[k] != v:
                raise LearnerStateError(f"{path}: saved for an MDP with {k}={saved[k]}, "
                                        f"this MDP has {v}")
        if saved["fingerprint"] != mdp.fingerprint():
            raise LearnerStateError(f"{path}: the MDP's fingerprint differs from the saved "
                                    "one (same shapes, different transitions/features)")
        learner = target(mdp, seed=header["seed"], **header["options"])
        missing = set(learner.state) - set(arrays)
        if missing:
            raise LearnerStateError(f"{path}: state arrays missing: {sorted(missing)}")
        for k, v in arrays.items():
            ref = learner.state.get(k)
            if ref is not None and ref.dtype != v.dtype:
                v = v.to(ref.dtype)
            arrays[k] = v
        learner.state = arrays
        return learner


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
