"""Pyro MCMC for the RIMEO program: NUTS over the continuous latents with the ground truth
summed out, then ``infer_discrete`` draws of the ground truth (Section 5.1, Eq. 9).

:func:`run_mcmc` runs NUTS on the reliability ``p`` (and, for full Bayesian IRL, the reward
weights ``theta``) of :func:`rimeo_ppl.models.program.rimeo_model`, the ground truth
marginalized exactly by enumeration (``enumerate=True``) or by ``DiscreteHMM``
(:func:`~rimeo_ppl.models.program.rimeo_marginal_model`); then, for every posterior
sample, ground-truth draws from ``P(xi_g | xi_o; p, theta)`` by ``infer_discrete``
(:func:`draw_ground_truth`), whose feature counts average into Eq. 9's ``phi_hat``
integrated over the posterior of ``p``.  Diagnostics are Pyro's (``n_eff``, split
``r_hat``).

Pyro's enumeration needs the dense chain (:class:`~rimeo_ppl.models.program.DenseChain`,
``O(T P^2)``): this module is for MDPs with a few hundred valid pairs at most.  All
randomness comes from ``seed`` through :func:`rimeo_ppl.seeding.pyro_random_state`: the
caller's global generators are left as they were, and concurrent calls from several
threads run one after the other.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from pyro.infer import MCMC, NUTS, infer_discrete
from pyro.infer.mcmc.util import diagnostics as pyro_diagnostics
from torch.distributions import Distribution

from ..data import ObservedBatch
from ..errors import MCMCDiagnosticsWarning
from ..mdp import MDPValidationError, TabularMDP
from ..models.families import LearnableObservation
from ..models.pair_hmm import PairHMM, pair_hmm
from ..models.program import (
    DenseChain,
    _resolve,
    dense_chain,
    ground_truth_model,
    resolve_observed,
    rimeo_marginal_model,
    rimeo_model,
)
from ..planning import discounted_feature_counts, soft_policy
from ..seeding import Seed, pyro_random_state
from ..validate import positive_int
from .forward_backward import GroundTruthSamples
from .posterior import FeatureExpectations, log_likelihood

__all__ = [
    "MCMCResult",
    "QUANTILES",
    "beta_prior",
    "draw_ground_truth",
    "feature_expectations",
    "run_mcmc",
]

#: Quantiles reported by :attr:`MCMCResult.summary`.
QUANTILES = (0.05, 0.5, 0.95)
#: Split R-hat (Pyro's ``split_gelman_rubin``) needs at least this many samples per
#: chain; with fewer, ``run_mcmc`` reports NaN diagnostics and warns.
MIN_DIAGNOSTIC_SAMPLES = 4
#: Upper bound on ``draws * N * T * P`` (and ``draws * T * P^2``) per infer_discrete call.
_DRAW_CHUNK_ELEMENTS = 2**24


def beta_prior(mean: torch.Tensor, concentration: float) -> Distribution:
    """Independent ``Beta(c m, c (1 - m))`` per feature, event shape ``[M]``."""
    c = float(concentration)
    if not c > 0:
        raise MDPValidationError("concentration", "must be positive", value=concentration)
    return dist.Beta(c * mean, c * (1.0 - mean)).to_event(1)


def _stack(chains: list[DenseChain], shared_chain: bool, index: torch.Tensor) -> DenseChain:
    """Batch element ``b`` is ``chains[index[b]]``: initial and transitions as ``[B, 1, ...]``
    (the 1 lines up with the demonstrations plate; kept unbatched when they do not depend
    on the sample), emissions as ``[B, N, T, P]`` (they already carry the demonstrations)."""
    def st(name):
        return torch.stack([getattr(c, name) for c in chains]).index_select(0, index)

    c0 = chains[0]
    return DenseChain(c0.log_initial if shared_chain else st("log_initial").unsqueeze(1),
                      c0.log_transition if shared_chain else st("log_transition").unsqueeze(1),
                      st("log_emission"))


def _infer_discrete_pairs(chain: DenseChain, B: int, mask: torch.Tensor) -> torch.Tensor:
    """One ``infer_discrete`` (temperature 1) draw per batch element: ``[B, N, T]``."""
    N, T = mask.shape

    def model():
        with pyro.plate("posterior_draws", B, dim=-2):
            ground_truth_model(chain, mask)

    tr = poutine.trace(infer_discrete(model, first_available_dim=-3, temperature=1)
                       ).get_trace()
    return torch.stack([tr.nodes[f"g_{t}"]["value"].expand(B, N) for t in range(T)], -1)


def draw_ground_truth(hmm: PairHMM | list[PairHMM], trajectories, *,
                      num_samples: int = 1, seed: Seed = None) -> GroundTruthSamples:
    """Exact posterior draws ``xi_g ~ P(xi_g | xi_o)`` by Pyro's ``infer_discrete``.

    ``hmm`` is one pair-HMM (fixed parameters) or one per posterior sample (``B`` of
    them, sharing the MDP); each gets ``num_samples`` draws, sample-major (draw ``i`` uses
    sample ``i // num_samples``).  The draws come from the same program as
    :func:`~rimeo_ppl.models.program.rimeo_model`, with one extra plate over draws.
    """
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples <= 0:
        raise MDPValidationError("num_samples", "must be a positive int", value=num_samples)
    hmms = [hmm] if isinstance(hmm, PairHMM) else list(hmm)
    observed = resolve_observed(hmms[0].mdp, trajectories)
    T, N, P = observed.max_length, observed.num_trajectories, hmms[0].num_pairs
    shared = all(h.log_initial is hmms[0].log_initial and h.log_policy is hmms[0].log_policy
                 for h in hmms)
    per_call = max(1, _DRAW_CHUNK_ELEMENTS // (T * P * max(N, P)))
    total = len(hmms) * num_samples
    parts = []
    with torch.no_grad(), pyro_random_state(seed):
        for start in range(0, total, per_call):  # chunks of (sample, draw), sample-major
            sample = torch.arange(start, min(start + per_call, total)) // num_samples
            lo, hi = int(sample[0]), int(sample[-1]) + 1
            chain = _stack([dense_chain(h, T, observed) for h in hmms[lo:hi]], shared,
                           sample - lo)
            parts.append(_infer_discrete_pairs(chain, len(sample), observed.mask))
    return GroundTruthSamples.from_pairs(torch.cat(parts), hmms[0].pairs, observed.lengths)


def feature_expectations(hmm: PairHMM, trajectories, draws: GroundTruthSamples
                         ) -> FeatureExpectations:
    """Monte Carlo Eq. 9 from ground-truth draws (on ``hmm.mdp``'s scale)."""
    batch = resolve_observed(hmm.mdp, trajectories)
    return FeatureExpectations.from_draws(
        discounted_feature_counts(hmm.mdp, draws.pairs, batch.mask))


@dataclass(frozen=True)
class MCMCResult:
    """NUTS samples, ground-truth draws, Eq. 9 feature expectations and diagnostics.

    Attributes:
        samples: the latent sites, chains concatenated: ``"reliability"``
            ``[C * S, M]`` and/or ``"theta"`` ``[C * S, K]`` (``S = num_samples``).
        chain_samples: the same grouped by chain, ``[C, S, ...]``.
        reliability: ``[C * S, M]`` (the fixed value repeated when not latent).
        theta: ``[C * S, K]`` (the fixed value repeated when not latent).
        ground_truth: :class:`~rimeo_ppl.inference.forward_backward.GroundTruthSamples`,
            ``C * S * draws_per_sample`` draws, sample-major.
        feature_expectations: ``[K]`` posterior ``phi_hat`` (Eq. 9).
        trajectory_feature_expectations: ``[N, K]``.
        diagnostics: per latent site ``{"n_eff": ..., "r_hat": ...}``.
        summary: per latent site ``{"mean", "std", "5%", "50%", "95%", "n_eff", "r_hat"}``.
        divergences: divergent transitions per chain.
        acceptance_rate: mean acceptance probability per chain.
        seconds: wall time of the whole call; mcmc_seconds: of NUTS.
    """

    samples: dict[str, torch.Tensor]
    chain_samples: dict[str, torch.Tensor]
    reliability: torch.Tensor
    theta: torch.Tensor
    ground_truth: GroundTruthSamples
    feature_expectations: torch.Tensor
    trajectory_feature_expectations: torch.Tensor
    diagnostics: dict[str, dict[str, torch.Tensor]]
    summary: dict[str, dict[str, torch.Tensor]]
    divergences: tuple[int, ...]
    acceptance_rate: tuple[float, ...]
    num_chains: int
    num_samples: int
    warmup_steps: int
    draws_per_sample: int
    seconds: float
    mcmc_seconds: float
    #: Optional per-draw records (``None`` when :func:`run_mcmc` did not keep them):
    #: ``divergent`` ``[C, S]`` bool, ``log_likelihood`` ``[C, S, N]`` pointwise
    #: ``log P(xi_o^n | theta, p)``; :meth:`to_arviz` uses them when present.
    divergent: torch.Tensor | None = None
    log_likelihood: torch.Tensor | None = None

    @property
    def latent_sites(self) -> tuple[str, ...]:
        return tuple(self.samples)

    def pointwise_log_likelihood(self, mdp: TabularMDP, trajectories, *,
                                 obs_model_factory=None, normalized: bool = True
                                 ) -> torch.Tensor:
        """``[C, S, N]`` ``log P(xi_o^n | theta_cs, p_cs)`` of each demonstration at each
        posterior draw (the exact pair-HMM forward pass, Eq. 3 marginalized over the
        ground truth); ``mdp``, ``trajectories`` and the observation model as given to
        :func:`run_mcmc`."""
        from ..models.observation import FeatureNoise

        C, S = self.num_chains, self.num_samples
        theta = self.theta.reshape(C * S, -1)
        rel = self.reliability.reshape(C * S, -1)
        theta_varies = "theta" in self.samples
        policies = soft_policy(mdp, theta if theta_varies else theta[:1]).detach()
        factory = obs_model_factory or (lambda p: FeatureNoise(reliability=p,
                                                               normalized=normalized))
        # One exact forward pass per draw (the pair-HMM of each (theta, p)).
        batch = resolve_observed(mdp, trajectories)
        out = torch.stack([
            log_likelihood(pair_hmm(mdp, policies[i if theta_varies else 0], factory(rel[i])),
                           batch)
            for i in range(C * S)])
        return out.reshape(C, S, -1)

    def to_arviz(self, mdp: TabularMDP | None = None, trajectories=None, *,
                 obs_model_factory=None, normalized: bool = True, coords: dict | None = None):
        """An ``arviz.InferenceData`` with the groups ``posterior`` (every latent site,
        ``[chain, draw, ...]``; vector sites get the dimension ``reliability_dim`` /
        ``theta_dim``, named by ``mdp``'s feature names when given), ``sample_stats``
        (``log_likelihood``: the total over demonstrations per draw, ``diverging`` when
        recorded; per-chain ``divergences`` and ``acceptance_rate`` as attributes) and
        ``log_likelihood`` (``obs`` ``[chain, draw, demonstration]``, for
        ``arviz.loo`` / ``waic``).

        The pointwise log-likelihood is :attr:`log_likelihood` if recorded, else computed
        from ``mdp`` and ``trajectories`` (:meth:`pointwise_log_likelihood`); without
        them the ``log_likelihood`` group is left out.  Needs the optional extra
        ``arviz``.
        """
        from ..extras import require

        az = require("arviz", "arviz", "MCMCResult.to_arviz")

        C, S = self.num_chains, self.num_samples
        posterior = {k: v.detach().numpy() for k, v in self.chain_samples.items()}
        feature_names = {} if mdp is None else {"reliability": list(mdp.obs_feature_names),
                                                "theta": list(mdp.reward_feature_names)}
        dims, all_coords = {}, {}
        for site, values in posterior.items():
            if values.ndim == 3:  # [chain, draw, features]
                dims[site] = [f"{site}_dim"]
                names = feature_names.get(site, [])
                if len(names) == values.shape[-1]:
                    all_coords[f"{site}_dim"] = names
        all_coords.update(coords or {})
        loglik = self.log_likelihood
        if loglik is None and mdp is not None and trajectories is not None:
            loglik = self.pointwise_log_likelihood(mdp, trajectories,
                                                   obs_model_factory=obs_model_factory,
                                                   normalized=normalized)
        stats = {}
        if loglik is not None:
            loglik = loglik.detach().numpy()
            stats["log_likelihood"] = loglik.sum(-1)
            dims["obs"] = ["demonstration"]
        if self.divergent is not None:
            stats["diverging"] = self.divergent.detach().numpy().astype(bool)
        groups = {"posterior": posterior}
        if stats:
            groups["sample_stats"] = stats
        if loglik is not None:
            groups["log_likelihood"] = {"obs": loglik}
        try:  # arviz 0.x: one keyword per group
            idata = az.from_dict(**groups, coords=all_coords, dims=dims)
        except TypeError:  # arviz >= 1: a dict of groups
            idata = az.from_dict(groups, coords=all_coords, dims=dims)
        attrs = {"divergences_per_chain": list(self.divergences),
                 "acceptance_rate_per_chain": list(self.acceptance_rate),
                 "num_warmup": int(self.warmup_steps), "num_chains": C, "num_draws": S,
                 "inference_library": "pyro"}
        for group in groups:
            idata[group].attrs.update(attrs)
        return idata


def _summary(chain_samples: dict[str, torch.Tensor],
             diag: dict[str, dict[str, torch.Tensor]]) -> dict[str, dict[str, torch.Tensor]]:
    out = {}
    for name, v in chain_samples.items():
        flat = v.reshape(-1, *v.shape[2:])
        q = torch.quantile(flat, torch.tensor(QUANTILES, dtype=flat.dtype), dim=0)
        stats = {"mean": flat.mean(0), "std": flat.std(0)}
        stats.update({f"{round(100 * p):d}%": q[i] for i, p in enumerate(QUANTILES)})
        stats.update(diag[name])
        out[name] = stats
    return out


def _run_chains(model, args: tuple, model_kwargs: dict, num_chains: int, num_samples: int,
                warmup_steps: int, nuts: dict, progress_bar: bool):
    """NUTS chains one after another: their samples, divergence counts, acceptance rates
    and per-sample divergence flags."""
    chains, divergences, accept, divergent = [], [], [], []
    for _ in range(num_chains):
        mcmc = MCMC(NUTS(model, **nuts), num_samples=num_samples, warmup_steps=warmup_steps,
                    num_chains=1, disable_progbar=not progress_bar)
        mcmc.run(*args, **model_kwargs)
        chains.append({k: v.detach() for k, v in mcmc.get_samples().items()})
        d = mcmc.diagnostics() if num_samples >= MIN_DIAGNOSTIC_SAMPLES else {
            k: {"chain 0": v} for k, v in mcmc._diagnostics[0].items()}
        divergences.append(len(d["divergences"]["chain 0"]))
        flags = torch.zeros(num_samples, dtype=torch.bool)
        flags[torch.as_tensor(d["divergences"]["chain 0"], dtype=torch.long)] = True
        divergent.append(flags)
        accept.append(float(d["acceptance rate"]["chain 0"]))
    return chains, divergences, accept, divergent


def _chain_diagnostics(chain_samples: dict, num_samples: int) -> dict:
    """Pyro's n_eff and split R-hat per site; NaN (with a warning) below
    ``MIN_DIAGNOSTIC_SAMPLES``."""
    if num_samples >= MIN_DIAGNOSTIC_SAMPLES:
        return {k: dict(v) for k, v in pyro_diagnostics(chain_samples).items()}
    warnings.warn(MCMCDiagnosticsWarning(
        f"run_mcmc: num_samples={num_samples} is below {MIN_DIAGNOSTIC_SAMPLES}, the "
        "fewest split R-hat needs; n_eff and r_hat are NaN"), stacklevel=3)
    return {k: {"n_eff": torch.full(v.shape[2:], float("nan"), dtype=v.dtype),
                "r_hat": torch.full(v.shape[2:], float("nan"), dtype=v.dtype)}
            for k, v in chain_samples.items()}


def _sample_hmms(mdp: TabularMDP, spec, policy, theta: torch.Tensor, rel: torch.Tensor
                 ) -> list[PairHMM]:
    """The pair HMM of every posterior sample (``policy``: the fixed-theta one, shared)."""
    if policy is None:
        return [pair_hmm(mdp, p, spec.factory(r)) for p, r in zip(soft_policy(mdp, theta), rel)]
    base = pair_hmm(mdp, policy, spec.factory(rel[0]))
    return [PairHMM(base.log_initial, base.log_policy, base.transitions, spec.factory(r), mdp)
            for r in rel]


def run_mcmc(mdp: TabularMDP, trajectories: Sequence | ObservedBatch, *, theta,
             reliability=None, num_samples: int, warmup_steps: int, num_chains: int = 1,
             seed: Seed = 0, enumerate: bool = True, draws_per_sample: int = 1,
             obs_model_factory=None, normalized: bool = True,
             target_accept_prob: float = 0.8, max_tree_depth: int = 10,
             jit_compile: bool = False, progress_bar: bool = False,
             obs_model: LearnableObservation | None = None) -> MCMCResult:
    """NUTS over the continuous latents of the RIMEO program, then ground-truth draws.

    Args:
        mdp: the expert's MDP.
        trajectories: the session's noisy demonstrations (or an ``ObservedBatch``).
        theta: a fixed tensor ``[K]`` (RIMEO: the previous session's weights) or a prior
            over ``[K]`` (full Bayesian IRL).
        reliability: a prior over ``[0, 1]^M`` (default ``Beta(2, 1)`` per feature) or a
            fixed ``[M]``.  At least one of ``reliability`` and ``theta`` must be latent.
        num_samples, warmup_steps: per chain; num_chains: run one after another.
        seed: all randomness (:mod:`rimeo_ppl.seeding`): deterministic given an int.
        enumerate: enumerate the ground truth in the explicit program, or use the
            ``DiscreteHMM`` program; same target density.
        draws_per_sample: ``infer_discrete`` ground-truth draws per posterior sample.
        obs_model_factory, normalized: as in :func:`~rimeo_ppl.models.program.rimeo_model`.
        obs_model: a :class:`~rimeo_ppl.models.families.LearnableObservation` whose
            ``parameter_vector()`` NUTS samples (``reliability``: their prior, e.g. Beta
            priors on an asymmetric model's hit and false-alarm rates; sampled as the site
            ``"reliability"``); for families with few parameters.
        target_accept_prob, max_tree_depth, jit_compile, progress_bar: NUTS settings.
    """
    t0 = time.perf_counter()
    positive_int(num_samples, "num_samples")
    positive_int(warmup_steps, "warmup_steps", minimum=0)
    positive_int(num_chains, "num_chains")
    positive_int(draws_per_sample, "draws_per_sample")
    obs = resolve_observed(mdp, trajectories)
    policy = None
    if not isinstance(theta, Distribution):
        theta = mdp.check_theta(theta)
        policy = soft_policy(mdp, theta).detach()
    spec = _resolve(mdp, reliability, theta, policy, obs_model_factory, normalized, obs_model)
    rel_latent = isinstance(spec.reliability, Distribution)
    theta_latent = isinstance(spec.theta, Distribution)
    if not (rel_latent or theta_latent):
        raise MDPValidationError("reliability/theta", "both are fixed: there is no continuous "
                                 "latent for NUTS (use draw_ground_truth for the ground truth)")
    model = rimeo_model if enumerate else rimeo_marginal_model
    model_kwargs = dict(theta=spec.theta, reliability=spec.reliability, policy=policy,
                        obs_model_factory=obs_model_factory, normalized=normalized,
                        obs_model=obs_model)
    t_mcmc = time.perf_counter()
    with pyro_random_state(seed):
        chains, divergences, accept, divergent = _run_chains(
            model, (mdp, obs), model_kwargs, num_chains, num_samples, warmup_steps,
            dict(max_plate_nesting=1, target_accept_prob=target_accept_prob,
                 max_tree_depth=max_tree_depth, jit_compile=bool(jit_compile),
                 ignore_jit_warnings=True), progress_bar)
        draw_seed = int(torch.randint(0, 2**62, (1,)))
    mcmc_seconds = time.perf_counter() - t_mcmc

    chain_samples = {k: torch.stack([c[k] for c in chains]) for k in chains[0]}
    samples = {k: v.reshape(-1, *v.shape[2:]) for k, v in chain_samples.items()}
    diag = _chain_diagnostics(chain_samples, num_samples)
    total = num_chains * num_samples
    rel = samples["reliability"].to(mdp.dtype) if rel_latent else \
        spec.reliability.expand(total, -1)
    th = samples["theta"].to(mdp.dtype) if theta_latent else spec.theta.expand(total, -1)
    hmms = _sample_hmms(mdp, spec, policy if not theta_latent else None, th, rel)
    draws = draw_ground_truth(hmms, obs, num_samples=draws_per_sample, seed=draw_seed)
    fe = feature_expectations(hmms[0], obs, draws)
    with torch.no_grad():  # pointwise log P(xi_o^n | theta, p) of every posterior draw
        loglik = torch.stack([log_likelihood(h, obs) for h in hmms]).reshape(
            num_chains, num_samples, -1)
    return MCMCResult(
        samples=samples, chain_samples=chain_samples, reliability=rel, theta=th,
        ground_truth=draws, feature_expectations=fe.mean,
        trajectory_feature_expectations=fe.per_trajectory, diagnostics=diag,
        summary=_summary(chain_samples, diag), divergences=tuple(divergences),
        acceptance_rate=tuple(accept), num_chains=num_chains, num_samples=num_samples,
        warmup_steps=warmup_steps, draws_per_sample=draws_per_sample,
        seconds=time.perf_counter() - t0, mcmc_seconds=mcmc_seconds,
        divergent=torch.stack(divergent), log_likelihood=loglik)
