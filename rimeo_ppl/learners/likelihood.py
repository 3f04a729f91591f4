"""Robust MLIRL: theta and P* by EM on the marginal likelihood of the noisy observations.

``theta`` and ``P*`` maximize ``log P(xi_o | theta, P*) = log sum_{xi_g} P(xi_g | theta)
prod_t O(o_t | g_t)`` -- the likelihood the Pyro program states
(:func:`~rimeo_ppl.models.program.rimeo_marginal_model`), with the confidences as
evidence like the other robust learners -- plus a Gaussian prior (ridge) on ``theta`` and
a Beta prior on ``P*`` (the initial ``P*`` as pseudo-steps).  Each session runs
``em_iterations`` passes of (:mod:`rimeo_ppl.inference.em`):

1. **E-step**: the exact forward-backward under ``(theta, P*)`` on this session's data
   gives its :class:`~rimeo_ppl.inference.em.EMStatistics` (expected time-indexed counts
   ``E[n_t(s, a)]``, expected agreements, confidence moments).
2. **Blend** with the statistics of the past sessions (online EM):
   ``s_{1:i} = (1 - rho_i) s_{1:i-1} + rho_i s_i``, ``rho_i = (N_i / N_{1:i})^kappa``;
   ``kappa = 1`` (default) is the exact average of every session's stored statistics,
   ``kappa < 1`` forgets the statistics of early sessions (computed under a poorer model)
   faster.
3. **M-step theta**: MLIRL on the blended expected counts
   (:func:`~rimeo_ppl.irl.mlirl_fit`), warm-started.
4. **M-step P***: the exact maximizer of the expected complete-data log-likelihood
   (:func:`~rimeo_ppl.inference.em.reliability_m_step`), or RIMEO's MaxEnt step (Eq. 8)
   on the ``(o, g-hat)`` combinations with ``g-hat`` the E-step's per-step MAP
   (``obs_step="maxent"``).
5. **M-step of the confidence scale** ``s`` (``learn_scale``): its maximum-likelihood
   value, at least ``min_scale``.

The state is fixed-size (the blended statistics, ``theta``, ``P*``), plus RIMEO's
``(o, g-hat)`` table with ``obs_step="maxent"``; ``docs/DESIGN.md`` (issue 10) has the
reasoning and the measured effect of the choices.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import ClassVar

import torch

from ..data import (
    DataValidationError,
    ObservedBatch,
    Trajectory,
    observed_batch,
    trajectory_list,
)
from ..errors import LearnerOptionError, LearnerStateError, RimeoError
from ..inference.em import (
    EMStatistics,
    confidence_scale_m_step,
    e_step,
    e_step_and_map_pairs,
    expected_counts,
    reliability_m_step,
)
from ..inference.evidence import log_evidence
from ..inference.maxent_step import ObservationConstraints, maxent_observation_step
from ..inference.ohat import ConstraintTable
from ..inference.posterior import log_likelihood, posterior_statistics
from ..inference.statistic import check_array
from ..irl import mlirl_fit
from ..models.families import (
    FAMILIES,
    CalibratedConfidence,
    Eq6,
    LearnableObservation,
    family_from_name,
)
from ..models.observation import ConfidenceEvidence, FeatureNoise, ObservationModel
from ..models.pair_hmm import PairHMM, pair_hmm
from ..planning import soft_policy
from ..threads import run_with_threads
from . import options as opt
from .baselines import KnownObservationMixin
from .robust import RobustIncrementalLearner
from .state import FamilyMLState, LikelihoodState, count_rows

__all__ = ["OracleMLIRL", "RobustMLIRL"]

#: Options of the feature-matching robust learners that rimeo-ml does not have.
_NOT_USED = ("sampler", "num_samples", "nuts_concentration", "irl_l2", "irl_tol",
             "irl_max_iter")

#: ``confidence_model`` choices of rimeo-ml.
CONFIDENCE_MODELS = ("kernel", "calibrated", "none")

def _obs_model_option() -> opt.Check:
    """``obs_model`` of rimeo-ml: a family name, or the saved description of an instance
    (the instance itself is turned into it by ``__init__``)."""

    def check(value, name, mdp):
        if value is None or (isinstance(value, str) and value in FAMILIES):
            return value
        if isinstance(value, dict) and isinstance(value.get("class"), str):
            return value
        raise LearnerOptionError(name, f"expected one of {sorted(FAMILIES)} or a "
                                 "LearnableObservation / FeatureNoise instance",
                                 value=type(value).__name__ if not isinstance(
                                     value, str) else value)

    check.doc = " | ".join(repr(f) for f in FAMILIES) + " | LearnableObservation"
    return check


def as_learnable(model) -> LearnableObservation:
    """A learnable family for an ``obs_model=`` instance (a :class:`FeatureNoise` becomes
    :class:`~rimeo_ppl.models.families.Eq6`)."""
    if isinstance(model, LearnableObservation):
        return model
    if isinstance(model, FeatureNoise):
        return Eq6.from_feature_noise(model)
    raise LearnerOptionError("obs_model", "rimeo-ml learns a LearnableObservation (or a "
                             "FeatureNoise); this model has no statistics or M-step",
                             value=type(model).__name__)


#: The default ``prior_strength``: pseudo-steps at the initial parameters.
DEFAULT_STRENGTH = 10.0


class RobustMLIRL(RobustIncrementalLearner):
    """``rimeo-ml``: robust MLIRL with a learned Eq. 6 observation model (module docs).

    Besides ``init_reliability``, ``normalized``, ``horizon``, ``confidence_scale`` and
    ``threads`` as in :class:`~rimeo_ppl.learners.robust.RobustIncrementalLearner`:

    Options:
        em_iterations: E/M passes per session (default 1: online EM).
        step_exponent: ``kappa`` of the online-EM weight (default 1: exact average).
        obs_step: ``"likelihood"`` (default: the exact M-step) or ``"maxent"`` (Eq. 8).
        prior_strength: ``c``: the prior ``Beta(1 + c p0_j, 1 + c (1 - p0_j))`` on each
            ``p_j``, ``p0 = init_reliability`` (0: uniform, maximum likelihood); a family
            other than Eq. 6: its ``default_prior(mdp, c)``.  Default ``None``: ``c = 10``
            pseudo-steps at the initial parameters, and, for a family other than Eq. 6,
            uniform once ``calibrate`` has given labelled steps (they stand in for the
            guess; ``docs/results.md``, issue 19).
        learn_scale, min_scale: learn the confidence scale (default True), at least
            ``min_scale`` (default 0.05); ``confidence_scale`` is its initial value.
        l2: the ridge ``(l2 / 2) |theta|^2`` on the whole data (a Gaussian prior; MLIRL's
            ``l2`` is per trajectory, ``N`` times stronger after ``N`` trajectories).
        tol, max_iter: gradient tolerance and L-BFGS iterations of the theta M-step.
        obs_options: keyword arguments of ``maxent_observation_step``
            (``obs_step="maxent"``).
        obs_model: the observation family learned by EM: ``"eq6"`` (default), ``"asymmetric"``
            (:mod:`rimeo_ppl.models.families`), or an instance of a
            :class:`~rimeo_ppl.models.families.LearnableObservation` (its parameters are the
            initial ones; pass the same instance to ``load``).
        confidence_model: how a confidence score is evidence: ``"kernel"`` (a noisy reading of
            the Eq. 6 kernel, ``confidence_scale``; Eq. 6 only), ``"calibrated"`` (the score's
            distribution given a right or wrong observation, learned:
            :class:`~rimeo_ppl.models.families.CalibratedConfidence`) or ``"none"``; default
            ``None``: ``"kernel"`` for ``"eq6"``, else ``"none"``.
    """

    method = "rimeo-ml"
    _options = {**{k: v for k, v in RobustIncrementalLearner._options.items()
                   if k not in _NOT_USED},
                "em_iterations": 1, "step_exponent": 1.0, "obs_step": "likelihood",
                "prior_strength": None, "learn_scale": True, "min_scale": 0.05, "l2": 0.05,
                "tol": 1e-7, "max_iter": 100,
                "obs_options": {"max_iter": 100, "max_rounds": 5, "max_escapes": 0},
                "obs_model": "eq6", "confidence_model": None}
    _option_checks: ClassVar[dict[str, opt.Check]] = {
        "obs_model": _obs_model_option(),
        "confidence_model": opt.optional(opt.choice(*CONFIDENCE_MODELS)),
        "em_iterations": opt.integer(1, 10_000),
        "step_exponent": opt.real(0.5, 1.0),
        "obs_step": opt.choice("likelihood", "maxent"),
        "prior_strength": opt.optional(opt.real(0.0)),
        "learn_scale": opt.boolean(),
        "min_scale": opt.real(0.0, low_open=True),
        "l2": opt.real(0.0), "tol": opt.real(0.0, low_open=True),
        "max_iter": opt.integer(1),
        "obs_options": opt.keyword_options(maxent_observation_step,
                                           exclude=("constraints", "init", "objective")),
    }

    #: Whether the M-step updates ``P*`` (the oracle keeps the true one).
    learns_reliability: ClassVar[bool] = True

    def __init__(self, mdp, *, seed: int = 0, **options):
        model = options.get("obs_model")
        self._given: LearnableObservation | None = None
        if isinstance(model, ObservationModel):
            self._given = as_learnable(model)
            options["obs_model"] = self._given.describe()
        elif isinstance(model, dict):
            raise LearnerOptionError("obs_model", "a model instance cannot be rebuilt from its "
                                     "saved description: pass the same obs_model=... (to "
                                     "load: IncrementalLearner.load(path, mdp, obs_model=...))",
                                     value=model.get("class"))
        super().__init__(mdp, seed=seed, **options)
        name, conf = self.options.get("obs_model"), self.confidence_model
        if conf == "kernel" and (self._given is not None or name not in (None, "eq6")):
            raise LearnerOptionError("confidence_model", "the kernel reading of a score is "
                                     "defined for the Eq. 6 family only; use 'calibrated' or "
                                     "'none'", value=conf)
        if self.family_path and self.options.get("obs_step", "likelihood") != "likelihood":
            raise LearnerOptionError("obs_step", "the MaxEnt step (Eq. 8) learns Eq. 6 with "
                                     "kernel scores only", value=self.options["obs_step"])
        if self.family_path and not self.learns_reliability:
            raise LearnerOptionError("confidence_model", "the oracle reads scores as the "
                                     "kernel or not at all", value=conf)

    @property
    def confidence_model(self) -> str:
        """The confidence reading in use: ``"kernel"``, ``"calibrated"`` or ``"none"``."""
        conf = self.options.get("confidence_model")
        if conf is None:
            eq6 = self.__dict__.get("_given") is None and self.options.get(
                "obs_model") in (None, "eq6")
            conf = "kernel" if eq6 else "none"
        return conf

    @property
    def family_path(self) -> bool:
        """Whether sessions learn a :class:`LearnableObservation` (any family, or
        calibrated scores) rather than the Eq. 6 reliabilities with kernel scores."""
        if self.__dict__.get("_known") is not None:  # an oracle's fixed model
            return False
        legacy = (self.__dict__.get("_given") is None
                  and self.options.get("obs_model") in (None, "eq6")
                  and self.confidence_model in ("kernel", "none"))
        return not legacy

    def family(self) -> LearnableObservation:
        """The observation family at its initial parameters (the template of the state's
        ``obs_parameters``)."""
        fam = self.__dict__.get("_family_template")
        if fam is None:
            if self.__dict__.get("_given") is not None:
                fam = self._given
            else:
                init = torch.as_tensor(self.options["init_reliability"], dtype=self.mdp.dtype)
                init = init.expand(self.mdp.num_obs_features).clone()
                fam = family_from_name(self.options.get("obs_model") or "eq6", self.mdp, init,
                                       self.options["normalized"],
                                       self.options.get("normalizer", "exact"))
            if self.confidence_model == "calibrated":
                fam = CalibratedConfidence(fam)
            self._family_template = fam
        return fam

    def current_model(self, state=None) -> LearnableObservation:
        """The learned observation model of ``state`` (default: the learner's)."""
        state = self.state if state is None else state
        return self.family().with_parameter_vector(
            state.obs_parameters if self.family_path else state.reliability)

    def _strength(self, state=None) -> float:
        """``prior_strength``, or its default rule (options docs)."""
        c = self.options["prior_strength"]
        if c is not None:
            return float(c)
        if state is None or float(state.labelled_steps) <= 0:
            return DEFAULT_STRENGTH
        fam = self.family()
        fam = fam.base if isinstance(fam, CalibratedConfidence) else fam
        return DEFAULT_STRENGTH if isinstance(fam, Eq6) else 0.0

    def _obs_prior(self, state):
        return self.family().default_prior(self.mdp, self._strength(state))

    # ------------------------------------------------------------ state
    def initial_state(self) -> LikelihoodState | FamilyMLState:
        base = self._robust_state()
        for name in ("feature_expectations", "conf"):
            del base[name]
        fam, mdp = self.family(), self.mdp
        M, (S, A), dtype = mdp.num_obs_features, (mdp.num_states, mdp.num_actions), mdp.dtype
        base.update(labelled_statistics=fam.zero_statistics(mdp),
                    labelled_steps=torch.zeros((), dtype=dtype))
        counts = torch.zeros(count_rows(mdp, base["horizon"]), S, A, dtype=dtype)
        if self.family_path:
            summary = fam.reliability_summary()
            if summary is not None:
                base["reliability"] = summary.detach().clamp(0.0, 1.0).clone()
            return FamilyMLState(**base, counts=counts, obs_statistics=fam.zero_statistics(mdp),
                                 obs_parameters=fam.parameter_vector().detach().to(dtype).clone())
        z = torch.zeros((), dtype=dtype)
        em = EMStatistics(counts, torch.zeros(M, dtype=dtype), torch.zeros(M, dtype=dtype),
                          torch.zeros(2 * M, 2 * M, dtype=dtype),
                          torch.zeros(2 * M, dtype=dtype), z, z.clone(), z.clone())
        scale = torch.tensor(float(self.options["confidence_scale"] or 0.0), dtype=dtype)
        return LikelihoodState(**base, em=em, scale=scale,
                               constraint=ConstraintTable.empty(mdp.num_pairs))

    _calibrated = ("labelled_statistics", "labelled_steps", "reliability", "obs_parameters")

    def check_state(self, state) -> None:
        """As for every learner, and the family's statistics (its ``check_statistics``,
        else their size) and parameters (a vector the family accepts)."""
        super().check_state(state)
        ref, fam = self.initial_state(), self.family()
        if hasattr(ref, "obs_parameters"):
            value = state.obs_parameters  # a sparse family's grow with the data
            fixed = torch.is_tensor(ref.obs_statistics)
            check_array("state/obs_parameters", value, tuple(
                ref.obs_parameters.shape if fixed else value.shape[:1]) or (-1,))
            try:
                fam.with_parameter_vector(value)
            except (RimeoError, ValueError, RuntimeError, IndexError) as exc:
                raise LearnerStateError(f"state/obs_parameters: not parameters of "
                                        f"{type(fam).__name__} ({exc})",
                                        field="state/obs_parameters") from None
        for name in ("obs_statistics", "labelled_statistics"):
            if not hasattr(ref, name):
                continue
            value, where = getattr(state, name), f"state/{name}"
            if hasattr(fam, "check_statistics"):
                try:
                    fam.check_statistics(self.mdp, value)
                except RimeoError as exc:
                    raise LearnerStateError(f"{where}: {exc}", field=where) from None
            elif torch.is_tensor(getattr(ref, name)):
                check_array(where, value, tuple(getattr(ref, name).shape))

    def _prior(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``P*_0`` as ``c`` pseudo-steps: ``Beta(1 + c p0_j, 1 + c (1 - p0_j))``."""
        c = self._strength()
        p0 = torch.as_tensor(self.options["init_reliability"], dtype=self.mdp.dtype)
        p0 = p0.expand(self.mdp.num_obs_features)
        return 1.0 + c * p0, 1.0 + c * (1.0 - p0)

    def _scale(self, state) -> float | None:
        """The confidence evidence's current scale (``None``: no evidence)."""
        if self.options["confidence_scale"] is None or getattr(self, "_known", None) is not None \
                or self.confidence_model == "none":
            return None  # no evidence, or a confusion matrix (no kernel to read)
        return float(state.scale)

    def pair_hmm(self, policy: torch.Tensor, reliability: torch.Tensor, state,
                 evidence: bool = True) -> PairHMM:
        """As the other robust learners, with the state's (learned) confidence scale."""
        model = self.observation_model(reliability, evidence=False)
        scale = self._scale(state)
        if evidence and scale is not None and isinstance(model, FeatureNoise):
            model = ConfidenceEvidence(model, scale)
        return pair_hmm(self.planning_mdp(state), policy, model)

    # ------------------------------------------------------------ session
    def _session(self, batch: ObservedBatch, trajectories: Sequence[Trajectory],
                 state, generator: torch.Generator):
        if self.family_path:
            return self._family_session(batch, state)
        opts = self.options
        state, mdp = self.fix_horizon(batch, state)
        rows, past = state.count_rows(self.mdp), state.em
        if past.counts.shape[0] != rows:  # first session: the horizon is now known
            past = replace(past, counts=torch.zeros(rows, *past.counts.shape[1:],
                                                    dtype=mdp.dtype))
        N, n_old = batch.num_trajectories, state.num_trajectories
        n = n_old + N
        weight = (N / n) ** opts["step_exponent"]
        theta, rel = state.theta, state.reliability
        trace, table, fit = [], None, None
        for _ in range(opts["em_iterations"]):
            # 1. E-step under (theta, P*).
            hmm = self.pair_hmm(soft_policy(mdp, theta), rel, state)
            scored = self._scale(state) is not None
            if self.learns_reliability and opts["obs_step"] == "maxent":  # g-hat too
                session, g_hat = e_step_and_map_pairs(hmm, batch, self._psi, rows,
                                                      confidences=scored)
            else:
                session, g_hat = e_step(hmm, batch, self._psi, rows, confidences=scored), None
            trace.append(float(session.log_likelihood))
            # 2. Blend with the past sessions' statistics (online EM).
            stats = past.blend(session, weight)
            # 3. M-step theta: MLIRL on the expected counts.
            fit = mlirl_fit(mdp, stats.counts, init=theta, l2=opts["l2"] / n, tol=opts["tol"],
                            max_iter=opts["max_iter"])
            theta = fit.theta
            # 4. M-step P*.
            if self.learns_reliability:
                rel, table = self._reliability_step(stats, n, g_hat, batch, state, rel)
            # 5. M-step of the confidence scale.
            if opts["learn_scale"] and self._scale(state) is not None:
                scale = confidence_scale_m_step(stats, rel.clamp(self.CLIP, 1 - self.CLIP),
                                                floor=opts["min_scale"])
                if scale is not None:
                    state = replace(state, scale=torch.tensor(scale, dtype=mdp.dtype))
        policy = soft_policy(mdp, theta)  # of theta^i: reported, and Lemma 1's likelihood
        ll = log_likelihood(self.pair_hmm(policy, rel, state, evidence=False), batch)
        new_state = replace(state, num_trajectories=n, theta=theta, reliability=rel, em=stats,
                            constraint=state.constraint if table is None else table)
        diagnostics = {"em_log_likelihood": trace, "confidence_scale": self._scale(state),
                       "mlirl_grad_norm": fit.grad_norm, "mlirl_iterations": fit.iterations,
                       "mlirl_converged": fit.converged}
        return new_state, {"theta": theta, "policy": self.reported_policy(policy),
                           "reliability": rel, "log_likelihood": float(ll.mean()),
                           "diagnostics": diagnostics}

    def _reliability_step(self, stats: EMStatistics, n: int, g_hat: torch.Tensor,
                          batch: ObservedBatch, state, rel: torch.Tensor):
        """The M-step of ``P*``: the new reliability and RIMEO's updated table (or None)."""
        opts = self.options
        if opts["obs_step"] == "likelihood":
            if float(state.labelled_steps) > 0:
                return self._labelled_reliability_step(stats, n, state, rel), None
            new = reliability_m_step(stats, self._psi, self.mdp.valid_pairs, rel,
                                     num_trajectories=n, normalized=opts["normalized"],
                                     approx=opts["normalizer"] == "approx",
                                     confidence_scale=self._scale(state),
                                     prior=self._prior(), clip=self.CLIP)
            return new, None
        # Eq. 8 on the (o, g-hat) combinations, g-hat the E-step's per-step MAP (the same
        # forward-backward).
        table = state.constraint.add(batch, g_hat)
        if table.keys.numel() == 0:  # no confidence score yet: keep P*
            return rel, table
        cons = ObservationConstraints.from_pairs(self._psi, table.observed, table.ground_truth,
                                                 table.mean_confidence(), table.counts)
        res = maxent_observation_step(cons, init=rel, **opts["obs_options"])
        return res.reliability, table

    def _labelled_reliability_step(self, stats: EMStatistics, n: int, state,
                                   rel: torch.Tensor) -> torch.Tensor:
        """The Eq. 6 M-step on ``n`` trajectories' statistics plus the labelled steps'
        complete-data agreements and visits (their scores are not used by the kernel
        reading)."""
        M, P = self.mdp.num_obs_features, self.mdp.num_pairs
        agree, disagree, visits = state.labelled_statistics.split([M, M, P])
        pairs = self.mdp.valid_pairs
        counts = stats.counts * n if stats.counts.shape[0] else stats.counts.new_zeros(
            1, self.mdp.num_states, self.mdp.num_actions)
        counts = counts.clone()
        counts[0, pairs[:, 0], pairs[:, 1]] += visits
        total = EMStatistics(counts, n * stats.agree + agree, n * stats.disagree + disagree,
                             n * stats.conf_quadratic, n * stats.conf_linear,
                             n * stats.conf_square, n * stats.conf_steps,
                             stats.log_likelihood)
        return reliability_m_step(total, self._psi, pairs, rel, num_trajectories=1.0,
                                  normalized=self.options["normalized"],
                                  approx=self.options.get("normalizer") == "approx",
                                  confidence_scale=self._scale(state), prior=self._prior(),
                                  clip=self.CLIP)

    def _family_session(self, batch: ObservedBatch, state: FamilyMLState):
        """A session of EM on any :class:`LearnableObservation`: one forward-backward per
        iteration gives the expected counts (theta's M-step) and the family's statistics
        (its M-step), blended with the past sessions' like :class:`EMStatistics`."""
        opts = self.options
        state, mdp = self.fix_horizon(batch, state)
        rows, past_counts = state.count_rows(self.mdp), state.counts
        if past_counts.shape[0] != rows:
            past_counts = torch.zeros(rows, *past_counts.shape[1:], dtype=mdp.dtype)
        N, n_old = batch.num_trajectories, state.num_trajectories
        n = n_old + N
        weight = (N / n) ** opts["step_exponent"]
        theta, model, prior = state.theta, self.current_model(state), self._obs_prior(state)
        S, A = mdp.num_states, mdp.num_actions
        trace, fit = [], None
        for _ in range(opts["em_iterations"]):
            hmm = pair_hmm(mdp, soft_policy(mdp, theta), model)
            chunks = []  # the family's statistics per chunk (a sparse family's are objects)

            def statistics(post, model=model, chunks=chunks):
                chunks.append(model.statistics(self.mdp, post.pair_marginals, post.batch))
                return expected_counts(post, rows).reshape(-1)[None]

            out = posterior_statistics(hmm, batch, {"em": statistics})
            flat = out["em"].sum(0) / N
            trace.append(float(out["log_likelihood"].mean()))
            counts = (1.0 - weight) * past_counts + weight * flat.reshape(rows, S, A)
            obs_stats = (1.0 - weight) * state.obs_statistics + weight * (
                sum(chunks[1:], chunks[0]) / N)
            fit = mlirl_fit(mdp, counts, init=theta, l2=opts["l2"] / n, tol=opts["tol"],
                            max_iter=opts["max_iter"])
            theta = fit.theta
            model = model.m_step(self.mdp, n * obs_stats + state.labelled_statistics,
                                 prior, clip=self.CLIP)
        policy = soft_policy(mdp, theta)
        ll = log_likelihood(pair_hmm(mdp, policy, model), batch)
        summary = model.reliability_summary()
        rel = state.reliability if summary is None else summary.detach().clamp(0.0, 1.0)
        new_state = replace(state, num_trajectories=n, theta=theta, reliability=rel,
                            counts=counts, obs_statistics=obs_stats,
                            obs_parameters=model.parameter_vector().detach().to(mdp.dtype))
        diagnostics = {"em_log_likelihood": trace, "obs_model": repr(model),
                       "mlirl_grad_norm": fit.grad_norm, "mlirl_iterations": fit.iterations,
                       "mlirl_converged": fit.converged}
        return new_state, {"theta": theta, "policy": self.reported_policy(policy),
                           "reliability": None if summary is None else rel,
                           "log_likelihood": float(ll.mean()), "diagnostics": diagnostics}

    def score(self, trajectories: Sequence[Trajectory]) -> float:
        """Held-out marginal log-likelihood per observed step of ``trajectories`` under the
        current theta and observation model (:func:`~rimeo_ppl.inference.evidence.log_evidence`)."""
        batch = self.validate(trajectory_list(trajectories))
        model = self.current_model() if self.family_path else self.observation_model(
            evidence=False)
        return float(log_evidence(self.planning_mdp(), self.planning_policy(), model, batch))

    # ------------------------------------------------------------ labelled steps
    def calibrate(self, noisy: Sequence[Trajectory], truth: Sequence[Trajectory]
                  ) -> LearnableObservation:
        """Labelled steps as complete data for the observation M-step: ``noisy``
        (observed, with or without scores) and ``truth`` (the true pairs) match step by
        step.  Their statistics (one-hot marginals) are added to fixed-size state totals
        used by every later M-step, and one M-step runs now.  Callable before or between
        sessions; returns the updated observation model."""
        noisy = trajectory_list(noisy, "noisy")
        truth = trajectory_list(truth, "truth")
        if not noisy:
            raise DataValidationError("noisy", "no labelled trajectory")
        if len(noisy) != len(truth):
            raise DataValidationError("truth", f"expected {len(noisy)} trajectories like "
                                      "noisy", value=len(truth))
        nb = observed_batch(self.mdp, noisy, "noisy")
        tb = observed_batch(self.mdp, truth, "truth")
        bad = (nb.lengths != tb.lengths).nonzero()
        if bad.numel():
            k = int(bad[0, 0])
            raise DataValidationError(f"truth[{k}]", f"length differs from noisy[{k}] "
                                      f"({int(nb.lengths[k])} steps)",
                                      value=int(tb.lengths[k]))
        new_state, model = run_with_threads(self.options["threads"], self._calibrate, nb,
                                            tb, self.state)
        self.state = new_state.detached()
        return model

    def _calibrate(self, nb: ObservedBatch, tb: ObservedBatch, state):
        model = self.current_model(state)
        labelled = state.labelled_statistics + model.complete_statistics(
            self.mdp, nb, tb.pairs)
        state = replace(state, labelled_statistics=labelled,
                        labelled_steps=state.labelled_steps + float(nb.mask.sum()))
        n = state.num_trajectories
        if self.family_path:
            model = model.m_step(self.mdp, n * state.obs_statistics + labelled,
                                 self._obs_prior(state), clip=self.CLIP)
            summary = model.reliability_summary()
            state = replace(state, obs_parameters=model.parameter_vector().detach().to(
                self.mdp.dtype), reliability=state.reliability if summary is None else
                summary.detach().clamp(0.0, 1.0))
            return state, model
        if not self.learns_reliability:
            return state, model
        stats = state.em
        if n == 0:
            stats = replace(stats, counts=stats.counts.new_zeros(0, *stats.counts.shape[1:]))
        rel = self._labelled_reliability_step(stats, n, state, state.reliability)
        return replace(state, reliability=rel), self.family().with_parameter_vector(rel)


class OracleMLIRL(KnownObservationMixin, RobustMLIRL):
    """``rimeo-ml-oracle``: :class:`RobustMLIRL` with the true, fixed observation model
    (option ``reliability``, the true ``P(psi)`` ``[M]``, or ``obs_model``, as
    :class:`~rimeo_ppl.learners.baselines.RobustI2RL`): the ceiling of the learner."""

    method = "rimeo-ml-oracle"
    learns_reliability = False
    _options = {**{k: v for k, v in RobustMLIRL._options.items()
                   if k not in ("obs_step", "prior_strength", "obs_options")},
                **KnownObservationMixin._known_options}
