"""The RIMEO generative program in Pyro: priors, the ground-truth chain and the noisy
observations (Sections 3.1 and 4 of the paper).

One demonstration session is generated as::

    reliability ~ Beta(2, 1) per observation feature            (p_j = P(psi_j), Eq. 6)
    theta       fixed, or ~ a prior (full Bayesian IRL)
    pi          = soft_policy(mdp, theta)                       (MaxEnt policy, Eq. 5)
    for each demonstration n (pyro.plate "demonstrations"):
        g_0     ~ Categorical(P(g_0) = p0(s) pi(a | s))
        g_{t+1} ~ Categorical(T(s' | s, a) pi(a' | s'))          (pyro.markov over t)
        o_t     ~ Categorical(P(o | g_t))                       (Eqs. 2, 6; Eq. 3 by the
                                                                 conditional independence)

The chain comes from :func:`rimeo_ppl.models.pair_hmm.pair_hmm`, in its dense form
(:class:`DenseChain`: ``[T - 1, P, P]`` transitions, per-step emission factors
``[N, T, P]``): Pyro's enumeration and ``DiscreteHMM`` need dense transitions, so the
program is for MDPs with a few hundred pairs at most (the exact posterior of
:mod:`rimeo_ppl.inference` has no such limit).  Observations condition the program
through per-step factors ``log P(o_t (, c_t) | g)`` of the observation model, so any
model (the raw Eq. 6 kernel, or the confidences as evidence) conditions it the same way.
Any learnable family (:mod:`rimeo_ppl.models.families`: Eq. 6, asymmetric, pair
confusion, calibrated scores) is passed as ``obs_model=``; ``reliability`` is then the
value or the prior (a sample site, for NUTS) of its parameter vector.

Two likelihoods of the same program:

* :func:`rimeo_model` samples every ``g_t`` explicitly.  Its sites carry
  ``infer={"enumerate": "parallel"}``, so ``TraceEnum_ELBO``, NUTS (through its
  ``TraceEinsumEvaluator`` potential) and ``infer_discrete`` sum the ground truth out
  exactly, like ``model_1`` of Pyro's ``examples/hmm.py``; it also runs forward
  (:func:`prior_predictive`).
* :func:`rimeo_marginal_model` scores the observations with
  ``pyro.distributions.DiscreteHMM`` (ground truth marginalized in closed form): no
  discrete sites, so NUTS needs no enumeration.

Ragged demonstrations are padded to the longest one; the observation of a padded step
contributes a log-factor 0.  The hidden chain runs on through padded steps, unmasked: its
transition rows sum to one, so marginalizing steps that emit nothing changes nothing
(and masking enumerated sites would be wrong under NUTS, see
:func:`ground_truth_model`).

**DiscreteHMM's initial-state convention.**  In Pyro, ``initial_logits`` is the
distribution of a state *before* the first observation: ``DiscreteHMM`` applies one
transition before emitting ``value[..., 0]``.  :func:`discrete_hmm` therefore gives it
``T`` transition matrices whose first one has every row equal to ``log P(g_0)`` (so the
state at "time -1" is irrelevant; its ``initial_logits`` are uniform) followed by the
``T - 1`` pair transitions.  Passing ``log P(g_0)`` as ``initial_logits`` with ``T - 1``
transitions would be off by one step.

Running forward (generation) needs a normalized model: the observation sites are then
``Categorical`` draws from the dense ``[P, P]`` matrix of the observation model.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import pyro
import pyro.distributions as dist
import torch
from pyro import poutine
from pyro.ops.indexing import Vindex
from torch.distributions import Distribution

from ..data import NoisyTrajectory, ObservedBatch, Trajectory, observed_batch
from ..mdp import DTYPE, MDPValidationError, TabularMDP, as_tensor, mdp_type_error
from ..planning import soft_policy
from ..seeding import Seed, pyro_random_state
from .families import LearnableObservation
from .observation import FeatureNoise, ObservationModel
from .pair_hmm import PairHMM, emission_log_probs, pair_hmm

__all__ = [
    "DEFAULT_RELIABILITY_CONCENTRATION",
    "DenseChain",
    "PriorPredictive",
    "default_reliability_prior",
    "default_theta_prior",
    "dense_chain",
    "discrete_hmm",
    "ground_truth_model",
    "prior_predictive",
    "resolve_observed",
    "rimeo_marginal_model",
    "rimeo_model",
]

#: ``(a, b)`` of the default ``Beta(a, b)`` prior on each feature reliability ``p_j``.
#: ``Beta(2, 1)`` has density ``2 p``: mean 2/3, ``P(p_j > 1/2) = 3/4``.  It encodes the
#: one thing known a priori about a perception pipeline, that a feature is more often
#: perceived correctly than flipped (which also breaks the near-symmetry between
#: ``p_j`` and ``1 - p_j`` of a binary feature), and is otherwise weak: one pseudo-count.
DEFAULT_RELIABILITY_CONCENTRATION = (2.0, 1.0)

ObsModelFactory = Callable[[torch.Tensor], ObservationModel]


def default_reliability_prior(num_features: int) -> Distribution:
    """``Beta(2, 1)`` independently per observation feature, event shape ``[M]``."""
    if int(num_features) <= 0:
        raise MDPValidationError("reliability", "the default prior needs observation "
                                 "features (mdp.obs_features)", value=num_features)
    a, b = DEFAULT_RELIABILITY_CONCENTRATION
    return dist.Beta(torch.tensor(a, dtype=DTYPE),
                     torch.tensor(b, dtype=DTYPE)).expand([int(num_features)]).to_event(1)


def default_theta_prior(num_features: int, scale: float = 1.0) -> Distribution:
    """``Normal(0, scale)`` independently per reward feature (full Bayesian IRL), ``[K]``."""
    return dist.Normal(torch.tensor(0.0, dtype=DTYPE),
                       torch.tensor(float(scale), dtype=DTYPE)
                       ).expand([int(num_features)]).to_event(1)


# ---------------------------------------------------------------------- validation
def _bounds_in_unit_interval(support) -> bool:
    while hasattr(support, "base_constraint"):  # constraints.independent(...)
        support = support.base_constraint
    lo = getattr(support, "lower_bound", None)
    hi = getattr(support, "upper_bound", None)
    if lo is None or hi is None:
        return False
    return bool(torch.all(torch.as_tensor(lo) >= 0)) and bool(torch.all(torch.as_tensor(hi) <= 1))


@dataclass(frozen=True)
class _Spec:
    """Validated arguments of one program (cheap: rebuilt at every model call)."""

    reliability: torch.Tensor | Distribution
    theta: torch.Tensor | Distribution
    policy: torch.Tensor | None
    factory: ObsModelFactory


def _resolve(mdp: TabularMDP, reliability, theta, policy, obs_model_factory,
             normalized: bool, obs_model: LearnableObservation | None = None) -> _Spec:
    """Check a program's arguments once: the observation model (a factory of its
    parameters), the value or prior of those parameters, and theta (with ``policy``)."""
    if not isinstance(mdp, TabularMDP):
        raise mdp_type_error(mdp)
    factory, size, unit = _observation_factory(mdp, obs_model_factory, normalized, obs_model)
    if reliability is None:
        reliability = _default_parameters(size, obs_model)
    return _Spec(_check_parameters(reliability, size, unit), _check_theta(mdp, theta, policy),
                 policy, factory)


def _observation_factory(mdp: TabularMDP, obs_model_factory, normalized: bool,
                         obs_model) -> tuple[ObsModelFactory, int | None, bool]:
    """``(parameters -> ObservationModel, their number or None if unknown, whether they
    lie in [0, 1])``: Eq. 6 on ``mdp.obs_features`` by default, a family's
    ``with_parameter_vector``, or the user's factory."""
    if obs_model is not None:
        if not isinstance(obs_model, LearnableObservation):
            raise MDPValidationError("obs_model", "expected a LearnableObservation",
                                     value=type(obs_model).__name__)
        if obs_model_factory is not None or normalized is not True:
            raise MDPValidationError("obs_model", "give obs_model alone (not with "
                                     "obs_model_factory or normalized)")
        vector = obs_model.parameter_vector().detach()
        unit = bool(((vector >= 0) & (vector <= 1)).all())
        return obs_model.with_parameter_vector, int(vector.numel()), unit
    if obs_model_factory is None:
        psi = mdp.obs_features

        def factory(p):
            return FeatureNoise(psi, p, normalized=normalized)

        return factory, mdp.num_obs_features, True
    if not callable(obs_model_factory):
        raise MDPValidationError("obs_model_factory", "expected a callable "
                                 "reliability -> ObservationModel",
                                 value=type(obs_model_factory).__name__)
    if normalized is not True:
        raise MDPValidationError("normalized", "applies to the default FeatureNoise "
                                 "factory only; configure obs_model_factory instead",
                                 value=normalized)
    return obs_model_factory, None, True


def _default_parameters(size: int | None, obs_model):
    """The default ``reliability``: a family's own parameters (fixed), else the prior
    :func:`default_reliability_prior` of Eq. 6."""
    if obs_model is not None:
        return obs_model.parameter_vector().detach()
    if size is None:
        raise MDPValidationError("reliability", "pass a prior or a value when using a "
                                 "custom obs_model_factory")
    return default_reliability_prior(size)


def _check_parameters(reliability, size: int | None, unit: bool):
    """A prior with event shape ``[size]`` (support in ``[0, 1]`` when ``unit``), or a
    fixed vector ``[size]`` (in ``[0, 1]`` when ``unit``)."""
    want = "K" if size is None else size
    if isinstance(reliability, Distribution):
        if reliability.batch_shape != torch.Size() or len(reliability.event_shape) != 1 or (
                size is not None and reliability.event_shape[0] != size):
            raise MDPValidationError(
                "reliability", f"a prior must have batch_shape () and event_shape "
                f"[{want}] (e.g. Beta(2, 1).expand([{want}]).to_event(1))",
                value=(tuple(reliability.batch_shape), tuple(reliability.event_shape)))
        if unit and not _bounds_in_unit_interval(reliability.support):
            raise MDPValidationError("reliability", f"a prior must have support in "
                                     f"[0, 1]^{want} (Beta, Uniform(0, 1), ...)",
                                     value=reliability.support)
        return reliability
    p = as_tensor(reliability, "reliability")
    if p.dim() != 1 or (size is not None and p.shape[0] != size):
        raise MDPValidationError("reliability", f"a fixed value must have shape [{want}]",
                                 value=tuple(p.shape))
    bad = ~torch.isfinite(p) | (((p < 0) | (p > 1)) if unit else False)
    if bad.any():
        j = int(bad.nonzero()[0, 0])
        raise MDPValidationError("reliability", "must lie in [0, 1]" if unit else
                                 "must be finite", j, float(p[j]))
    return p


def _check_theta(mdp: TabularMDP, theta, policy):
    """A prior over ``[K]`` (then no precomputed ``policy``) or a fixed ``[K]``."""
    K = mdp.num_reward_features
    if isinstance(theta, Distribution):
        if theta.batch_shape != torch.Size() or tuple(theta.event_shape) != (K,):
            raise MDPValidationError(
                "theta", f"a prior must have batch_shape () and event_shape [{K}] (e.g. "
                "Normal(0, 1).expand([K]).to_event(1))",
                value=(tuple(theta.batch_shape), tuple(theta.event_shape)))
        if policy is not None:
            raise MDPValidationError("policy", "a precomputed policy needs a fixed theta, "
                                     "not a prior")
        return theta
    if theta is None:
        raise MDPValidationError("theta", "is required: a tensor [K] (fixed reward "
                                 "weights) or a prior distribution over [K]")
    theta = mdp.check_theta(theta)
    if theta.dim() != 1:
        raise MDPValidationError("theta", f"expected shape [{K}]", value=tuple(theta.shape))
    return theta


def resolve_observed(mdp: TabularMDP, trajectories) -> ObservedBatch:
    """An :class:`ObservedBatch` from a list of (noisy) trajectories, or as given."""
    if isinstance(trajectories, ObservedBatch):
        return trajectories
    return observed_batch(mdp, trajectories)


def _forward_mask(mdp: TabularMDP, num_trajectories, length) -> torch.Tensor:
    if isinstance(num_trajectories, bool) or not isinstance(num_trajectories, int) \
            or num_trajectories <= 0:
        raise MDPValidationError("num_trajectories", "must be a positive int (running the "
                                 "program forward, trajectories=None)", value=num_trajectories)
    if isinstance(length, (int,)) and not isinstance(length, bool):
        lengths = torch.full((num_trajectories,), length, dtype=torch.long)
    elif length is None:
        raise MDPValidationError("length", "is required when trajectories is None")
    else:
        lengths = torch.as_tensor(length, dtype=torch.long).reshape(-1)
        if lengths.shape[0] != num_trajectories:
            raise MDPValidationError("length", f"expected an int or {num_trajectories} "
                                     "lengths", value=tuple(lengths.shape))
    bad = lengths <= 0
    if bad.any():
        n = int(bad.nonzero()[0, 0])
        raise MDPValidationError("length", "must be positive", n, int(lengths[n]))
    if mdp.horizon is not None and int(lengths.max()) > mdp.horizon:
        n = int(lengths.argmax())
        raise MDPValidationError("length", f"longer than the horizon {mdp.horizon}", n,
                                 int(lengths[n]))
    return torch.arange(int(lengths.max()))[None, :] < lengths[:, None]


# ---------------------------------------------------------------------- the program
@dataclass(frozen=True, eq=False)
class DenseChain:
    """The pair-HMM in the dense form Pyro's enumeration and ``DiscreteHMM`` need.

    Tensors may carry leading batch dimensions (``[B, 1, ...]``, lined up with plates to
    the left of the demonstrations plate; :mod:`rimeo_ppl.inference.mcmc` batches posterior
    samples this way).

    Attributes:
        log_initial: ``[..., P]``.
        log_transition: ``[..., T - 1, P, P]`` (step ``t`` to ``t + 1``).
        log_emission: ``[..., N, T, P]`` per-step observation factors (0 on padded steps),
            or ``None`` for a forward run.
        log_matrix: ``[..., P, P]`` the observation model's matrix (forward runs), or
            ``None``.
    """

    log_initial: torch.Tensor
    log_transition: torch.Tensor
    log_emission: torch.Tensor | None
    log_matrix: torch.Tensor | None = None


def dense_chain(hmm: PairHMM, num_steps: int, batch: ObservedBatch | None = None
                ) -> DenseChain:
    """:class:`DenseChain` of ``hmm`` over ``num_steps`` (``O(T P^2)``)."""
    log_initial, log_transition = hmm.dense(num_steps)
    if batch is None:
        if not hmm.obs_model.generative:
            raise MDPValidationError("trajectories", "an unnormalized observation model cannot "
                                     "generate observations")
        return DenseChain(log_initial, log_transition, None,
                          hmm.obs_model.log_matrix(hmm.mdp))
    emission = emission_log_probs(hmm, batch).movedim(-1, -3)  # [..., N, T, P]
    return DenseChain(log_initial, log_transition, emission)


def _sample_latents(mdp: TabularMDP, spec: _Spec) -> tuple[PairHMM, ObservationModel]:
    """``reliability`` and ``theta`` sites, then the pair-HMM of (mdp, pi_theta, O_p)."""
    # Samples are cast to the MDP's dtype (float64), whatever the prior's parameters.
    if isinstance(spec.reliability, Distribution):
        p = pyro.sample("reliability", spec.reliability).to(mdp.dtype)
    else:
        p = spec.reliability
    if isinstance(spec.theta, Distribution):
        policy = soft_policy(mdp, pyro.sample("theta", spec.theta).to(mdp.dtype))
    else:
        policy = spec.policy if spec.policy is not None else soft_policy(mdp, spec.theta)
    obs_model = spec.factory(p)
    return pair_hmm(mdp, policy, obs_model), obs_model


def ground_truth_model(chain: DenseChain, mask: torch.Tensor, observed: bool = True) -> None:
    """The ground-truth chain and its observations (Eqs. 2, 3).

    Sites ``g_t`` (enumerable, ``infer={"enumerate": "parallel"}``) inside
    ``pyro.plate("demonstrations", N, dim=-1)`` and ``pyro.markov`` over time; the
    observations are factors ``o_t`` (``observed``, from ``chain.log_emission``) or
    ``Categorical`` sample sites ``o_t`` drawn from ``chain.log_matrix``.

    Padded steps: their factor is 0 (or the draw is masked out); ``g_t`` is *not* masked,
    the chain runs on through the padding.  That is exact (transition rows sum to one),
    and it is needed: Pyro's ``TraceEinsumEvaluator`` (NUTS with enumeration) sums a
    masked enumerated site over its ``P`` values, adding ``log P`` per padded step
    (checked in tests/models/test_program.py).
    """
    N, T = mask.shape
    with pyro.plate("demonstrations", N, dim=-1):
        g = None
        for t in pyro.markov(range(T)):
            logits = chain.log_initial if t == 0 else \
                Vindex(chain.log_transition[..., t - 1, :, :])[..., g, :]
            g = pyro.sample(f"g_{t}", dist.Categorical(logits=logits),
                            infer={"enumerate": "parallel"})
            if observed:
                factor = Vindex(chain.log_emission[..., t, :])[..., g]
                pyro.factor(f"o_{t}", torch.where(mask[:, t], factor, 0.0))
            else:
                with poutine.mask(mask=mask[:, t]):
                    pyro.sample(f"o_{t}",
                                dist.Categorical(logits=Vindex(chain.log_matrix)[..., g, :]))


def rimeo_model(mdp: TabularMDP, trajectories=None, *, theta, reliability=None,
                policy: torch.Tensor | None = None,
                obs_model_factory: ObsModelFactory | None = None, normalized: bool = True,
                num_trajectories: int | None = None,
                length: int | Sequence[int] | None = None,
                obs_model: LearnableObservation | None = None) -> None:
    """The RIMEO program with explicit (enumerable) ground truth ``g_t``.

    Conditioned on data (``trajectories`` given) it is the likelihood
    ``P(xi_o) = sum_{xi_g} P(xi_o | xi_g) P(xi_g; theta)`` of Eqs. 3-4 with ``P(o | g)``
    from Eq. 6; run forward (``trajectories=None``) it generates ``num_trajectories``
    demonstrations of ``length`` steps.

    Args:
        mdp: the expert's MDP (with ``obs_features`` for the default observation model).
        trajectories: an :class:`~rimeo_ppl.data.ObservedBatch`, a list of
            (noisy) trajectories, or ``None`` to run forward.
        theta: reward weights: a tensor ``[K]`` (fixed, no sample site; the RIMEO
            setting, theta from the previous session) or a distribution with event shape
            ``[K]`` (site ``"theta"``: full Bayesian IRL, e.g.
            :func:`default_theta_prior`).  The policy is ``soft_policy(mdp, theta)``
            (differentiable in theta on dense MDPs).
        reliability: ``p_j = P(psi_j)``: ``None`` for the default prior
            :func:`default_reliability_prior` (``Beta(2, 1)`` per feature), any
            distribution with batch shape ``()``, event shape ``[M]`` and support in
            ``[0, 1]^M`` (site ``"reliability"``), or a fixed tensor ``[M]`` (no site).
        policy: optional precomputed ``soft_policy(mdp, theta)`` for a fixed theta, to
            skip re-planning at every call (NUTS calls the model thousands of times).
        obs_model_factory: ``reliability -> ObservationModel`` (default
            ``FeatureNoise(mdp.obs_features, reliability, normalized)``).
        normalized: Eq. 6 reading of the default factory (see
            :mod:`rimeo_ppl.models.observation`); ``False`` only for conditioning.
        num_trajectories, length: size of the forward run (``length``: an int or one
            length per trajectory); only with ``trajectories=None``.
        obs_model: any :class:`~rimeo_ppl.models.families.LearnableObservation` (instead
            of the factory): ``reliability`` is then the value or prior of its
            ``parameter_vector()`` (default: the model's own parameters, fixed), and the
            model is ``obs_model.with_parameter_vector(reliability)``.

    Sites: ``reliability``, ``theta`` (when latent), ``g_t`` (pair index of the ground
    truth at step ``t``), ``o_t`` (observed pair index; observed when conditioned).  Use
    ``max_plate_nesting=1``.
    """
    spec = _resolve(mdp, reliability, theta, policy, obs_model_factory, normalized, obs_model)
    if trajectories is not None:
        if num_trajectories is not None or length is not None:
            raise MDPValidationError("num_trajectories/length", "only for a forward run "
                                     "(trajectories=None)", value=(num_trajectories, length))
        obs = resolve_observed(mdp, trajectories)
        mask = obs.mask
    else:
        obs, mask = None, _forward_mask(mdp, num_trajectories, length)
    hmm, _ = _sample_latents(mdp, spec)
    ground_truth_model(dense_chain(hmm, mask.shape[1], obs), mask, observed=obs is not None)


def discrete_hmm(chain: DenseChain, mask: torch.Tensor) -> tuple[dist.DiscreteHMM,
                                                                torch.Tensor]:
    """The pair-HMM likelihood as a ``pyro.distributions.DiscreteHMM``.

    Returns the distribution (batch shape ``[N]``, event shape ``[T]``) and the value to
    score: an empty ``[N, T, 0]`` tensor, the observation factors being held by a ``Unit``
    observation distribution (0 on padded steps).  ``dist.log_prob(value)`` is
    ``log P(xi_o)`` per demonstration.  Initial-state convention: see the module docs; the
    first of the ``T`` transition matrices repeats ``log P(g_0)`` on every row.
    """
    N, T = mask.shape
    P = chain.log_initial.shape[-1]
    first = chain.log_initial.unsqueeze(-2).expand(*chain.log_initial.shape[:-1], P, P)
    transition_logits = torch.cat([first.unsqueeze(-3), chain.log_transition[..., :T - 1, :, :]],
                                  dim=-3)
    initial_logits = chain.log_initial.new_zeros(P)
    obs_dist = dist.Unit(chain.log_emission.masked_fill(~mask.unsqueeze(-1), 0.0))
    value = chain.log_emission.new_empty(N, T, 0)
    return dist.DiscreteHMM(initial_logits, transition_logits, obs_dist), value


def rimeo_marginal_model(mdp: TabularMDP, trajectories, *, theta, reliability=None,
                         policy: torch.Tensor | None = None,
                         obs_model_factory: ObsModelFactory | None = None,
                         normalized: bool = True,
                         obs_model: LearnableObservation | None = None) -> None:
    """The RIMEO program with the ground truth marginalized by ``DiscreteHMM``.

    Same arguments and continuous sites as :func:`rimeo_model` (conditioned only); the
    observations are one site ``"observations"`` (``pyro.factor`` for an unnormalized
    kernel) inside ``pyro.plate("demonstrations", N)``.  No discrete latent sites, so
    NUTS runs on it without enumeration.
    """
    spec = _resolve(mdp, reliability, theta, policy, obs_model_factory, normalized, obs_model)
    if trajectories is None:
        raise MDPValidationError("trajectories", "rimeo_marginal_model needs observations; use "
                                 "rimeo_model or prior_predictive to run forward")
    obs = resolve_observed(mdp, trajectories)
    hmm, _ = _sample_latents(mdp, spec)
    hmm_dist, value = discrete_hmm(dense_chain(hmm, obs.max_length, obs), obs.mask)
    with pyro.plate("demonstrations", obs.num_trajectories, dim=-1):
        pyro.factor("observations", hmm_dist.log_prob(value))


# ---------------------------------------------------------------------- forward runs
@dataclass(frozen=True)
class PriorPredictive:
    """One forward run of :func:`rimeo_model`: a simulated session.

    Attributes:
        observed: the noisy demonstrations; ``confidence`` is the Eq. 6 kernel
            ``k(o_t, g_t)`` of the observed pair against the (hidden) ground truth.
        ground_truth: the demonstrated trajectories.
        reliability: ``[M]`` the reliability used (sampled from its prior or fixed).
        theta: ``[K]`` the reward weights used.
        observed_pairs, ground_truth_pairs: ``[N, T]`` pair indices (0 where padded).
        mask: ``[N, T]`` bool.
    """

    observed: list[NoisyTrajectory]
    ground_truth: list[Trajectory]
    reliability: torch.Tensor
    theta: torch.Tensor
    observed_pairs: torch.Tensor
    ground_truth_pairs: torch.Tensor
    mask: torch.Tensor


def prior_predictive(mdp: TabularMDP, num_trajectories: int, length: int | Sequence[int], *,
                     theta, reliability=None, policy: torch.Tensor | None = None,
                     obs_model_factory: ObsModelFactory | None = None,
                     seed: Seed = None,
                     obs_model: LearnableObservation | None = None) -> PriorPredictive:
    """Run :func:`rimeo_model` forward: latents from their priors (or fixed), then
    ``num_trajectories`` ground-truth trajectories and their noisy observations.

    ``seed``: all randomness (:mod:`rimeo_ppl.seeding`; the caller's global generators
    are left as they were).  Confidences are the Eq. 6 kernel ``k(o, g)`` (``log_kernel``
    of the observation model when it has one, else ``P(o | g)``), as the authors'
    simulation does.
    """
    kwargs = dict(theta=theta, reliability=reliability, policy=policy,
                  obs_model_factory=obs_model_factory, obs_model=obs_model)
    # Validate before tracing (errors raised inside poutine.trace are re-wrapped).
    spec = _resolve(mdp, reliability, theta, policy, obs_model_factory, True, obs_model)
    mask = _forward_mask(mdp, num_trajectories, length)
    with pyro_random_state(seed):
        tr = poutine.trace(rimeo_model).get_trace(mdp, None, num_trajectories=num_trajectories,
                                                  length=length, **kwargs)
    T = mask.shape[1]
    g = torch.stack([tr.nodes[f"g_{t}"]["value"] for t in range(T)], -1).masked_fill(~mask, 0)
    o = torch.stack([tr.nodes[f"o_{t}"]["value"] for t in range(T)], -1).masked_fill(~mask, 0)
    p = (tr.nodes["reliability"]["value"] if "reliability" in tr.nodes
         else spec.reliability).to(mdp.dtype)
    th = (tr.nodes["theta"]["value"] if "theta" in tr.nodes else spec.theta).to(mdp.dtype)
    obs_model = spec.factory(p.detach())
    log_k = (obs_model.log_kernel(mdp, o) if hasattr(obs_model, "log_kernel")
             else obs_model.log_prob(mdp, o)).detach()  # [N, T, P] over g, O(N T P M)
    conf = log_k.gather(-1, g.unsqueeze(-1)).squeeze(-1).exp()
    s_g, a_g = mdp.valid_pairs[g, 0], mdp.valid_pairs[g, 1]
    s_o, a_o = mdp.valid_pairs[o, 0], mdp.valid_pairs[o, 1]
    lengths = mask.sum(-1).tolist()
    observed = [NoisyTrajectory(s_o[n, :L], a_o[n, :L], conf[n, :L])
                for n, L in enumerate(lengths)]
    truth = [Trajectory(s_g[n, :L], a_g[n, :L]) for n, L in enumerate(lengths)]
    return PriorPredictive(observed, truth, p.detach(), th.detach(), o, g, mask)
