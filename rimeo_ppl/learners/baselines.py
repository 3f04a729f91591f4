"""Baselines of Section 6 with the RIMEO session API: MLIRL, AIRL, I2RL, the robust oracle.

Every baseline is an :class:`~rimeo_ppl.learners.base.IncrementalLearner` (same
``session`` / ``save`` / ``load``; the state is a flat dict of plain tensors whose size is
fixed by the MDP after the first session) and accepts the experiments' noisy trajectories
(``NoisyTrajectory``) as well as plain ones; confidence scores are ignored.

* :class:`MLIRL` (Babes-Vroman et al., ICML 2011): maximum likelihood of the observed
  actions under the Boltzmann (soft-optimal) policy, by autograd through
  :func:`rimeo_ppl.planning.soft_bellman`.  As in the paper's comparison it is run in
  batch mode on the accumulated data: the state keeps the accumulated observed
  ``(t, s, a)`` count table ``[H, S, A]`` and each session refits from the previous
  ``theta``.
* :class:`AIRL` (Fu, Luo & Levine, ICLR 2018), tabular: discriminator
  ``D = exp f / (exp f + pi)``, ``f(s, a, s') = g(s, a) + gamma h(s') - h(s)``, ``g`` linear
  in the reward features (``theta``), ``h`` a table ``[S]``; the generator is the exact
  soft-optimal policy of ``g``.  Incremental by carrying ``(theta, h)``; each session
  trains on the current session's transitions only.
* :class:`I2RL` (Arora et al.): incremental MaxEnt IRL on the *empirical* feature
  expectations (the Eq. 10 blend), observations taken as ground truth: the noise-blind
  lower bound.  No observation model (``reliability`` is ``None``).
* :class:`RobustI2RL` (Shahryari & Doshi's robust IRL with the *known* observation model,
  made incremental like RIMEO): the oracle, meant as the upper bound.  The pipeline of
  :class:`~rimeo_ppl.learners.robust.RobustIncrementalLearner` with the observation step
  replaced by the given, fixed model.  (On onion-sim at noise 0.3 it is not above I2RL:
  the noise-blind learner is already near the expert there, and the Eq. 9 posterior
  under a poor early ``theta`` carries its own bias into the Eq. 10 average.)

Planning horizon.  All four use the convention of :mod:`rimeo_ppl.learners.robust`
(option ``horizon``): by default the finite-horizon version of the MDP with ``H`` = the
demonstration length, fixed by the first session, and the reported policy is its
first-step policy ``[S, A]``; ``horizon="mdp"`` plans in the MDP's own (infinite) horizon.

Log-likelihood.  The noise-blind baselines report the mean over the session's
trajectories of the *action* log-likelihood ``sum_t log pi_t(a_t | s_t; theta^i)`` of the
observed pairs (the MLIRL objective; the dynamics and start terms do not depend on
``theta``, and noisy observations may contain transitions the dynamics rule out).  The
oracle reports Lemma 1's ``log P(xi_o | theta^i, O)`` like RIMEO.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any, ClassVar

import torch

from ..data import DataValidationError, ObservedBatch, Trajectory
from ..errors import LearnerOptionError
from ..irl import maxent_irl, mlirl_fit, mlirl_log_likelihood
from ..mdp import MDPValidationError, TabularMDP, as_tensor, mdp_type_error
from ..models.observation import FeatureNoise, KnownObservation, ObservationModel
from ..planning import discounted_feature_counts, soft_bellman
from . import options as opt
from .base import IncrementalLearner
from .robust import RobustIncrementalLearner
from .state import AIRLState, I2RLState, MLIRLState, count_rows

__all__ = [
    "AIRL",
    "I2RL",
    "MLIRL",
    "KnownObservationMixin",
    "RobustI2RL",
    "airl_discriminator_loss",
    "observed_step_counts",
]


# ---------------------------------------------------------------- shared helpers
def _steps(mdp: TabularMDP, batch: ObservedBatch):
    """Observed states and actions ``[N, T]`` of a validated batch (0 where padded)."""
    sa = mdp.valid_pairs[batch.pairs]
    return sa[..., 0], sa[..., 1]


def observed_step_counts(mdp: TabularMDP, batch: ObservedBatch, horizon: int) -> torch.Tensor:
    """Counts ``C[t, s, a]`` of the observed pairs at each time step, ``[horizon, S, A]``.

    ``horizon=1`` pools all time steps (for a stationary policy).
    """
    _check_batch(mdp, batch)
    if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
        raise MDPValidationError("horizon", "expected a positive int", value=horizon)
    S, A = mdp.num_states, mdp.num_actions
    s, a = _steps(mdp, batch)
    T = batch.max_length
    if horizon != 1 and T > horizon:
        raise MDPValidationError("horizon", f"shorter than the batch's trajectories ({T})",
                                 value=horizon)
    t = torch.arange(T).expand_as(s)
    if horizon == 1:
        t = torch.zeros_like(t)
    m = batch.mask
    flat = (t[m] * S + s[m]) * A + a[m]
    return torch.zeros(horizon * S * A, dtype=mdp.dtype).index_add_(
        0, flat, torch.ones(flat.shape[0], dtype=mdp.dtype)).reshape(horizon, S, A)


def _check_batch(mdp: TabularMDP, batch) -> None:
    if not isinstance(mdp, TabularMDP):
        raise mdp_type_error(mdp)
    if not isinstance(batch, ObservedBatch):
        raise MDPValidationError("batch", "expected an ObservedBatch (from observed_batch)",
                                 value=type(batch).__name__)
    if batch.num_trajectories and int(batch.pairs.max()) >= mdp.num_pairs:
        raise MDPValidationError("batch", "pair indices beyond this MDP's valid pairs")


def _time_indexed(log_policy: torch.Tensor) -> torch.Tensor:
    return log_policy.unsqueeze(0) if log_policy.dim() == 2 else log_policy


def _action_log_likelihood(mdp: TabularMDP, log_policy: torch.Tensor,
                           batch: ObservedBatch) -> torch.Tensor:
    """``sum_t log pi_t(a_t | s_t)`` per trajectory ``[N]`` (stationary: ``pi_t = pi``)."""
    lp = _time_indexed(log_policy)
    s, a = _steps(mdp, batch)
    t = torch.arange(batch.max_length).expand_as(s)
    if lp.shape[0] == 1:
        t = torch.zeros_like(t)
    else:
        t = t.clamp_max(lp.shape[0] - 1)
    vals = lp[t, s, a]
    return torch.where(batch.mask, vals, torch.zeros_like(vals)).sum(-1)


class _NoiseBlindLearner(IncrementalLearner):
    """Shared parts of the baselines that take observations as ground truth."""

    requires_noisy: ClassVar[bool] = False
    _options: ClassVar[dict[str, Any]] = {**IncrementalLearner._options, "horizon": None}
    _option_checks: ClassVar[dict[str, opt.Check]] = {"horizon": opt.horizon_option()}

    def _base_state(self) -> dict:
        return {"horizon": self.horizon_code(self.options["horizon"]),
                "theta": torch.zeros(self.mdp.num_reward_features, dtype=self.mdp.dtype)}

    def _result(self, mdp: TabularMDP, theta: torch.Tensor, batch: ObservedBatch,
                diagnostics: dict, log_policy: torch.Tensor | None = None) -> dict:
        sol = None
        if log_policy is None:
            sol = soft_bellman(mdp, theta)
            log_policy = sol.log_policy
        log_policy = log_policy.detach()
        policy = log_policy.exp()
        ll = _action_log_likelihood(mdp, log_policy, batch)
        return {"theta": theta, "policy": self.reported_policy(policy),
                "reliability": None, "log_likelihood": float(ll.mean()),
                "diagnostics": diagnostics}


# ---------------------------------------------------------------- I2RL
class I2RL(_NoiseBlindLearner):
    """Incremental MaxEnt IRL on the observed trajectories (noise-blind lower bound).

    Session ``i``: the empirical discounted feature counts of the observed pairs (taken as
    ground truth, Section 3) on the planning MDP's scale, blended into the cumulative
    expectations by Eq. 10 (weights = trajectory counts), then MaxEnt IRL (Eq. 5 with a
    perfect observation model) warm-started from ``theta^{i-1}``.  State:
    ``(|Xi_{1:i}|, phi_hat^{1:i}, theta^i)``.

    Options: ``horizon`` (module docs); ``irl_l2`` (0.05), ``irl_tol``, ``irl_max_iter``
    as for RIMEO.
    """

    method = "i2rl"
    _options = {**_NoiseBlindLearner._options, "irl_l2": 0.05, "irl_tol": 1e-7,
                "irl_max_iter": 200}
    _option_checks = {"irl_l2": opt.optional(opt.real(0.0)),
                      "irl_tol": opt.real(0.0, low_open=True), "irl_max_iter": opt.integer(1)}

    def initial_state(self):
        return I2RLState(**self._base_state(), feature_expectations=torch.zeros(
            self.mdp.num_reward_features, dtype=self.mdp.dtype))

    def empirical_feature_expectations(self, mdp: TabularMDP,
                                       batch: ObservedBatch) -> torch.Tensor:
        """``(1/N) sum_xi f(xi)`` of the observed pairs, on ``mdp``'s scale ``[K]``."""
        return discounted_feature_counts(mdp, batch.pairs, batch.mask).mean(0)

    def _session(self, batch, trajectories, state, generator):
        opts = self.options
        state, mdp = self.fix_horizon(batch, state)
        N = batch.num_trajectories
        phi_i = self.empirical_feature_expectations(mdp, batch)
        n_old = state.num_trajectories
        cum = (n_old * state.feature_expectations + N * phi_i) / (n_old + N)  # Eq. 10
        irl = maxent_irl(mdp, cum, init=state.theta, l2=opts["irl_l2"], tol=opts["irl_tol"],
                         max_iter=opts["irl_max_iter"])
        state = replace(state, num_trajectories=n_old + N, theta=irl.theta,
                        feature_expectations=cum)
        diag = {"irl_error": irl.error, "irl_iterations": irl.iterations,
                "irl_converged": irl.converged}
        return state, self._result(mdp, irl.theta, batch, diag,
                                   log_policy=irl.policy.clamp_min(0).log())


# ---------------------------------------------------------------- MLIRL
class MLIRL(_NoiseBlindLearner):
    """Maximum-likelihood IRL (Babes-Vroman et al. 2011) in batch mode on the accumulated
    observed data (as the paper runs it; observations taken as ground truth).

    Each session adds the observed ``(t, s, a)`` counts to the state's table ``[H, S, A]``
    (``[1, S, A]`` for ``horizon="mdp"``) and maximizes::

        L(theta) = (1 / |Xi_{1:i}|) sum_{t,s,a} C[t, s, a] log pi_t(a | s; theta)
                   - (l2 / 2) |theta|^2

    by L-BFGS (strong Wolfe line search; the gradient by autograd through the soft Bellman
    recursion), warm-started from ``theta^{i-1}``.  The ridge ``l2`` (default 0.05, as
    RIMEO's ``irl_l2``) keeps ``theta`` finite: a deterministic expert's likelihood has no
    finite maximizer.

    Options: ``horizon`` (module docs), ``l2``, ``tol`` (gradient sup norm, 1e-7),
    ``max_iter`` (L-BFGS iterations per session, 100).
    """

    method = "mlirl"
    _options = {**_NoiseBlindLearner._options, "l2": 0.05, "tol": 1e-7, "max_iter": 100}
    _option_checks = {"l2": opt.real(0.0), "tol": opt.real(0.0, low_open=True),
                      "max_iter": opt.integer(1)}

    def __init__(self, mdp: TabularMDP, *, seed: int = 0, **options):
        super().__init__(mdp, seed=seed, **options)
        if mdp.is_sparse and (mdp.horizon is not None or self.options["horizon"] == "mdp"):
            raise MDPValidationError("mdp", "MLIRL's infinite-horizon gradient needs a dense "
                                     "MDP (autograd through the linear solves)")

    def initial_state(self):
        base, (S, A) = self._base_state(), (self.mdp.num_states, self.mdp.num_actions)
        rows = count_rows(self.mdp, base["horizon"])
        return MLIRLState(**base, counts=torch.zeros(rows, S, A, dtype=self.mdp.dtype))

    def objective(self, theta: torch.Tensor, counts: torch.Tensor | None = None,
                  num_trajectories: int | None = None,
                  state: MLIRLState | None = None) -> torch.Tensor:
        """``L(theta)`` (class docs) for the accumulated ``counts`` of ``state``."""
        state = self.state if state is None else state
        counts = state.counts if counts is None else counts
        n = state.num_trajectories if num_trajectories is None else num_trajectories
        ll = mlirl_log_likelihood(self.planning_mdp(state), theta, counts)
        return ll / max(n, 1) - 0.5 * self.options["l2"] * (theta @ theta)

    def _session(self, batch, trajectories, state, generator):
        opts = self.options
        state, mdp = self.fix_horizon(batch, state)
        rows, counts = state.count_rows(self.mdp), state.counts
        if counts.shape[0] != rows:  # first session: the horizon is now known
            counts = torch.zeros(rows, *counts.shape[1:], dtype=counts.dtype)
        counts = counts + observed_step_counts(mdp, batch, rows)
        n = state.num_trajectories + batch.num_trajectories
        fit = mlirl_fit(mdp, counts / n, init=state.theta, l2=opts["l2"], tol=opts["tol"],
                        max_iter=opts["max_iter"])
        state = replace(state, counts=counts, num_trajectories=n, theta=fit.theta)
        diag = {"objective": fit.objective, "grad_norm": fit.grad_norm,
                "iterations": fit.iterations, "converged": fit.converged}
        return state, self._result(mdp, fit.theta, batch, diag)


# ---------------------------------------------------------------- AIRL
def airl_discriminator_loss(mdp: TabularMDP, theta: torch.Tensor, h: torch.Tensor,
                            log_policy: torch.Tensor, expert_weights: torch.Tensor,
                            generator_weights: torch.Tensor) -> torch.Tensor:
    """AIRL's logistic discriminator loss, with exact expectations on both sides.

    ``f(s, a, s') = phi(s, a) . theta + gamma h(s') - h(s)``,
    ``log D_t = f - logaddexp(f, log pi_t(a | s))``, ``log(1 - D_t) = log pi_t - logaddexp``;

        loss = - sum_{t,s,a,s'} E[t, s, a, s'] log D_t(s, a, s')
               - sum_{t,s,a,s'} W[t, s, a, s'] log(1 - D_t(s, a, s'))

    Args:
        log_policy: the generator's ``log pi`` ``[H, S, A]`` (or ``[S, A]``; held fixed).
        expert_weights: ``E`` ``[H', S, A, S]`` (sum 1): the expert transitions.
        generator_weights: ``W`` ``[H', S, A, S]`` (sum 1): the generator's occupancy of
            ``(t, s, a, s')`` with the expert's distribution over ``t``.
    """
    S, A = mdp.num_states, mdp.num_actions
    lp = _time_indexed(log_policy.detach())
    E, W = expert_weights, generator_weights
    if E.dim() != 4 or W.dim() != 4 or tuple(E.shape[1:]) != (S, A, S) or \
            tuple(W.shape[1:]) != (S, A, S):
        raise MDPValidationError("expert_weights/generator_weights", f"expected "
                                 f"[T, {S}, {A}, {S}]", value=(tuple(E.shape), tuple(W.shape)))
    if tuple(h.shape) != (S,) or tuple(lp.shape[1:]) != (S, A):
        raise MDPValidationError("h/log_policy", f"expected h [{S}] and log_policy "
                                 f"[..., {S}, {A}]", value=(tuple(h.shape), tuple(lp.shape)))
    Hg = W.shape[0]
    if lp.shape[0] == 1:  # stationary generator
        lp = lp.expand(Hg, *lp.shape[1:])
    r = mdp.rewards(theta)  # [S, A]
    f = r[:, :, None] + mdp.discount * h[None, None, :] - h[:, None, None]  # [S, A, S']
    lpg = lp[:Hg, :, :, None]
    z = torch.logaddexp(f.expand_as(W), lpg)
    zero = torch.zeros_like(z)
    log_d = torch.where(E > 0, f - z, zero)
    log_1md = torch.where(W > 0, lpg - z, zero)
    return -(E * log_d).sum() - (W * log_1md).sum()


class AIRL(_NoiseBlindLearner):
    """Adversarial IRL (Fu, Luo & Levine 2018) for tabular MDPs, incremental.

    Discriminator ``D(s, a, s') = exp f / (exp f + pi_t(a | s))`` with the disentangled
    ``f = g(s, a) + gamma h(s') - h(s)``, ``g = phi . theta`` (the reward), ``h`` a table
    ``[S]``.  Generator: the exact soft-optimal policy of ``g`` in the planning MDP (AIRL's
    entropy-regularized RL step solved exactly).

    One session: the expert transitions are the consecutive observed steps
    ``(t, s_t, a_t, s_{t+1})`` of the current session only (its "replay"); the last step of
    a trajectory has no observed successor and enters with ``s' ~ T(. | s, a)`` (option
    ``last_step="expected"``; ``"drop"`` leaves it out -- then the actions of the last step,
    e.g. onion sorting's placing actions, are barely learned).  Then ``rounds`` times:
    recompute the generator ``pi = soft_policy(g)`` and its exact occupancy of
    ``(t, s, a, s')`` (the forward recursion from the initial distribution, times
    ``T(s' | s, a)``, weighted over ``t`` like the expert data) -- exact expectations
    instead of generator samples -- and take ``disc_steps`` gradient steps
    (``optimizer`` ``"sgd"`` or ``"adam"``, learning rate ``lr * i^-lr_decay`` in session
    ``i``) on the logistic loss (:func:`airl_discriminator_loss`) plus
    ``(l2 / 2)|theta|^2 + (l2_h / 2)|h|^2``, the generator held fixed.  The optimizer's
    state is reset each session; ``(theta, h)`` carry over.

    Options (defaults): ``horizon`` (module docs), ``rounds`` (10), ``disc_steps`` (1),
    ``lr`` (3.0), ``lr_decay`` (1.0), ``optimizer`` (``"sgd"``), ``l2`` (0.01), ``l2_h``
    (``None``: as ``l2``), ``last_step`` (``"expected"``).  The ``1 / i`` step size makes
    the sessions a stochastic approximation of training on all the data: with a constant
    step each session's few transitions pull the discriminator to their own optimum and
    the policy oscillates (on noise-free onion sorting, between 14 and 19 of 19 states
    right from one session to the next).  Diagnostics: ``disc_loss``
    ``[rounds, 2]``, the loss at the start and end of each round's discriminator steps.
    """

    method = "airl"
    _options = {**_NoiseBlindLearner._options, "rounds": 10, "disc_steps": 1, "lr": 3.0,
                "lr_decay": 1.0, "optimizer": "sgd", "l2": 1e-2, "l2_h": None,
                "last_step": "expected"}
    _option_checks = {"rounds": opt.integer(1, 1_000_000),
                      "disc_steps": opt.integer(1, 1_000_000),
                      "lr": opt.real(0.0, low_open=True), "lr_decay": opt.real(0.0),
                      "optimizer": opt.choice("sgd", "adam"), "l2": opt.real(0.0),
                      "l2_h": opt.optional(opt.real(0.0)),
                      "last_step": opt.choice("expected", "drop")}

    def initial_state(self):
        return AIRLState(**self._base_state(),
                         h=torch.zeros(self.mdp.num_states, dtype=self.mdp.dtype))

    def expert_weights(self, batch: ObservedBatch) -> torch.Tensor:
        """``E[t, s, a, s']`` ``[T, S, A, S]`` (sum 1): the observed transitions of the
        batch, the last step of each trajectory spread over ``T(s' | s, a)`` (or dropped)."""
        mdp = self.mdp
        S, A = mdp.num_states, mdp.num_actions
        s, a = _steps(mdp, batch)
        Tn = batch.max_length
        t = torch.arange(Tn).expand_as(s)
        nxt = torch.zeros_like(batch.mask)
        nxt[:, :-1] = batch.mask[:, 1:]
        has_next = batch.mask & nxt
        last = batch.mask & ~nxt
        E = torch.zeros(Tn * S * A * S, dtype=mdp.dtype)
        sn = torch.zeros_like(s)
        sn[:, :-1] = s[:, 1:]
        flat = ((t * S + s) * A + a) * S + sn
        E.index_add_(0, flat[has_next], torch.ones(int(has_next.sum()), dtype=mdp.dtype))
        E = E.reshape(Tn, S, A, S)
        if self.options["last_step"] == "expected":
            T = mdp.dense_transitions()
            E.index_put_((t[last], s[last], a[last]), T[s[last], a[last]], accumulate=True)
        total = E.sum()
        if total <= 0:
            raise DataValidationError("trajectories", "AIRL with last_step='drop' needs "
                                      "transitions: every trajectory has a single step")
        return E / total

    def generator_weights(self, mdp: TabularMDP, policy: torch.Tensor,
                          time_weights: torch.Tensor) -> torch.Tensor:
        """``W[t, s, a, s'] = w_t d_t(s) pi_t(a | s) T(s' | s, a)`` ``[H', S, A, S]``."""
        pol = _time_indexed(policy)
        T = mdp.dense_transitions()
        d = mdp.initial
        out = []
        for t in range(time_weights.shape[0]):
            m = d[:, None] * pol[min(t, pol.shape[0] - 1)]
            out.append(time_weights[t] * m[:, :, None] * T)
            d = mdp.push_forward(m)
        return torch.stack(out)

    def _session(self, batch, trajectories, state, generator):
        opts = self.options
        state, mdp = self.fix_horizon(batch, state)
        E = self.expert_weights(batch)
        time_w = E.sum((1, 2, 3))
        theta = state.theta.detach().clone().requires_grad_(True)
        h = state.h.detach().clone().requires_grad_(True)
        index = state.num_sessions + 1
        lr = opts["lr"] * index ** -float(opts["lr_decay"])
        opt = (torch.optim.Adam([theta, h], lr=lr) if opts["optimizer"] == "adam"
               else torch.optim.SGD([theta, h], lr=lr))
        l2 = opts["l2"]
        l2_h = l2 if opts["l2_h"] is None else opts["l2_h"]
        losses = []

        def loss_fn(lp, W):
            reg = 0.5 * (l2 * (theta * theta).sum() + l2_h * (h * h).sum())
            return airl_discriminator_loss(mdp, theta, h, lp, E, W) + reg

        for _ in range(int(opts["rounds"])):
            with torch.no_grad():
                sol = soft_bellman(mdp, theta.detach())
                W = self.generator_weights(mdp, sol.policy, time_w)
            start = None
            for _ in range(int(opts["disc_steps"])):
                opt.zero_grad()
                loss = loss_fn(sol.log_policy, W)
                if start is None:
                    start = float(loss.detach())
                loss.backward()
                opt.step()
            with torch.no_grad():
                losses.append((start, float(loss_fn(sol.log_policy, W))))
        theta, h = theta.detach().clone(), h.detach().clone()
        state = replace(state, theta=theta, h=h,
                        num_trajectories=state.num_trajectories + batch.num_trajectories)
        diag = {"disc_loss": torch.tensor(losses, dtype=mdp.dtype),
                "num_expert_steps": int(batch.mask.sum())}
        return state, self._result(mdp, theta, batch, diag)


# ---------------------------------------------------------------- the oracle
def _reliability_vector() -> opt.Check:
    """The true reliabilities ``[M]`` in ``[0, 1]`` (a list of floats)."""
    inner = opt.probability_vector(open_interval=False)

    def check(value, name, mdp):
        out = inner(value, name, mdp)
        if not isinstance(out, list):
            raise LearnerOptionError(name, f"expected [{mdp.num_obs_features}] numbers in "
                                     "[0, 1]", value=value)
        return out

    check.doc = "[M] numbers in [0, 1]"
    return check


def _pair_matrix() -> opt.Check:
    """A confusion matrix ``[P, P]`` over the valid pairs (rows sum to 1), as lists."""

    def check(value, name, mdp):
        P = mdp.num_pairs
        try:
            M = as_tensor(value, name)
        except MDPValidationError as exc:
            raise LearnerOptionError(name, f"expected a [{P}, {P}] matrix ({exc})",
                                     value=type(value).__name__) from None
        if M.is_sparse:
            M = M.to_dense()
        if tuple(M.shape) != (P, P):
            raise LearnerOptionError(name, f"expected a [{P}, {P}] matrix over the valid "
                                     "pairs", value=tuple(M.shape))
        bad = ~torch.isfinite(M) | (M < 0)
        if bad.any() or ((M.sum(-1) - 1).abs() > 1e-6).any():
            raise LearnerOptionError(name, "entries must be finite, non-negative, rows "
                                     "summing to 1", value=f"[{P}, {P}] matrix")
        return M.tolist()

    check.doc = "[P, P] row-stochastic matrix"
    return check


def _model_option() -> opt.Check:
    def check(value, name, mdp):
        if value is None or isinstance(value, dict):  # the saved description of a model
            return value
        raise LearnerOptionError(name, "expected an ObservationModel", value=type(value).__name__)

    check.doc = "ObservationModel (saved as its description; pass it again to load)"
    return check


def describe_model(model: ObservationModel) -> dict:
    """What a file keeps of a model instance: its class and, if it has one, its own
    ``describe()``."""
    described = model.describe() if hasattr(model, "describe") else {}
    return {"class": type(model).__name__, **described}


class KnownObservationMixin:
    """The true, fixed observation model of an oracle learner (options ``reliability``,
    ``obs_model``, ``obs_matrix``; see :class:`RobustI2RL`).  Mixed in before a robust
    learner class, whose observation step it replaces."""

    requires_noisy = False
    _known_options: ClassVar[dict[str, Any]] = {"reliability": None, "obs_model": None,
                                                "obs_matrix": None}
    _option_checks = {"reliability": opt.optional(_reliability_vector()),
                      "obs_model": _model_option(), "obs_matrix": opt.optional(_pair_matrix())}

    def __init__(self, mdp: TabularMDP, *, seed: int = 0, **options):
        model = options.pop("obs_model", None)
        self._known = None
        if isinstance(model, dict):
            raise LearnerOptionError("obs_model", "a model instance cannot be rebuilt from "
                                     "its saved description: pass the same obs_model=... (to "
                                     "load: IncrementalLearner.load(path, mdp, obs_model=...))",
                                     value=model.get("class"))
        if model is not None:
            if not isinstance(model, ObservationModel):
                raise LearnerOptionError("obs_model", "expected an ObservationModel",
                                         value=type(model).__name__)
            implied = (model.reliability.detach().tolist() if isinstance(model, FeatureNoise)
                       else None)  # a file saves a FeatureNoise's reliability too
            if options.get("reliability") not in (None, implied) or options.get(
                    "obs_matrix") is not None:
                raise LearnerOptionError("obs_model", "give one of obs_model, reliability, "
                                         "obs_matrix")
            options["reliability"] = implied
            self._known = model  # used as it is: log_prob per observed step
        if options.get("reliability") is None and options.get("obs_matrix") is None \
                and model is None:
            raise LearnerOptionError("reliability", "the oracle needs the true observation "
                                     "model: pass reliability=P(psi) [M] or obs_model=...")
        super().__init__(mdp, seed=seed, **options)
        if model is not None:
            self.options["obs_model"] = describe_model(model)
        elif self.options["obs_matrix"] is not None:
            self._known = KnownObservation(torch.as_tensor(self.options["obs_matrix"],
                                                           dtype=mdp.dtype))
            self._known.log_prob(mdp, torch.zeros(1, dtype=torch.long))  # checks the shape

    def initial_state(self):
        state = super().initial_state()
        if self.options["reliability"] is not None:
            state = replace(state, reliability=torch.as_tensor(
                self.options["reliability"], dtype=self.mdp.dtype).clone())
        return state

    def observation_model(self, reliability: torch.Tensor | None = None, *,
                          evidence: bool = True) -> ObservationModel:
        if self._known is not None:
            return self._known
        return super().observation_model(reliability, evidence=evidence)

    def _session(self, batch: ObservedBatch, trajectories: Sequence[Trajectory],
                 state, generator: torch.Generator):
        new_state, out = super()._session(batch, trajectories, state, generator)
        if self.options["reliability"] is None:
            out["reliability"] = None
        return new_state, out


class RobustI2RL(KnownObservationMixin, RobustIncrementalLearner):
    """Robust I2RL with the *true*, known observation model (the oracle upper bound).

    The RIMEO pipeline (posterior feature expectations under ``theta^{i-1}``, Eq. 9; the
    Eq. 10 blend; MaxEnt IRL, Eq. 5) with the observation step replaced by a fixed model:

    * ``reliability``: the true ``P(psi)`` ``[M]``, used in the Eq. 6 model
      :class:`~rimeo_ppl.models.observation.FeatureNoise` (clipped to
      ``[CLIP, 1 - CLIP]`` for inference like RIMEO's estimate; the reported reliability
      is the given one, so its KL to the truth is 0); or
    * ``obs_model``: any :class:`~rimeo_ppl.models.observation.ObservationModel`, used as it
      is (its ``log_prob`` of each observed step; never a ``[P, P]`` matrix); a file keeps
      its description (pass the same instance to ``load``).  The reported reliability
      is ``None`` unless the model is a ``FeatureNoise``; or
    * ``obs_matrix``: a ``[P, P]`` confusion matrix over the valid pairs.

    Confidence scores are not needed (``requires_noisy = False``).  Other options as
    :class:`~rimeo_ppl.learners.robust.RobustIncrementalLearner`.
    """

    method = "robust-oracle"
    _options = {**RobustIncrementalLearner._options, **KnownObservationMixin._known_options}

    def _observation_step(self, batch, state, policy):
        return state.reliability, state, {}
