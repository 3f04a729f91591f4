"""Robust incremental IRL with a learned observation model: RIMEO, RIFOM, RIMEO-Bayes.

One session of each (Defn 3.1, Section 5.1), on a batch ``Xi_{d,i}`` of noisy trajectories:

1. **O-hat** (Eq. 7): add the session's confidence scores to the running sums.
2. **Observation step**: a new reliability vector ``P*_{1:i}`` --
   RIMEO: the MaxEnt program (Eq. 8) warm-started from ``P*_{1:i-1}``, its constraints
   the ``(o, g-hat)`` combinations seen so far, ``g-hat`` the per-step MAP of the
   ground-truth posterior under ``theta^{i-1}`` and ``P*_{1:i-1}``;
   RIFOM: the frequentist feature-frequency estimate (Section 6);
   RIMEO-Bayes: EM with Beta pseudo-counts from the posterior expected agreements.
3. **Observation model** ``P(o | g)`` from ``P*`` (Eqs. 6, 2), trajectories by Eq. 3.
4. **Posterior feature expectations** ``phi_hat^i`` (Eq. 9) under ``theta^{i-1}`` and the
   new model: exact (``sampler="exact"``), from FFBS draws (``"ffbs"``), from Pyro
   ``infer_discrete`` draws (``"infer-discrete"``), or integrated over the posterior of
   ``P*`` by Pyro NUTS (``"nuts"``).
5. **Cumulative expectations** (Eq. 10), weighted by trajectory counts.
6. **MaxEnt IRL** (Eq. 5) warm-started from ``theta^{i-1}`` gives ``theta^i`` and ``pi_i``.

The state is the sufficient statistic ``alpha_{1:i} = (|Xi_{1:i}|, P*_{1:i}, phi_hat^{1:i})``
plus the O-hat sums, the method's observation statistic and ``theta^i``; its size is fixed
by the MDP, except RIMEO's ``(o, g-hat)`` table, which is bounded by the distinct
combinations in the data.  Every posterior is computed in chunks of trajectories
(:func:`~rimeo_ppl.inference.posterior.posterior_statistics`), so memory does not grow
with the session's size.  The departures from the paper (demonstration horizon,
cumulative constraints, confidences as evidence, clipping) are options, described in
``docs/DESIGN.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any, ClassVar

import torch

from ..data import ObservedBatch, Trajectory
from ..errors import LearnerOptionError
from ..inference.counts import AgreementCounts, BetaReliability, FeatureFrequencyStats
from ..inference.em import e_step, reliability_m_step
from ..inference.maxent_step import (
    OBJECTIVES,
    ObservationConstraints,
    maxent_observation_step,
)
from ..inference.ohat import ConfidenceStats, ConstraintTable
from ..inference.posterior import log_likelihood, posterior_statistics
from ..irl import maxent_irl
from ..mdp import MDPValidationError, TabularMDP, mdp_type_error
from ..models.observation import ConfidenceEvidence, FeatureNoise, pair_obs_features
from ..models.pair_hmm import PairHMM, pair_hmm
from . import options as opt
from .base import IncrementalLearner
from .state import BayesState, RIFOMState, RIMEOState, RobustState

__all__ = ["RIFOM", "RIMEO", "SAMPLERS", "BayesianRIMEO", "RobustIncrementalLearner"]

#: Step 4's ways of computing ``phi_hat^i``.
SAMPLERS = ("exact", "ffbs", "infer-discrete", "nuts")


class RobustIncrementalLearner(IncrementalLearner):
    """Shared pipeline of the learners with a learned feature-noise observation model.

    Options:
        sampler: one of :data:`SAMPLERS` (step 4 of the module docs).
        num_samples: draws per session for the sampling samplers (``"nuts"``: posterior
            samples of ``P*`` after as many warm-up steps).
        nuts_concentration: ``"nuts"``: the prior of ``P*`` for this session's NUTS run is
            ``Beta`` with mean ``P*_{1:i}`` and this concentration (``alpha + beta``).
        init_reliability: ``P*_0`` before any data, a float or ``[M]`` (default 0.9).
        normalized: the normalized Eq. 6 likelihood (default) or the raw kernel.
        normalizer: ``"exact"`` (default: a session whose normalizer no exact method can
            compute within the limits stops with a message) or ``"approx"`` (the bounded
            approximation of :func:`~rimeo_ppl.models.observation.log_normalizer` there).
        horizon: ``None`` (default: the demonstration length, fixed by the first
            session), an int, or ``"mdp"`` (the MDP's own horizon).
        confidence_scale: ``s``: each confidence score is evidence on the ground truth,
            ``log c_t ~ N(log k(o_t, g; P*), s^2)``
            (:class:`~rimeo_ppl.models.observation.ConfidenceEvidence`); ``None``: the
            posterior of Eq. 9 as written.  Default 0.5.
        irl_l2, irl_tol, irl_max_iter: options of :func:`rimeo_ppl.maxent_irl`.
    """

    _options: ClassVar[dict[str, Any]] = {
        **IncrementalLearner._options,
        "sampler": "exact",
        "num_samples": 200,
        "nuts_concentration": 50.0,
        "init_reliability": 0.9,
        "normalized": True,
        "normalizer": "exact",
        "irl_l2": 0.05,
        "horizon": None,
        "confidence_scale": 0.5,
        "irl_tol": 1e-7,
        "irl_max_iter": 200,
    }

    _option_checks: ClassVar[dict[str, opt.Check]] = {
        "sampler": opt.choice(*SAMPLERS),
        "num_samples": opt.integer(1),
        "nuts_concentration": opt.real(0.0, low_open=True),
        "init_reliability": opt.probability_vector(open_interval=True),
        "normalized": opt.boolean(),
        "normalizer": opt.choice("exact", "approx"),
        "confidence_scale": opt.optional(opt.real(0.0, low_open=True)),
    }

    def __init__(self, mdp: TabularMDP, *, seed: int = 0, **options):
        if not isinstance(mdp, TabularMDP):
            raise mdp_type_error(mdp)
        if mdp.obs_features is None:
            raise MDPValidationError("mdp.obs_features", f"{type(self).__name__} needs an MDP "
                                     "with observation features psi [S, A, M]")
        super().__init__(mdp, seed=seed, **options)
        self._psi = pair_obs_features(mdp)  # [P, M]
        self._models: dict[tuple, FeatureNoise] = {}

    # ------------------------------------------------------------ state
    def _robust_state(self) -> dict:
        """The fields every robust learner's state has, at their initial values."""
        mdp = self.mdp
        M, K = mdp.num_obs_features, mdp.num_reward_features
        init = torch.as_tensor(self.options["init_reliability"], dtype=mdp.dtype)
        rel = init.expand(M).clone() if init.dim() == 0 else init.clone()
        if rel.shape != (M,) or not ((rel > 0) & (rel < 1)).all():
            raise MDPValidationError("init_reliability", f"expected a float or [{M}] in (0, 1)",
                                     value=self.options["init_reliability"])
        return {"horizon": self.horizon_code(self.options["horizon"]),
                "theta": torch.zeros(K, dtype=mdp.dtype), "reliability": rel,
                "feature_expectations": torch.zeros(K, dtype=mdp.dtype),
                "conf": ConfidenceStats.empty(mdp.num_pairs)}

    def initial_state(self) -> RobustState:
        return RobustState(**self._robust_state())

    @property
    def reliability(self) -> torch.Tensor:
        """``P*`` (a copy: changing it does not change the learner)."""
        return self.state.reliability.clone()

    #: The observation model used for inference clips ``P*`` to ``[CLIP, 1 - CLIP]``, so a
    #: feature estimated noiseless never makes a later flip an impossible observation.
    CLIP = 1e-4

    def observation_model(self, reliability: torch.Tensor | None = None, *,
                          evidence: bool = True):
        """The Eq. 6 model for ``reliability`` (default: the current ``P*``), clipped to
        ``[CLIP, 1 - CLIP]``; with ``evidence`` and ``confidence_scale`` set, the
        confidences are evidence too."""
        rel = self.state.reliability if reliability is None else reliability
        key = None if rel.requires_grad else tuple(rel.tolist())
        model = self._models.get(key)
        if model is None:  # one model (and normalizer) per value of P*, the last two kept
            model = FeatureNoise(self._psi, rel.clamp(self.CLIP, 1 - self.CLIP),
                                 normalized=self.options["normalized"],
                                 normalizer=self.options["normalizer"])
            if key is not None:
                self._models = {**dict(list(self._models.items())[-1:]), key: model}
        scale = self.options["confidence_scale"]
        return ConfidenceEvidence(model, scale) if evidence and scale is not None else model

    def pair_hmm(self, policy: torch.Tensor, reliability: torch.Tensor, state: RobustState,
                 evidence: bool = True) -> PairHMM:
        """The pair-HMM of ``policy`` and the observation model of ``reliability``, in the
        planning MDP (so Eq. 9 is on the scale of the IRL step's constraints)."""
        return pair_hmm(self.planning_mdp(state), policy,
                        self.observation_model(reliability, evidence=evidence))

    # ------------------------------------------------------------ session
    def _observation_step(self, batch: ObservedBatch, state: RobustState,
                          policy: torch.Tensor) -> tuple[torch.Tensor, RobustState, dict]:
        """The new reliability, the state with the updated observation statistic, and
        diagnostics."""
        raise NotImplementedError

    def _session(self, batch: ObservedBatch, trajectories: Sequence[Trajectory],
                 state: RobustState, generator: torch.Generator):
        opts = self.options
        N = batch.num_trajectories
        state, mdp = self.fix_horizon(batch, state)
        # 1. O-hat running sums (Eq. 7).
        conf = state.conf.update(batch)
        # 2-3. Observation step under the previous model (theta^{i-1}, P*_{1:i-1}) -> P*_{1:i}.
        policy_prev = self.planning_policy(state)
        rel, state, obs_diag = self._observation_step(batch, state, policy_prev)
        # 4. Posterior feature expectations under theta^{i-1} and the new model (Eq. 9).
        phi_i = self._feature_expectations(policy_prev, rel, batch, state, generator)
        # 5. Cumulative expectations (Eq. 10).
        n_old = state.num_trajectories
        cum = (n_old * state.feature_expectations + N * phi_i) / (n_old + N)
        # 6. MaxEnt IRL (Eq. 5), warm-started from theta^{i-1}.
        irl = maxent_irl(mdp, cum, init=state.theta, l2=opts["irl_l2"], tol=opts["irl_tol"],
                         max_iter=opts["irl_max_iter"])
        # Lemma 1's session log-likelihood log P(xi_o | theta^i, P*_i).
        ll = log_likelihood(self.pair_hmm(irl.policy, rel, state, evidence=False), batch)
        new_state = replace(state, num_trajectories=n_old + N, theta=irl.theta,
                            reliability=rel, feature_expectations=cum, conf=conf)
        diagnostics = {"irl_error": irl.error, "irl_iterations": irl.iterations,
                       "irl_converged": irl.converged, **obs_diag}
        policy = self.reported_policy(irl.policy)
        return new_state, {"theta": irl.theta, "policy": policy, "reliability": rel,
                           "log_likelihood": float(ll.mean()), "diagnostics": diagnostics}

    def _feature_expectations(self, policy: torch.Tensor, rel: torch.Tensor,
                              batch: ObservedBatch, state: RobustState,
                              generator: torch.Generator) -> torch.Tensor:
        """``phi_hat^i`` of Eq. 9 by the chosen sampler, ``[K]``."""
        sampler, num = self.options["sampler"], self.options["num_samples"]
        hmm = self.pair_hmm(policy, rel, state)
        if sampler in ("exact", "ffbs"):
            def per_trajectory(post):
                fe = (post.feature_expectations() if sampler == "exact"
                      else post.sampled_feature_expectations(num, seed=generator))
                return fe.per_trajectory

            return posterior_statistics(hmm, batch, {"phi": per_trajectory})["phi"].mean(0)
        from ..inference import mcmc

        if sampler == "infer-discrete":
            draws = mcmc.draw_ground_truth(hmm, batch, num_samples=num, seed=generator)
            return mcmc.feature_expectations(hmm, batch, draws).mean
        prior = mcmc.beta_prior(rel.clamp(self.CLIP, 1 - self.CLIP),
                                self.options["nuts_concentration"])
        res = mcmc.run_mcmc(self.planning_mdp(state), batch, theta=state.theta,
                            reliability=prior, num_samples=num, warmup_steps=num,
                            seed=generator, obs_model_factory=self._nuts_model)
        return res.feature_expectations

    def _nuts_model(self, reliability: torch.Tensor):
        """The observation model of one NUTS sample (clipped, with the confidences)."""
        return self.observation_model(reliability)


class RIMEO(RobustIncrementalLearner):
    """RIMEO (Arora, Doshi & Banerjee, CoRL 2022): MaxEnt observation model (Eqs. 7-8).

    Extra options:
        obs_objective: ``"lagrangian-gradient"`` (the paper's ``L'``) or
            ``"augmented-lagrangian"``; see
            :func:`~rimeo_ppl.inference.maxent_step.maxent_observation_step`.
        obs_options: keyword arguments for ``maxent_observation_step`` (default
            ``max_iter=100, max_rounds=5, max_escapes=0``: each session's solve is capped;
            warm-started, the next session goes on from where this one stopped).
    """

    needs_scores_for: ClassVar[str | None] = "its observation model P* (the O-hat targets of Eq. 7)"

    method = "rimeo"
    #: Removed options (no run used another value): the constraints are always cumulative,
    #: the targets always O-hat per ``(o, g-hat)`` (``docs/DESIGN.md``).
    _retired = {"constraints": "cumulative", "targets": "estimate"}
    _options = {**RobustIncrementalLearner._options, "obs_objective": "lagrangian-gradient",
                "obs_options": {"max_iter": 100, "max_rounds": 5, "max_escapes": 0},
                "obs_model": "eq6"}

    _option_checks = {
        "obs_model": lambda value, name, mdp: _eq6_only(value, name, "RIMEO's Eq. 7-8 step"),
        "obs_objective": opt.choice(*OBJECTIVES),
        "obs_options": opt.keyword_options(maxent_observation_step,
                                           exclude=("constraints", "init", "objective")),
    }

    def initial_state(self):
        return RIMEOState(**self._robust_state(),
                          constraint=ConstraintTable.empty(self.mdp.num_pairs))

    def _observation_step(self, batch, state, policy):
        # g-hat: per-step MAP of the posterior under the previous model.  With the exact
        # sampler the same pass gives Eq. 9 under that model, reused by the Eq. 9 step
        # when P* comes out unchanged (e.g. a session without scores).
        hmm = self.pair_hmm(policy, state.reliability, state)
        wanted = {"g": lambda post: post.map_pairs()}
        if self.options["sampler"] == "exact":
            wanted["phi"] = lambda post: post.feature_expectations().per_trajectory
        out = posterior_statistics(hmm, batch, wanted)
        g_hat = out["g"]
        self._unchanged_model_phi = (state.reliability, out.get("phi"))
        table = state.constraint.add(batch, g_hat)
        new_state = replace(state, constraint=table)
        if table.keys.numel() == 0:  # no confidence score yet: nothing to match, keep P*
            return state.reliability, new_state, {"obs_constraints": 0}
        cons = ObservationConstraints.from_pairs(self._psi, table.observed, table.ground_truth,
                                                 table.mean_confidence(), table.counts)
        res = maxent_observation_step(cons, init=state.reliability,
                                      objective=self.options["obs_objective"],
                                      **self.options["obs_options"])
        real = batch.mask
        diag = {"obs_max_residual": res.max_residual, "obs_consistent": res.consistent,
                "obs_converged": res.converged, "obs_iterations": res.iterations,
                "obs_constraints": cons.num_constraints,
                "g_hat_differs": float((g_hat != batch.pairs)[real].to(torch.float64).mean())}
        return res.reliability, new_state, diag


    def _feature_expectations(self, policy, rel, batch, state, generator):
        prev, phi = getattr(self, "_unchanged_model_phi", (None, None))
        self._unchanged_model_phi = (None, None)
        if phi is not None and torch.equal(prev, rel):  # the g-hat pass's posterior
            return phi.mean(0)
        return super()._feature_expectations(policy, rel, batch, state, generator)


class RIFOM(RobustIncrementalLearner):
    """RIFOM (the paper's custom baseline): robust I2RL with a frequentist observation model
    (:class:`~rimeo_ppl.inference.counts.FeatureFrequencyStats`: ground truth taken equal
    to the observation, pooled frequencies of the activated features)."""

    method = "rifom"

    def initial_state(self):
        return RIFOMState(**self._robust_state(),
                          freq=FeatureFrequencyStats.empty(self.mdp.num_obs_features))

    def _observation_step(self, batch, state, policy):
        freq = state.freq.update(batch, self._psi)
        return freq.reliability(), replace(state, freq=freq), {}


class BayesianRIMEO(RobustIncrementalLearner):
    """Beyond the paper: EM over the ground truth with Beta posteriors on the reliabilities.

    ``p_j ~ Beta(prior)``; the ground truth and observations as in RIMEO's pair-HMM; with
    ``confidence_scale = s``, each score a noisy reading of the Eq. 6 kernel, ``log c_t ~
    N(log k(o_t, g_t; p), s^2)``.  Each session runs ``em_iterations`` passes of

    * E-step: the exact smoothing marginals under ``theta^{i-1}`` and the current ``p``
      (with the confidence evidence);
    * statistics (added to fixed-size running totals): Beta pseudo-counts ``alpha +=
      E[#agree]``, ``beta += E[#disagree]`` per feature, and, since ``log k`` is linear in
      ``u = (log p, log(1 - p))``, the quadratic form of the confidence term ``Q = sum_t
      E[A_t A_t^T]``, ``b = sum_t E[A_t] log c_t``
      (:func:`~rimeo_ppl.inference.counts.confidence_moments`);
    * M-step: the MAP of ``sum_j (alpha_j - 1) log p_j + (beta_j - 1) log(1 - p_j) -
      (u^T Q u - 2 b^T u) / (2 s^2)`` (L-BFGS over logits), or the Beta mean without
      confidences.

    Extra options:
        prior: ``(alpha, beta)`` of the Beta prior on every reliability (default (8, 2)).
        em_iterations: E/M passes over the session's data (at least 1).
    """

    method = "rimeo-bayes"
    _options = {**RobustIncrementalLearner._options, "prior": (8.0, 2.0), "em_iterations": 3,
                "obs_model": "eq6"}
    _option_checks = {"prior": opt.positive_pair(), "em_iterations": opt.integer(1, 10_000),
                      "obs_model": lambda value, name, mdp: _eq6_only(
                          value, name, "RIMEO-Bayes's Beta M-step")}

    def initial_state(self):
        a, b = self.options["prior"]
        M = self.mdp.num_obs_features
        prior = BetaReliability.prior(M, alpha=float(a), beta=float(b))
        return BayesState(**{**self._robust_state(), "reliability": prior.mean()},
                          beta=prior, conf_linear=torch.zeros(2 * M, dtype=self.mdp.dtype),
                          conf_quadratic=torch.zeros(2 * M, 2 * M, dtype=self.mdp.dtype))

    def _observation_step(self, batch, state, policy):
        base = state.beta
        scale = self.options["confidence_scale"]
        N, M, dtype = batch.num_trajectories, self.mdp.num_obs_features, self.mdp.dtype
        rel, updated = state.reliability, base
        Q, b = state.conf_quadratic, state.conf_linear
        for _ in range(int(self.options["em_iterations"])):
            hmm = self.pair_hmm(policy, rel, state)
            stats = e_step(hmm, batch, self._psi, 1, confidences=scale is not None)
            updated = base.update(AgreementCounts(N * stats.agree, N * stats.disagree))
            if scale is None:
                rel = updated.mean()
                continue
            Q = state.conf_quadratic + N * stats.conf_quadratic
            b = state.conf_linear + N * stats.conf_linear
            # the MAP of the Beta posterior times the confidence term: em.py's objective
            # with no agreement term of its own (the Beta carries it)
            zero = torch.zeros(M, dtype=dtype)
            total = replace(stats, agree=zero, disagree=zero, conf_quadratic=Q, conf_linear=b)
            rel = reliability_m_step(total, self._psi, self.mdp.valid_pairs, rel,
                                     num_trajectories=1.0, normalized=False,
                                     confidence_scale=scale,
                                     prior=(updated.alpha, updated.beta), clip=0.0,
                                     max_iter=200, tol=1e-10)
        return rel, replace(state, beta=updated, conf_quadratic=Q, conf_linear=b), {}


def _eq6_only(value, name: str, step: str) -> str:
    """``obs_model`` of RIMEO and RIMEO-Bayes: only ``"eq6"``."""
    if isinstance(value, str) and value == "eq6":
        return value
    shown = value if isinstance(value, str) else type(value).__name__
    raise LearnerOptionError(name, f"{step} learns only the Eq. 6 family ('eq6'); other "
                             "families are learned by EM: make_learner('rimeo-ml', mdp, "
                             "obs_model=...)", value=shown)

