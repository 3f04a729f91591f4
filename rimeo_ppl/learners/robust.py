"""Robust incremental IRL with a learned observation model: RIMEO, RIFOM, RIMEO-Bayes.

One session of each (Defn 3.1, Section 5.1), on a batch ``Xi_{d,i}`` of noisy trajectories:

1. **O-hat** (Eq. 7): add the session's confidence scores to the running sums.
2. **Observation step**: a new reliability vector ``P*_{1:i}`` --
   RIMEO: the MaxEnt program (Eq. 8) warm-started from ``P*_{1:i-1}``, its constraints
   built from the estimated ground truth ``g-hat`` (per-step MAP of the ground-truth
   posterior under ``theta^{i-1}`` and ``P*_{1:i-1}``);
   RIFOM: the frequentist feature-frequency estimate (Section 6);
   RIMEO-Bayes: a conjugate Beta update with the posterior expected agreement counts.
3. **Observation model** ``P(o | g)`` from ``P*`` (Eqs. 6, 2), trajectories by Eq. 3.
4. **Ground-truth posterior** under ``theta^{i-1}`` and the new model, and the posterior
   feature expectations ``phi_hat^i`` (Eq. 9): exact from the smoothing marginals
   (``sampler="exact"``), from FFBS draws (``"ffbs"``) or from Pyro ``infer_discrete``
   draws (``"mcmc"``).
5. **Cumulative expectations** (Eq. 10), weighted by trajectory counts.
6. **MaxEnt IRL** (Eq. 5) warm-started from ``theta^{i-1}`` gives ``theta^i`` and ``pi_i``.

The state (all plain tensors, of a size fixed by the MDP) is the sufficient statistic
``alpha_{1:i} = (|Xi_{1:i}|, P*_{1:i}, phi_hat^{1:i})`` plus the O-hat running sums, the
method's own observation statistic (RIMEO: the table of ``(o, g-hat)`` counts behind its
constraints; RIFOM: feature activation counts; Bayes: Beta pseudo-counts) and ``theta^i``.

Departures from the paper, each an option:

* ``constraints="cumulative"`` (default): the MaxEnt constraints of session ``i`` are all the
  ``(o, g-hat)`` pairs seen in sessions ``1..i`` (a ``[P, P]`` count table, so the state does
  not grow), with targets from the cumulative O-hat; ``"session"`` uses only this
  session's steps (then only the warm start carries the past).  The paper's Eq. 8 ranges
  over "``<s,a>_o in Xi_d``" without saying which demonstrations; Eq. 7's O-hat is
  cumulative, so we read the constraints as cumulative too.
* ``horizon=None`` (default): MaxEnt IRL matches the feature expectations of the first
  ``L`` steps (``L`` = the demonstration length, fixed by the first session) in the
  finite-horizon version of the MDP, and the reported policy is its first-step policy.
  The paper's demonstrations are 3 steps long from a uniform start, while the MDP is
  infinite-horizon: matching 3-step counts to infinite-horizon occupancies asks for
  feature expectations no policy has (the dual has no finite maximizer, ``theta`` grows
  like ``1 / irl_l2``, the policy becomes deterministic and the ground-truth posterior
  explains correct observations away as noise).  ``horizon="mdp"`` restores the literal
  reading.  The ground-truth posterior uses the same time-indexed policy.
* ``irl_l2``: a ridge on the MaxEnt IRL dual (default 0.05) keeps ``theta`` finite when a
  feature's expectation is on the boundary (e.g. a feature never observed).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any, ClassVar

import pyro
import torch

from ..data import Trajectory
from ..inference.observation import (
    BetaReliability,
    ConfidenceStats,
    FeatureFrequencyStats,
    ObservationConstraints,
    estimate_ground_truth,
    expected_agreement_counts,
    maxent_observation_step,
)
from ..inference.posterior import posterior_from_hmm
from ..irl import maxent_irl
from ..mdp import MDPValidationError, TabularMDP
from ..models.observation import FeatureNoise, feature_agreement, pair_obs_features
from ..models.pair_hmm import ObservedBatch, pair_hmm
from ..planning import trajectory_feature_scale
from .base import IncrementalLearner

__all__ = ["RIFOM", "RIMEO", "BayesianRIMEO", "RobustIncrementalLearner"]

SAMPLERS = ("exact", "ffbs", "mcmc")


class RobustIncrementalLearner(IncrementalLearner):
    """Shared pipeline of the learners with a learned feature-noise observation model.

    Options (keyword arguments):
        sampler: ``"exact"`` | ``"ffbs"`` | ``"mcmc"`` (step 4 of the module docs).
        num_samples: draws per session for ``"ffbs"`` / ``"mcmc"``.
        init_reliability: ``P*_0`` before any data, a float or ``[M]`` (default 0.9: a
            perception better than chance; with 0.5 the first posterior ignores the data).
        normalized: use the normalized Eq. 6 likelihood (default) or the raw kernel.
        horizon: the horizon in which feature expectations are matched.  ``None``
            (default): the demonstration length, fixed by the first session (module docs);
            an int: that horizon; ``"mdp"``: the MDP's own horizon (infinite for the
            paper's domains).
        confidence_scale: ``s``: the confidence score is also evidence on the ground truth,
            ``log c_t ~ N(log k(o_t, g; P*), s^2)`` (a reading of Fig. 2: the scores
            "measure possible match with the unknown ground truth"), multiplied into the
            emissions of the exact posterior (:meth:`ObservedBatch.with_evidence`) used
            for ``g-hat`` and for Eq. 9; ``None``: the posterior of Eq. 9 as written (the
            confidences then enter only through O-hat).  Default 0.5.
        irl_l2, irl_tol, irl_max_iter: options of :func:`rimeo_ppl.maxent_irl`.
    """

    _options: ClassVar[dict[str, Any]] = {
        "sampler": "exact",
        "num_samples": 200,
        "init_reliability": 0.9,
        "normalized": True,
        "irl_l2": 0.05,
        "horizon": None,
        "confidence_scale": 0.5,
        "irl_tol": 1e-7,
        "irl_max_iter": 200,
    }

    def __init__(self, mdp: TabularMDP, *, seed: int = 0, **options):
        if mdp.obs_features is None:
            raise MDPValidationError("mdp.obs_features", f"{type(self).__name__} needs an MDP "
                                     "with observation features psi [S, A, M]")
        super().__init__(mdp, seed=seed, **options)
        if self.options["sampler"] not in SAMPLERS:
            raise MDPValidationError("sampler", f"expected one of {SAMPLERS}",
                                     value=self.options["sampler"])
        self._psi = pair_obs_features(mdp)
        self._agreement = feature_agreement(self._psi)  # [P_g, P_o, M]

    # ------------------------------------------------------------ state
    def initial_state(self) -> dict[str, torch.Tensor]:
        mdp = self.mdp
        M, P, K = mdp.num_obs_features, mdp.num_pairs, mdp.num_reward_features
        init = torch.as_tensor(self.options["init_reliability"], dtype=mdp.dtype)
        rel = init.expand(M).clone() if init.dim() == 0 else init.clone()
        if rel.shape != (M,) or ((rel <= 0) | (rel >= 1)).any():
            raise MDPValidationError("init_reliability", f"expected a float or [{M}] in (0, 1)",
                                     value=self.options["init_reliability"])
        return {
            "horizon": torch.tensor(self.horizon_code(self.options["horizon"])),
            "num_sessions": torch.tensor(0),
            "num_trajectories": torch.tensor(0),
            "theta": torch.zeros(K, dtype=mdp.dtype),
            "reliability": rel,
            "feature_expectations": torch.zeros(K, dtype=mdp.dtype),
            "conf_sums": torch.zeros(P, dtype=mdp.dtype),
            "conf_counts": torch.zeros(P, dtype=mdp.dtype),
            **self._initial_obs_state(),
        }

    def _initial_obs_state(self) -> dict[str, torch.Tensor]:
        return {}

    @property
    def reliability(self) -> torch.Tensor:
        return self.state["reliability"]

    #: The observation model used for inference clips ``P*`` to ``[CLIP, 1 - CLIP]``: an
    #: estimate of exactly 1 (or 0) would make a flip of that feature impossible, and one
    #: real flip in later data would then be an impossible observation.  The reported
    #: reliability is the unclipped estimate.
    CLIP = 1e-4

    def observation_model(self, reliability: torch.Tensor | None = None) -> FeatureNoise:
        """The Eq. 6 observation model for ``reliability`` (default: the current ``P*``),
        clipped to ``[CLIP, 1 - CLIP]``."""
        rel = self.state["reliability"] if reliability is None else reliability
        return FeatureNoise(self._psi, rel.clamp(self.CLIP, 1 - self.CLIP),
                            normalized=self.options["normalized"])

    def _posterior(self, policy: torch.Tensor, obs_model, batch: ObservedBatch,
                   reliability: torch.Tensor | None = None):
        """Exact ground-truth posterior of an already validated batch; with
        ``reliability`` (and ``confidence_scale`` set) the confidences are evidence too."""
        hmm = pair_hmm(self.mdp, policy, obs_model)
        if reliability is not None:
            batch = batch.with_evidence(self.confidence_evidence(batch, reliability))
        return posterior_from_hmm(hmm, batch, self.mdp.num_states, self.mdp.num_actions)

    def confidence_evidence(self, batch: ObservedBatch, reliability: torch.Tensor):
        """``log N(log c_t; log k(o_t, g; P*), s^2)`` up to a constant, ``[N, T, P]``, or
        ``None`` without ``confidence_scale`` or for an observation model without an Eq. 6
        kernel (e.g. a known confusion matrix)."""
        sigma = self.options["confidence_scale"]
        model = self.observation_model(reliability)
        if sigma is None or not hasattr(model, "log_kernel"):
            return None
        logk = model.log_kernel(self.mdp).t()[batch.pairs]
        logc = batch.confidence.log().unsqueeze(-1)
        return -0.5 * ((logc - logk) / sigma) ** 2

    # ------------------------------------------------------------ session
    def _observation_step(self, batch: ObservedBatch, state: dict, posterior_prev,
                          conf: ConfidenceStats) -> tuple[torch.Tensor, dict, dict]:
        """Return the new reliability, the updated observation statistic and diagnostics."""
        raise NotImplementedError

    def _session(self, batch: ObservedBatch, trajectories: Sequence[Trajectory],
                 state: dict, generator: torch.Generator):
        opts = self.options
        N = batch.num_trajectories
        mdp = self.fix_horizon(batch, state)
        batch = replace(batch, scale=trajectory_feature_scale(mdp, batch.lengths))
        # 1. O-hat running sums (Eq. 7).
        conf = ConfidenceStats(state["conf_sums"], state["conf_counts"]).update(batch)
        # Posterior under the previous model (theta^{i-1}, P*_{1:i-1}).
        policy_prev = self.policy(state)
        post_prev = self._posterior(policy_prev, self.observation_model(state["reliability"]),
                                    batch, state["reliability"])
        # 2-3. Observation step -> P*_{1:i} -> observation model.
        rel, obs_state, obs_diag = self._observation_step(batch, state, post_prev, conf)
        obs_model = self.observation_model(rel)
        # 4. Posterior feature expectations under theta^{i-1} and the new model (Eq. 9).
        post = self._posterior(policy_prev, obs_model, batch, rel)
        phi_i = self._feature_expectations(post, batch, state, rel, generator)
        # 5. Cumulative expectations (Eq. 10).
        n_old = int(state["num_trajectories"])
        cum = (n_old * state["feature_expectations"] + N * phi_i) / (n_old + N)
        # 6. MaxEnt IRL (Eq. 5), warm-started from theta^{i-1}.
        irl = maxent_irl(mdp, cum, init=state["theta"], l2=opts["irl_l2"], tol=opts["irl_tol"],
                         max_iter=opts["irl_max_iter"])
        # Lemma 1's session log-likelihood under the new model.
        ll = self._posterior(irl.policy, obs_model, batch).log_likelihood
        new_state = dict(state)
        new_state.update(obs_state)
        new_state.update(
            num_trajectories=torch.tensor(n_old + N),
            theta=irl.theta,
            reliability=rel,
            feature_expectations=cum,
            conf_sums=conf.sums,
            conf_counts=conf.counts,
        )
        diagnostics = {"irl_error": irl.error, "irl_iterations": irl.iterations,
                       "irl_converged": irl.converged,
                       "log_likelihood_prev_model": float(post_prev.log_likelihood.mean()),
                       **obs_diag}
        policy = irl.policy[0] if irl.policy.dim() == 3 else irl.policy
        return new_state, {"theta": irl.theta, "policy": policy, "reliability": rel,
                           "log_likelihood": float(ll.mean()), "diagnostics": diagnostics}

    def _feature_expectations(self, post, batch: ObservedBatch, state: dict,
                              rel: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        sampler = self.options["sampler"]
        if sampler == "exact":
            return post.feature_expectations().mean
        if sampler == "ffbs":
            return post.sampled_feature_expectations(self.options["num_samples"],
                                                     generator=generator).mean
        from ..inference.mcmc import draw_ground_truth, posterior_feature_expectations

        pyro.set_rng_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=generator)))
        draws = draw_ground_truth(self.mdp, batch, theta=state["theta"], reliability=rel,
                                  num_draws=self.options["num_samples"],
                                  normalized=self.options["normalized"])
        return posterior_feature_expectations(self.mdp, draws, batch.scale)[0]


class RIMEO(RobustIncrementalLearner):
    """RIMEO (Arora, Doshi & Banerjee, CoRL 2022): MaxEnt observation model (Eqs. 7-8).

    Extra options:
        obs_objective: ``"lagrangian-gradient"`` (the paper's ``L'``), ``"penalty"`` (the
            authors' code) or ``"augmented-lagrangian"``; see
            :func:`rimeo_ppl.inference.observation.maxent_observation_step`.
        constraints: ``"cumulative"`` (default) or ``"session"`` (module docs).
        obs_options: keyword arguments for ``maxent_observation_step`` (default
            ``max_iter=100, max_escapes=0``: each session's solve is capped and skips the
            saddle-escape restarts; warm-started from the previous ``P*``, the next session
            goes on from where this one stopped.  Uncapped, a consistent but
            ill-conditioned program can take 10,000 iterations and 20 s in one session).
    """

    method = "rimeo"
    _options = {**RobustIncrementalLearner._options, "obs_objective": "lagrangian-gradient",
                "constraints": "cumulative", "targets": "estimate",
                "obs_options": {"max_iter": 100, "max_escapes": 0}}

    def _initial_obs_state(self):
        P = self.mdp.num_pairs
        return {"constraint_counts": torch.zeros(P, P, dtype=self.mdp.dtype),
                "constraint_conf_sums": torch.zeros(P, P, dtype=self.mdp.dtype)}

    def _observation_step(self, batch, state, posterior_prev, conf):
        # g-hat: per-step MAP of the posterior under the previous model (with the
        # confidence evidence when confidence_scale is set).
        g_hat = estimate_ground_truth(posterior_prev.pair_marginals, batch.mask, rule="map")
        P = self.mdp.num_pairs
        o = batch.pairs[batch.mask]
        g = g_hat[batch.mask]
        c = batch.confidence[batch.mask]
        flat = o * P + g
        session_counts = torch.zeros(P * P, dtype=self.mdp.dtype).index_add_(
            0, flat, torch.ones_like(c)).reshape(P, P)  # [o, g]
        session_sums = torch.zeros(P * P, dtype=self.mdp.dtype).index_add_(
            0, flat, c).reshape(P, P)
        mode = self.options["constraints"]
        if mode == "cumulative":
            counts = state["constraint_counts"] + session_counts
            sums = state["constraint_conf_sums"] + session_sums
        elif mode == "session":
            counts, sums = session_counts, session_sums
        else:
            raise MDPValidationError("constraints", "expected 'cumulative' or 'session'",
                                     value=mode)
        oi, gi = counts.nonzero(as_tuple=True)
        targets = self.options["targets"]
        if targets == "observation":  # Eq. 7 as written: O-hat(o), averaged over all steps
            target = conf.o_hat()[oi]
        elif targets == "estimate":  # O-hat restricted to the steps with this g-hat
            target = sums[oi, gi] / counts[oi, gi]
        else:
            raise MDPValidationError("targets", "expected 'observation' or 'estimate'",
                                     value=targets)
        cons = ObservationConstraints(self._agreement[gi, oi], target, counts[oi, gi])
        res = maxent_observation_step(cons, init=state["reliability"],
                                      objective=self.options["obs_objective"],
                                      **self.options["obs_options"])
        obs_state = {"constraint_counts": state["constraint_counts"] + session_counts,
                     "constraint_conf_sums": state["constraint_conf_sums"] + session_sums}
        diag = {"obs_max_residual": res.max_residual, "obs_consistent": res.consistent,
                "obs_converged": res.converged, "obs_iterations": res.iterations,
                "obs_constraints": int(oi.numel()),
                "g_hat_differs": float((g != o).to(torch.float64).mean())}
        return res.reliability, obs_state, diag


class RIFOM(RobustIncrementalLearner):
    """RIFOM (the paper's custom baseline): robust I2RL with a frequentist observation model
    (:class:`rimeo_ppl.inference.observation.FeatureFrequencyStats`: ground truth taken equal
    to the observation, running average of normalized feature frequencies)."""

    method = "rifom"
    _FIELDS = ("activations", "steps", "session_frequencies", "trajectories")

    def _initial_obs_state(self):
        stats = FeatureFrequencyStats.empty(self.mdp.num_obs_features)
        return {f"freq_{k}": getattr(stats, k) for k in self._FIELDS}

    def _observation_step(self, batch, state, posterior_prev, conf):
        stats = FeatureFrequencyStats(*(state[f"freq_{k}"] for k in self._FIELDS))
        stats = stats.update(batch, self._psi)
        rel = stats.reliability()
        return rel, {f"freq_{k}": getattr(stats, k) for k in self._FIELDS}, {}


class BayesianRIMEO(RobustIncrementalLearner):
    """Beyond the paper: a Bayesian learner of the reliabilities with a fixed-size posterior
    summary as its observation statistic.

    The model: ``p_j ~ Beta(prior)``; the ground truth and observations as in RIMEO's
    pair-HMM (Eq. 6 emissions); and, with ``confidence_scale = s`` set, each confidence
    score as a noisy reading of the Eq. 6 kernel, ``log c_t ~ N(log k(o_t, g_t; p), s^2)``
    (the scores "measure possible match with the unknown ground truth", Fig. 2).  Each
    session runs EM with the ground truth as the missing data:

    * E-step: responsibilities ``r_t(g)`` = the exact smoothing marginals under
      ``theta^{i-1}`` and the current ``p``, with the confidence likelihood of every step
      inside the forward-backward recursion (per-step evidence of the pair-HMM).
    * Statistics (added to the running totals, all of fixed size): Beta pseudo-counts
      ``alpha += E[#agree]``, ``beta += E[#disagree]`` per feature
      (:func:`~rimeo_ppl.inference.observation.expected_agreement_counts`; the exact
      conjugate update of the raw Eq. 6 kernel's complete-data likelihood), and, since
      ``log k`` is linear in ``u = (log p, log(1 - p))``, the quadratic form of the
      confidence term: ``Q = sum_t E[A_t A_t^T]`` ``[2M, 2M]`` and
      ``b = sum_t E[log c_t A_t]`` ``[2M]``, with ``A_t = (agree, disagree)`` indicators.
    * M-step: ``P*`` = the MAP of ``sum_j (alpha_j - 1) log p_j + (beta_j - 1) log(1 - p_j)
      - (u^T Q u - 2 b^T u) / (2 s^2)`` (L-BFGS over logits); with
      ``confidence_scale=None`` it is the Beta posterior mean (pure conjugate updates).

    The agreement counts say *which* features flip (as far as the posterior can tell from
    the dynamics and the policy), the confidences say *how much* noise there is overall;
    RIMEO's MaxEnt program only has the latter and spreads the deficit evenly.

    Extra options:
        prior: ``(alpha, beta)`` of the Beta prior on every reliability (default (8, 2):
            mean 0.8, worth ten observations; a ``beta`` of 1 puts the prior's mode at
            ``p = 1``, from which the MAP cannot tell a noiseless feature from an
            unobserved one).
        confidence_scale: ``s`` above (default 0.5, in log-confidence units), or ``None``.
        em_iterations: E/M passes over the session's data.
    """

    method = "rimeo-bayes"
    _options = {**RobustIncrementalLearner._options, "prior": (8.0, 2.0), "em_iterations": 3}

    def _initial_obs_state(self):
        a, b = self.options["prior"]
        M = self.mdp.num_obs_features
        prior = BetaReliability.prior(M, alpha=float(a), beta=float(b))
        return {"beta_alpha": prior.alpha, "beta_beta": prior.beta,
                "conf_quadratic": torch.zeros(2 * M, 2 * M, dtype=self.mdp.dtype),
                "conf_linear": torch.zeros(2 * M, dtype=self.mdp.dtype)}

    def initial_state(self):
        state = super().initial_state()
        state["reliability"] = BetaReliability(state["beta_alpha"], state["beta_beta"]).mean()
        return state

    def _confidence_statistics(self, resp, batch):
        o = batch.pairs[batch.mask]  # [n]
        r = resp[batch.mask]  # [n, P]
        agree = self._agreement[:, o, :].transpose(0, 1).to(self.mdp.dtype)  # [n, P, M]
        A = torch.cat([agree, 1.0 - agree], dim=-1)  # [n, P, 2M]
        Q = torch.einsum("npi,npj,np->ij", A, A, r)
        b = torch.einsum("npi,np,n->i", A, r, batch.confidence[batch.mask].log())
        return Q, b

    def _map(self, beta: BetaReliability, Q, b, init):
        sigma = self.options["confidence_scale"]
        z = torch.logit(init.clamp(1e-4, 1 - 1e-4)).clone().requires_grad_(True)
        opt = torch.optim.LBFGS([z], max_iter=200, tolerance_grad=1e-10,
                                tolerance_change=0.0, line_search_fn="strong_wolfe")
        am1, bm1 = beta.alpha - 1.0, beta.beta - 1.0
        logsig = torch.nn.functional.logsigmoid

        def closure():
            opt.zero_grad()
            lp, lq = logsig(z), logsig(-z)
            u = torch.cat([lp, lq])
            loss = -(am1 @ lp + bm1 @ lq) + (u @ Q @ u - 2 * b @ u) / (2 * sigma**2)
            loss.backward()
            return loss

        opt.step(closure)
        return torch.sigmoid(z.detach())

    def _observation_step(self, batch, state, posterior_prev, conf):
        base = BetaReliability(state["beta_alpha"], state["beta_beta"])
        use_conf = self.options["confidence_scale"] is not None
        post, rel = posterior_prev, state["reliability"]
        policy_prev = None
        n_iter = max(1, int(self.options["em_iterations"]))
        Q = state["conf_quadratic"]
        b = state["conf_linear"]
        for it in range(n_iter):
            resp = post.pair_marginals  # includes the confidence evidence when set
            counts = expected_agreement_counts(resp, batch.pairs, batch.mask, self._psi)
            updated = base.update(counts.agree, counts.disagree)
            if use_conf:
                dQ, db = self._confidence_statistics(resp, batch)
                Q, b = state["conf_quadratic"] + dQ, state["conf_linear"] + db
                rel = self._map(updated, Q, b, rel)
            else:
                rel = updated.mean()
            if it + 1 < n_iter:
                if policy_prev is None:
                    policy_prev = self.policy(state)
                post = self._posterior(policy_prev, self.observation_model(rel), batch, rel)
        return rel, {"beta_alpha": updated.alpha, "beta_beta": updated.beta,
                     "conf_quadratic": Q, "conf_linear": b}, {}
