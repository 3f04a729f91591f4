"""The planning horizon of a learner (option ``horizon``; see :mod:`rimeo_ppl.learners.robust`).

The state keeps a horizon code (:func:`horizon_code`); the reward is fitted in the
planning MDP it names, and the reported policy is its first step for an
infinite-horizon MDP.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from ..data import DataValidationError, ObservedBatch
from ..errors import LearnerOptionError, LearnerStateError, MDPValidationError
from ..mdp import TabularMDP, check_horizon
from .state import LearnerState

__all__ = ["PlanningHorizon", "check_horizon_code", "horizon_code"]


def horizon_code(option) -> int:
    """The state's ``horizon`` for a ``horizon`` option: -1 = the MDP's own, 0 = the
    demonstration length, not fixed yet, ``H > 0`` = that horizon."""
    if not (option is None or (isinstance(option, str) and option == "mdp")
            or (isinstance(option, (int, np.integer)) and not isinstance(option, bool)
                and option > 0)):
        raise LearnerOptionError("horizon", "expected None, 'mdp' or a positive int",
                                 value=option)
    return -1 if option == "mdp" else (0 if option is None else int(option))


def check_horizon_code(state: LearnerState, mdp: TabularMDP, option) -> None:
    """Raise :class:`LearnerStateError` unless ``state.horizon`` fits the ``horizon``
    option, the session count and ``mdp``."""
    code, n, expected = state.horizon, state.num_sessions, horizon_code(option)
    if expected != 0:
        ok = code == expected
    elif n == 0:  # fixed by the first session
        ok = code == 0
    else:
        ok = code == -1 if mdp.horizon is not None else code > 0
    if ok and code > 0:
        try:
            check_horizon(code, num_states=mdp.num_states, num_actions=mdp.num_actions)
        except MDPValidationError:
            ok = False
    if not ok:
        raise LearnerStateError(f"state/horizon={code} does not fit the option "
                                f"horizon={option!r} with num_sessions={n} and this MDP "
                                f"(horizon {mdp.horizon})", field="state/horizon")


class PlanningHorizon:
    """The planning MDP and policies of a learner with ``mdp``, ``state`` and
    ``options["horizon"]``."""

    horizon_code = staticmethod(horizon_code)

    def planning_mdp(self, state: LearnerState | None = None) -> TabularMDP:
        """The MDP in which the reward is fitted: the finite-horizon version of ``mdp`` with
        the demonstration horizon, or ``mdp`` itself (``horizon="mdp"``); see
        :mod:`rimeo_ppl.learners.robust` for why."""
        h = (self.state if state is None else state).horizon
        if h < 0 or (h == 0 and self.mdp.horizon is not None) or h == self.mdp.horizon:
            return self.mdp
        if h == 0:
            raise MDPValidationError("horizon", "not fixed yet: run a session first")
        if h not in self._planning_cache:
            self._planning_cache[h] = self.mdp.with_horizon(h)
        return self._planning_cache[h]

    def planning_policy(self, state: LearnerState | None = None) -> torch.Tensor:
        """The soft-optimal policy of ``state.theta`` in the planning MDP, every step
        (``[H, S, A]`` for a demonstration horizon, ``[S, A]`` for an infinite one)."""
        from ..planning import soft_policy

        state = self.state if state is None else state
        return soft_policy(self.planning_mdp(state), state.theta)

    def policy(self, state: LearnerState | None = None) -> torch.Tensor:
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

    def fix_horizon(self, batch: ObservedBatch, state: LearnerState
                    ) -> tuple[LearnerState, TabularMDP]:
        """The state with the demonstration horizon fixed (on the first session) and the
        planning MDP; raises for trajectories longer than it (before any state change)."""
        if state.horizon == 0:
            L = int(batch.lengths.max())
            if self.mdp.horizon is None:
                check_horizon(L, "trajectories", num_states=self.mdp.num_states,
                              num_actions=self.mdp.num_actions)
            state = replace(state, horizon=-1 if self.mdp.horizon is not None else L)
        mdp = self.planning_mdp(state)
        if mdp.horizon is not None and int(batch.lengths.max()) > mdp.horizon:
            n = int(batch.lengths.argmax())
            raise DataValidationError(
                f"trajectories[{n}]", f"longer than the learner's demonstration horizon "
                f"{mdp.horizon} (fixed by the first session; pass horizon=... to the learner)",
                value=int(batch.lengths[n]))
        return state, mdp
