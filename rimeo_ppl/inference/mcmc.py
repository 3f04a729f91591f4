"""Pyro MCMC for the RIMEO program: NUTS over the continuous latents with the ground truth
summed out, then ``infer_discrete`` draws of the ground truth (the MCMC step of
Section 5.1, Eq. 9).

:func:`run_mcmc` runs NUTS on the reliability ``p`` (and, for full Bayesian IRL, the
reward weights ``theta``) of :func:`rimeo_ppl.models.program.rimeo_model`.  The ground
truth is marginalized exactly, either by enumeration (``enumerate=True``: the explicit
program, Pyro's ``TraceEinsumEvaluator`` potential, ``max_plate_nesting=1``) or in
closed form by ``DiscreteHMM`` (``enumerate=False``:
:func:`~rimeo_ppl.models.program.rimeo_marginal_model`).  Both give the same posterior.
For every posterior sample it then draws ground-truth trajectories from
``P(xi_g | xi_o; p, theta)`` (Eq. 9's posterior, ``pyro.infer.infer_discrete`` with
``temperature=1``, i.e. forward filtering, backward sampling), vectorized over all
samples, and averages their feature counts into the posterior feature expectations
``phi_hat`` of Eq. 9.

Chains run one after another in this process (deterministic; no multiprocessing), after a
single ``pyro.set_rng_seed(seed)``.  Diagnostics are Pyro's: ``n_eff`` and split-chain
``r_hat`` (:func:`pyro.infer.mcmc.util.diagnostics`; with one chain the chain is split in
halves, as Pyro does).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import pyro
import torch
from pyro import poutine
from pyro.infer import MCMC, NUTS, infer_discrete
from pyro.infer.mcmc.util import diagnostics as pyro_diagnostics
from torch.distributions import Distribution

from ..mdp import MDPValidationError, TabularMDP
from ..models.pair_hmm import ObservedBatch, PairHMM, pair_hmm
from ..models.program import (
    _resolve,
    ground_truth_model,
    resolve_observed,
    rimeo_marginal_model,
    rimeo_model,
)
from ..planning import soft_policy

__all__ = [
    "GroundTruthDraws",
    "MCMCResult",
    "QUANTILES",
    "draw_ground_truth",
    "posterior_feature_expectations",
    "run_mcmc",
]

#: Quantiles reported by :attr:`MCMCResult.summary`.
QUANTILES = (0.05, 0.5, 0.95)
#: Upper bound on ``draws * N * P * P`` elements per vectorized infer_discrete call.
_DRAW_CHUNK_ELEMENTS = 2**24


# ---------------------------------------------------------------------- ground-truth draws
@dataclass(frozen=True)
class GroundTruthDraws:
    """Posterior draws of the ground truth, ``D`` of them for ``N`` demonstrations.

    Attributes:
        pairs: ``[D, N, T]`` pair indices (0 where padded).
        states, actions: ``[D, N, T]`` (0 where padded).
        mask: ``[N, T]`` bool, True on real steps.
    """

    pairs: torch.Tensor
    states: torch.Tensor
    actions: torch.Tensor
    mask: torch.Tensor


@dataclass(frozen=True)
class _BatchedChain:
    """Pair-HMM tensors for ``B`` parameter samples, batched tensors shaped ``[B, 1, ...]``
    (the ``1`` lines up with the "demonstrations" plate)."""

    hmm: PairHMM
    chain_batched: bool  # initial/transition batched (latent theta), else shared
    time_indexed: bool
    generative: bool

    def _map(self, fn) -> _BatchedChain:
        h = self.hmm
        chain = fn if self.chain_batched else (lambda x: x)
        return _BatchedChain(PairHMM(chain(h.log_initial), chain(h.log_transition),
                                     fn(h.log_emission), h.pairs, h.features, h.discount),
                             self.chain_batched, self.time_indexed, self.generative)

    def __getitem__(self, sl: slice) -> _BatchedChain:
        return self._map(lambda x: x[sl])

    def repeat_interleave(self, k: int) -> _BatchedChain:
        return self if k == 1 else self._map(lambda x: x.repeat_interleave(k, dim=0))


def _batched_chain(mdp: TabularMDP, spec, reliability: torch.Tensor,
                   theta: torch.Tensor | None) -> _BatchedChain:
    """The chain for ``reliability`` ``[B, M]`` and ``theta`` ``[B, K]`` (or ``None``: the
    fixed theta of ``spec``).

    Fixed theta: the chain is shared and only the emission is batched (one vectorized
    ``log_matrix`` when the observation model takes a batch of reliabilities, as
    ``FeatureNoise`` does).  Latent theta: ``soft_policy`` is batched and
    :func:`~rimeo_ppl.models.pair_hmm.pair_hmm`, which takes one policy, is called per
    sample.  The pair-HMM tensors are always pair_hmm's, never rebuilt.
    """
    B = reliability.shape[0]
    if theta is None:
        policy = spec.policy if spec.policy is not None else soft_policy(mdp, spec.theta)
        obs_model = spec.factory(reliability)
        hmm = pair_hmm(mdp, policy, obs_model)
        em = hmm.log_emission
        if em.shape != (B, hmm.num_pairs, hmm.num_pairs):  # factory without batch support
            em = torch.stack([spec.factory(r).log_matrix(mdp) for r in reliability])
        return _BatchedChain(PairHMM(hmm.log_initial, hmm.log_transition, em.unsqueeze(1),
                                     hmm.pairs, hmm.features, hmm.discount),
                             False, hmm.time_indexed, obs_model.generative)
    policies = soft_policy(mdp, theta)  # [B, (H,) S, A], vectorized planning
    obs_models = [spec.factory(r) for r in reliability]
    hmms = [pair_hmm(mdp, policies[b], obs_models[b]) for b in range(B)]
    h0 = hmms[0]
    return _BatchedChain(PairHMM(torch.stack([h.log_initial for h in hmms]).unsqueeze(1),
                                 torch.stack([h.log_transition for h in hmms]).unsqueeze(1),
                                 torch.stack([h.log_emission for h in hmms]).unsqueeze(1),
                                 h0.pairs, h0.features, h0.discount),
                         True, h0.time_indexed, obs_models[0].generative)


def _infer_discrete_pairs(chain: _BatchedChain, B: int, obs: ObservedBatch) -> torch.Tensor:
    """One ``infer_discrete`` (temperature 1) draw per batch element: ``[B, N, T]``."""
    N, T = obs.mask.shape

    def model():
        with pyro.plate("posterior_draws", B, dim=-2):
            ground_truth_model(chain.hmm, obs.mask, obs.pairs, generative=chain.generative,
                               time_indexed=chain.time_indexed)

    sampler = infer_discrete(model, first_available_dim=-3, temperature=1)
    tr = poutine.trace(sampler).get_trace()
    g = torch.stack([tr.nodes[f"g_{t}"]["value"].expand(B, N) for t in range(T)], -1)
    return g.masked_fill(~obs.mask, 0)


def draw_ground_truth(mdp: TabularMDP, observed, *, theta, reliability,
                      num_draws: int = 1, policy: torch.Tensor | None = None,
                      obs_model_factory=None, normalized: bool = True) -> GroundTruthDraws:
    """Exact posterior draws ``xi_g ~ P(xi_g | xi_o; p, theta)`` with ``infer_discrete``.

    ``reliability`` is ``[M]`` or ``[B, M]`` (e.g. ``B`` posterior samples) and ``theta``
    ``[K]`` (fixed, shared) or ``[B, K]``; each of the ``B`` parameter samples gets
    ``num_draws`` draws, returned sample-major: draw ``i`` uses sample ``i // num_draws``.
    The draws come from :func:`~rimeo_ppl.models.program.ground_truth_model`, the same
    chain as :func:`~rimeo_ppl.models.program.rimeo_model`, with one extra plate over
    draws; uses the global torch RNG (``pyro.set_rng_seed`` for reproducibility).
    """
    if isinstance(num_draws, bool) or not isinstance(num_draws, int) or num_draws <= 0:
        raise MDPValidationError("num_draws", "must be a positive int", value=num_draws)
    if isinstance(reliability, Distribution) or isinstance(theta, Distribution):
        raise MDPValidationError("reliability/theta", "draw_ground_truth needs parameter "
                                 "values (tensors), not priors")
    obs = resolve_observed(mdp, observed)
    rel = torch.as_tensor(reliability, dtype=mdp.dtype)
    th = torch.as_tensor(theta, dtype=mdp.dtype)
    if rel.dim() not in (1, 2) or th.dim() not in (1, 2):
        raise MDPValidationError("reliability/theta", "expected [M] or [B, M] and [K] or "
                                 "[B, K]", value=(tuple(rel.shape), tuple(th.shape)))
    rel_b = rel if rel.dim() == 2 else rel.unsqueeze(0)
    theta_latent = th.dim() == 2
    if theta_latent and policy is not None:
        raise MDPValidationError("policy", "a precomputed policy needs one fixed theta [K]")
    if theta_latent and th.shape[0] != rel_b.shape[0]:
        if rel.dim() == 1:
            rel_b = rel_b.expand(th.shape[0], -1)
        else:
            raise MDPValidationError("theta", f"expected {rel_b.shape[0]} samples like "
                                     "reliability", value=tuple(th.shape))
    # Validate one sample of each through the program's own checks.
    spec = _resolve(mdp, rel_b[0], th[0] if theta_latent else th, policy, obs_model_factory,
                    normalized)
    chain = _batched_chain(mdp, spec, rel_b, th if theta_latent else None)
    chain = chain.repeat_interleave(num_draws)  # sample-major
    D = rel_b.shape[0] * num_draws
    P = mdp.num_pairs
    chunk = max(1, _DRAW_CHUNK_ELEMENTS // (obs.num_trajectories * P * P))
    parts = []
    with torch.no_grad():
        for start in range(0, D, chunk):
            sl = slice(start, min(D, start + chunk))
            parts.append(_infer_discrete_pairs(chain[sl], sl.stop - sl.start, obs))
    pairs = torch.cat(parts)
    states = mdp.valid_pairs[pairs, 0].masked_fill(~obs.mask, 0)
    actions = mdp.valid_pairs[pairs, 1].masked_fill(~obs.mask, 0)
    return GroundTruthDraws(pairs, states, actions, obs.mask)


def posterior_feature_expectations(mdp: TabularMDP, draws: GroundTruthDraws,
                                   scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Monte Carlo Eq. 9 from ground-truth draws.

    Per demonstration ``n``: ``E[f(xi_g)] * scale_n`` with
    ``f(xi) = sum_t gamma^t phi(s_t, a_t)`` over its real steps and ``scale`` from
    :func:`rimeo_ppl.planning.trajectory_feature_scale` (``ObservedBatch.scale``);
    returns (the average over demonstrations ``[K]``, the per-demonstration ``[N, K]``).
    """
    T = draws.mask.shape[1]
    disc = (mdp.discount ** torch.arange(T, dtype=mdp.dtype)) * draws.mask.to(mdp.dtype)
    phi = mdp.reward_features[draws.states, draws.actions]  # [D, N, T, K]
    counts = torch.einsum("dntk,nt->dnk", phi, disc) * scale[:, None]
    per_traj = counts.mean(0)
    return per_traj.mean(0), per_traj


# ---------------------------------------------------------------------- NUTS
@dataclass(frozen=True)
class MCMCResult:
    """NUTS samples, ground-truth draws, Eq. 9 feature expectations and diagnostics.

    Attributes:
        samples: the latent sites, chains concatenated: ``"reliability"``
            ``[C * S, M]`` and/or ``"theta"`` ``[C * S, K]`` (``S = num_samples``).
        chain_samples: the same grouped by chain, ``[C, S, ...]``.
        reliability: ``[C * S, M]`` (the fixed value repeated when not latent).
        theta: ``[C * S, K]`` (the fixed value repeated when not latent).
        ground_truth: :class:`GroundTruthDraws` with ``D = C * S * draws_per_sample``
            draws, sample-major (draw ``i`` from posterior sample ``i // draws_per_sample``).
        feature_expectations: ``[K]`` posterior ``phi_hat`` (Eq. 9), scaled per
            demonstration by ``ObservedBatch.scale``.
        trajectory_feature_expectations: ``[N, K]``.
        diagnostics: per latent site ``{"n_eff": [...], "r_hat": [...]}`` (Pyro's
            effective sample size and split Gelman-Rubin over all chains).
        summary: per latent site ``{"mean", "std", "5%", "50%", "95%", "n_eff", "r_hat"}``.
        divergences: number of divergent transitions per chain.
        acceptance_rate: mean acceptance probability per chain.
        seconds: wall time of the whole call; mcmc_seconds: of NUTS (warmup + sampling).
    """

    samples: dict[str, torch.Tensor]
    chain_samples: dict[str, torch.Tensor]
    reliability: torch.Tensor
    theta: torch.Tensor
    ground_truth: GroundTruthDraws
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
        from ..inference.posterior import ground_truth_posterior
        from ..models.observation import FeatureNoise

        C, S = self.num_chains, self.num_samples
        theta = self.theta.reshape(C * S, -1)
        rel = self.reliability.reshape(C * S, -1)
        theta_varies = "theta" in self.samples
        policies = soft_policy(mdp, theta if theta_varies else theta[:1]).detach()
        factory = obs_model_factory or (lambda p: FeatureNoise(reliability=p,
                                                               normalized=normalized))
        # One exact forward pass per draw (the pair-HMM of each (theta, p)).
        out = torch.stack([
            ground_truth_posterior(mdp, policies[i if theta_varies else 0], factory(rel[i]),
                                   trajectories).log_likelihood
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


def _positive_int(x, field: str, allow_zero: bool = False) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or x < (0 if allow_zero else 1):
        raise MDPValidationError(field, "must be a " + ("non-negative" if allow_zero
                                                         else "positive") + " int", value=x)
    return x


def run_mcmc(mdp: TabularMDP, trajectories: Sequence | ObservedBatch, *, theta,
             reliability=None, num_samples: int, warmup_steps: int, num_chains: int = 1,
             seed: int = 0, enumerate: bool = True, draws_per_sample: int = 1,
             obs_model_factory=None, normalized: bool = True,
             target_accept_prob: float = 0.8, max_tree_depth: int = 10,
             jit_compile: bool = False, progress_bar: bool = False) -> MCMCResult:
    """NUTS over the continuous latents of the RIMEO program, then ground-truth draws.

    Args:
        mdp: the expert's MDP.
        trajectories: the session's noisy demonstrations (or an ``ObservedBatch``).
        theta: a fixed tensor ``[K]`` (RIMEO: the previous session's weights; its soft
            policy is computed once) or a prior over ``[K]`` (full Bayesian IRL, e.g.
            :func:`~rimeo_ppl.models.program.default_theta_prior`).
        reliability: a prior over ``[0, 1]^M`` (default ``Beta(2, 1)`` per feature) or a
            fixed tensor ``[M]``; see :func:`~rimeo_ppl.models.program.rimeo_model`.
            At least one of ``reliability`` and ``theta`` must be latent.
        num_samples, warmup_steps: per chain.
        num_chains: chains, run sequentially.
        seed: ``pyro.set_rng_seed(seed)`` once before the first chain: results are
            deterministic given the seed.
        enumerate: ``True``: enumerate the ground truth in the explicit program;
            ``False``: the ``DiscreteHMM`` program.  Same target density.
        draws_per_sample: ``infer_discrete`` ground-truth draws per posterior sample.
        obs_model_factory, normalized: as in :func:`rimeo_model`.
        target_accept_prob, max_tree_depth: NUTS settings.
        jit_compile: trace the potential with the PyTorch JIT (Pyro's ``jit_compile``;
            tracer warnings silenced).  Same samples for the same seed; on onion sorting
            (2 demonstrations of 3 steps) about 1.5x less CPU time with ``DiscreteHMM``
            and 2.3x with enumeration over a 300-iteration run, compilation included.
            (torch 2.13 warns that ``torch.jit.trace``, which Pyro uses, is deprecated.)
        progress_bar: show Pyro's progress bar (off by default).
    """
    t0 = time.perf_counter()
    _positive_int(num_samples, "num_samples")
    _positive_int(warmup_steps, "warmup_steps", allow_zero=True)
    _positive_int(num_chains, "num_chains")
    _positive_int(draws_per_sample, "draws_per_sample")
    obs = resolve_observed(mdp, trajectories)
    policy = None
    if not isinstance(theta, Distribution):
        theta = mdp.check_theta(theta)
        policy = soft_policy(mdp, theta).detach()
    spec = _resolve(mdp, reliability, theta, policy, obs_model_factory, normalized)
    rel_latent = isinstance(spec.reliability, Distribution)
    theta_latent = isinstance(spec.theta, Distribution)
    if not (rel_latent or theta_latent):
        raise MDPValidationError("reliability/theta", "both are fixed: there is no continuous "
                                 "latent for NUTS (use draw_ground_truth for the ground truth)")
    model = rimeo_model if enumerate else rimeo_marginal_model
    model_kwargs = dict(theta=spec.theta, reliability=spec.reliability, policy=policy,
                        obs_model_factory=obs_model_factory, normalized=normalized)

    pyro.set_rng_seed(seed)
    chains: list[dict[str, torch.Tensor]] = []
    divergences, accept = [], []
    t_mcmc = time.perf_counter()
    for _ in range(num_chains):
        kernel = NUTS(model, max_plate_nesting=1, target_accept_prob=target_accept_prob,
                      max_tree_depth=max_tree_depth, jit_compile=bool(jit_compile),
                      ignore_jit_warnings=True)
        mcmc = MCMC(kernel, num_samples=num_samples, warmup_steps=warmup_steps,
                    num_chains=1, disable_progbar=not progress_bar)
        mcmc.run(mdp, obs, **model_kwargs)
        chains.append({k: v.detach() for k, v in mcmc.get_samples().items()})
        d = mcmc.diagnostics()
        divergences.append(len(d["divergences"]["chain 0"]))
        accept.append(float(d["acceptance rate"]["chain 0"]))
    mcmc_seconds = time.perf_counter() - t_mcmc

    chain_samples = {k: torch.stack([c[k] for c in chains]) for k in chains[0]}
    samples = {k: v.reshape(-1, *v.shape[2:]) for k, v in chain_samples.items()}
    diag = {k: dict(v) for k, v in pyro_diagnostics(chain_samples).items()}
    total = num_chains * num_samples
    rel = samples["reliability"] if rel_latent else spec.reliability.expand(total, -1)
    th = samples["theta"] if theta_latent else spec.theta.expand(total, -1)

    draws = draw_ground_truth(mdp, obs, theta=th if theta_latent else spec.theta,
                              reliability=rel, num_draws=draws_per_sample, policy=policy,
                              obs_model_factory=obs_model_factory, normalized=normalized)
    phi_hat, per_traj = posterior_feature_expectations(mdp, draws, obs.scale)
    return MCMCResult(
        samples=samples, chain_samples=chain_samples, reliability=rel, theta=th,
        ground_truth=draws, feature_expectations=phi_hat,
        trajectory_feature_expectations=per_traj, diagnostics=diag,
        summary=_summary(chain_samples, diag), divergences=tuple(divergences),
        acceptance_rate=tuple(accept), num_chains=num_chains, num_samples=num_samples,
        warmup_steps=warmup_steps, draws_per_sample=draws_per_sample,
        seconds=time.perf_counter() - t0, mcmc_seconds=mcmc_seconds)
