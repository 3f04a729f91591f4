"""Evaluation metrics: LBA, KL of the learned observation model, ILE, EVD, LL trend.

All metrics take plain tensors (policies ``[S, A]``; LBA also ``[H, S, A]``, first steps),
so any learner's output can be scored.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from .data import DataValidationError, observed_batch
from .errors import MDPValidationError
from .mdp import TabularMDP
from .planning import optimal_policy, policy_values
from .validate import (
    as_tensor,
    check_finite,
    check_mdp,
    positive_number,
    probabilities,
    real_scalar,
)

__all__ = [
    "Accuracy",
    "LikelihoodTrend",
    "Misperception",
    "expected_value_difference",
    "first_step_policy",
    "inverse_learning_error",
    "kl_reliability",
    "learned_behavior_accuracy",
    "log_likelihood_trend",
    "misperception",
]


def _policy(x, field: str, S: int, A: int) -> torch.Tensor:
    p = as_tensor(x, field)
    if p.is_sparse:
        p = p.to_dense()
    if p.shape != (S, A):
        raise MDPValidationError(field, f"expected a stationary policy [{S}, {A}]",
                                 value=tuple(p.shape))
    return p


def _state_selection(states, S: int) -> torch.Tensor:
    """State indices (any shape, e.g. ``mask.nonzero()``) or a boolean mask ``[S]``, as a
    long index vector; a typed error for anything else or an empty selection."""
    if torch.is_tensor(states) and states.layout != torch.strided:
        states = states.to_dense()
    is_bool = getattr(states, "dtype", None) in (torch.bool, np.bool_) or (
        isinstance(states, (list, tuple)) and states and all(
            isinstance(x, (bool, np.bool_)) for x in states))
    if is_bool:
        mask = as_tensor(states, "states", torch.float64)
        if tuple(mask.shape) != (S,):
            raise MDPValidationError("states", f"a boolean mask must have shape [{S}]",
                                     value=tuple(mask.shape))
        idx = mask.nonzero().reshape(-1).to(torch.float64)
    else:
        idx = as_tensor(states, "states", torch.float64).reshape(-1)
    if idx.numel() == 0 or not torch.isfinite(idx).all() or (idx != idx.round()).any() or (
            idx < 0).any() or (idx >= S).any():
        raise MDPValidationError("states", f"expected a non-empty selection of state indices "
                                 f"in [0, {S})")
    return idx.to(torch.long)


class Accuracy(float):
    """A learned behavior accuracy: a ``float`` that also says which states it averaged.

    Attributes:
        num_states: how many states were averaged.
        excluded: the absorbing states left out by default (a problem's
            ``absorbing_states``); empty when ``states`` was given or there were none.
    """

    num_states: int
    excluded: tuple[int, ...]

    def __new__(cls, value: float, num_states: int, excluded: Sequence[int] = ()):
        obj = super().__new__(cls, value)
        obj.num_states = int(num_states)
        obj.excluded = tuple(int(s) for s in excluded)
        return obj

    def __reduce__(self):
        return (Accuracy, (float(self), self.num_states, self.excluded))

    @property
    def note(self) -> str:
        """A sentence on the states averaged (for printing beside the value)."""
        text = f"over {self.num_states} states"
        if self.excluded:
            text += f"; {len(self.excluded)} absorbing states excluded {list(self.excluded)}"
        return text

    def __repr__(self) -> str:
        return f"Accuracy({float(self)!r}, {self.note})"


def first_step_policy(x, field: str = "policy") -> torch.Tensor:
    """The first step ``[S, A]`` of a policy ``[S, A]`` or ``[H, S, A]`` (what the
    learners report and LBA compares), detached."""
    p = as_tensor(x, field).detach()
    p = p.to_dense() if p.is_sparse else p
    if p.dim() == 3 and p.shape[0] >= 1:
        p = p[0]
    if p.dim() != 2 or p.numel() == 0:
        raise MDPValidationError(field, "expected a policy [S, A] (stationary) or [H, S, A] "
                                 "(finite horizon)", value=tuple(p.shape))
    return p


def learned_behavior_accuracy(learned_policy, expert_policy, mdp=None, *, states=None,
                              tie_tol: float = 1e-9) -> Accuracy:
    """LBA: the fraction of states where the learned policy's most probable action is the
    expert's action (Section 6).

    Either policy may be ``[S, A]`` (stationary) or ``[H, S, A]`` (finite horizon): the
    first steps are compared (the action chosen in each state at ``t = 0``).  The
    expert's action is its most probable action (lowest index on ties; one-hot for a
    deterministic expert).  Ties in the learned policy (actions within ``tie_tol`` of its
    maximum probability) get fractional credit ``1 / (number tied)`` when the expert's
    action is among them: the expected accuracy under uniform tie-breaking, so a uniform
    (uninformed) policy is not credited with a perfect score.

    Args:
        mdp: a :class:`TabularMDP` (disallowed actions are ignored), or a converted
            problem (:class:`rimeo_ppl.interop.TabularProblem`): its MDP, and its
            ``absorbing_states`` are left out unless ``states`` is given (no action
            matters there).
        states: restrict the average to these states (indices or a boolean ``[S]`` mask).

    Returns:
        an :class:`Accuracy` (a float; ``.num_states`` and ``.excluded`` say what it
        averaged).
    """
    learned = first_step_policy(learned_policy, "learned_policy")
    expert = first_step_policy(expert_policy, "expert_policy")
    if learned.shape != expert.shape:
        raise MDPValidationError("learned_policy", "expected the same [S, A] as "
                                 "expert_policy (first steps)",
                                 value=(tuple(learned.shape), tuple(expert.shape)))
    check_finite(learned, "learned_policy", locate=False)
    check_finite(expert, "expert_policy", locate=False)
    tie_tol = positive_number(tie_tol, "tie_tol", allow_zero=True)
    absorbing = None
    if mdp is not None and not isinstance(mdp, TabularMDP) and callable(
            getattr(mdp, "mdp", None)) and hasattr(mdp, "absorbing_states"):
        absorbing = mdp.absorbing_states
        mdp = mdp.mdp()
    if mdp is not None:
        check_mdp(mdp)
        if tuple(learned.shape) != (mdp.num_states, mdp.num_actions):
            raise MDPValidationError("learned_policy", f"expected [{mdp.num_states}, "
                                     f"{mdp.num_actions}] for this MDP",
                                     value=tuple(learned.shape))
        learned = learned.masked_fill(~mdp.allowed, float("-inf"))
        expert = expert.masked_fill(~mdp.allowed, float("-inf"))
    expert_action = expert.argmax(-1)
    best = learned.max(-1, keepdim=True).values
    tied = learned >= best - tie_tol
    credit = tied.gather(-1, expert_action[:, None]).squeeze(-1).to(torch.float64)
    credit = credit / tied.sum(-1)
    excluded: list[int] = []
    if states is not None:
        credit = credit[_state_selection(states, credit.numel())]
    elif absorbing is not None and bool(absorbing.any()) and not bool(absorbing.all()):
        excluded = absorbing.nonzero().reshape(-1).tolist()
        credit = credit[~absorbing]
    return Accuracy(float(credit.mean()), credit.numel(), excluded)


def kl_reliability(p_true, p_est, eps: float = 1e-6) -> float:
    """``KL(P || P*) = sum_j KL(Bern(p_j) || Bern(p*_j))`` over observation features.

    ``0 log 0 = 0``; the estimate is clipped to ``[eps, 1 - eps]`` so that a feature the
    truth says is noiseless (``p_j = 1``) and the estimate puts at exactly 1 contributes 0,
    while an estimate of exactly 0 or 1 against a noisy truth stays finite (about
    ``-log eps`` per feature).  This is the metric of Fig. 3 (left) and Fig. 4 (middle).
    """
    eps = real_scalar(eps, "eps")
    if not 0 < eps < 0.5:
        raise MDPValidationError("eps", "must lie in (0, 0.5)", value=eps)
    q = probabilities(p_est, "p_est").clamp(eps, 1 - eps)
    p = probabilities(p_true, "p_true")
    if p.shape != q.shape:
        raise MDPValidationError("p_est", f"expected shape {tuple(p.shape)}",
                                 value=tuple(q.shape))
    t1 = torch.where(p > 0, p * (p.clamp_min(1e-300).log() - q.log()), 0.0)
    t0 = torch.where(p < 1, (1 - p) * ((1 - p).clamp_min(1e-300).log() - (1 - q).log()), 0.0)
    return float((t1 + t0).sum(-1))


def _evaluation_inputs(mdp: TabularMDP, true_theta, learned_policy, expert_policy):
    """The true reward ``[S, A]``, the expert's policy (optimal for ``true_theta`` unless
    given) and the learned one, both stationary ``[S, A]``."""
    check_mdp(mdp)
    S, A = mdp.num_states, mdp.num_actions
    r = mdp.rewards(mdp.check_theta(as_tensor(true_theta, "true_theta"))).detach()
    expert = (optimal_policy(mdp, true_theta) if expert_policy is None
              else _policy(expert_policy, "expert_policy", S, A))
    return r, expert, _policy(learned_policy, "learned_policy", S, A)


def inverse_learning_error(mdp: TabularMDP, true_theta, learned_policy,
                           expert_policy=None) -> float:
    """ILE ``= ||V^{pi*} - V^{pi_L}||_1 / ||V^{pi*}||_1`` under the true reward.

    ``pi*`` is the expert's optimal policy (computed from ``true_theta`` unless given);
    ``pi_L`` is the learned policy as given (stochastic policies are evaluated as such).
    """
    r, expert, learned = _evaluation_inputs(mdp, true_theta, learned_policy, expert_policy)
    v_star = policy_values(mdp, expert, r)
    v_l = policy_values(mdp, learned, r)
    return float((v_star - v_l).abs().sum() / v_star.abs().sum().clamp_min(1e-300))


def expected_value_difference(mdp: TabularMDP, true_theta, learned_policy,
                              expert_policy=None) -> float:
    """EVD ``= E_{p0}[V^{pi*}] - E_{p0}[V^{pi_L}]`` under the true reward (>= 0 for the
    optimal expert)."""
    r, expert, learned = _evaluation_inputs(mdp, true_theta, learned_policy, expert_policy)
    return float(mdp.initial @ (policy_values(mdp, expert, r) - policy_values(mdp, learned, r)))


@dataclass(frozen=True)
class LikelihoodTrend:
    """The session log-likelihood sequence and its increments (Lemma 1).

    Lemma 1 says the demonstration log-likelihood rises from session to session once the
    cumulative data dominates a session's (``|Xi_{1:i-1}| >> |Xi_i|``).
    ``monotone_from`` is the first session from which every increment is
    ``>= -tol`` (``None`` if never).
    """

    values: tuple[float, ...]
    increments: tuple[float, ...]
    monotone_from: int | None


def log_likelihood_trend(values: Sequence[float], tol: float = 1e-9) -> LikelihoodTrend:
    """The :class:`LikelihoodTrend` of a sequence of finite session log-likelihoods."""
    tol = positive_number(tol, "tol", allow_zero=True)
    if isinstance(values, (str, bytes)) or values is None:
        raise MDPValidationError("values", "expected a sequence of numbers",
                                 value=type(values).__name__)
    try:
        vals = tuple(real_scalar(v, "values") for v in values)
    except TypeError as exc:
        raise MDPValidationError("values", "expected a sequence of numbers",
                                 value=type(values).__name__) from exc
    if not all(math.isfinite(v) for v in vals):
        raise MDPValidationError("values", "must be finite", value=vals)
    inc = tuple(b - a for a, b in zip(vals[:-1], vals[1:]))
    start = None
    for i in range(len(inc), -1, -1):
        if all(d >= -tol for d in inc[i:]):
            start = i
        else:
            break
    return LikelihoodTrend(vals, inc, start)


@dataclass(frozen=True)
class Misperception:
    """How far perceived demonstrations are from the truth (:func:`misperception`).

    Attributes:
        steps: number of steps compared.
        wrong_steps: fraction of steps whose perceived pair differs from the true one.
        wrong_features: fraction of observation features ``psi_j`` that differ, over all
            steps and features.
        per_feature: ``[M]`` fraction of steps on which feature ``j`` differs.
        feature_names: the MDP's observation feature names.
    """

    steps: int
    wrong_steps: float
    wrong_features: float
    per_feature: torch.Tensor
    feature_names: tuple[str, ...]

    def __str__(self) -> str:
        return (f"{self.wrong_steps:.1%} of {self.steps} steps misperceived, "
                f"{self.wrong_features:.1%} of observation features wrong")


def misperception(mdp: TabularMDP, noisy: Sequence, truth: Sequence) -> Misperception:
    """Compare perceived trajectories with the true ones, step by step: the fraction of
    misperceived steps and of wrong observation features (``psi`` of the perceived pair
    against ``psi`` of the true pair).  ``noisy[n]`` and ``truth[n]`` must have the same
    length; the MDP needs observation features."""
    check_mdp(mdp)
    if mdp.obs_features is None:
        raise MDPValidationError("mdp", "has no observation features (obs_features)")
    if len(noisy) != len(truth):
        raise DataValidationError("noisy", f"expected {len(truth)} trajectories, one per "
                                  "true trajectory", value=len(noisy))
    o = observed_batch(mdp, noisy, field="noisy")
    g = observed_batch(mdp, truth, field="truth")
    if not torch.equal(o.lengths, g.lengths):
        n = int((o.lengths != g.lengths).nonzero()[0, 0])
        raise DataValidationError(f"noisy[{n}]", f"expected {int(g.lengths[n])} steps like "
                                  f"truth[{n}]", value=int(o.lengths[n]))
    po, pg = o.pairs[o.mask], g.pairs[g.mask]
    psi = mdp.obs_features[mdp.valid_pairs[:, 0], mdp.valid_pairs[:, 1]]  # [P, M]
    diff = (psi[po] != psi[pg]).to(torch.float64)  # [steps, M]
    steps = int(po.numel())
    if steps == 0:
        raise DataValidationError("truth", "no steps to compare")
    return Misperception(steps, float((po != pg).to(torch.float64).mean()),
                         float(diff.mean()), diff.mean(0),
                         tuple(mdp.obs_feature_names))
