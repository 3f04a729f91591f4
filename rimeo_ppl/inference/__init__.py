"""Inference: the exact ground-truth posterior, the observation-model steps, Pyro MCMC.

* :mod:`~rimeo_ppl.inference.forward_backward` -- filter, smoother, FFBS on the pair-HMM;
* :mod:`~rimeo_ppl.inference.posterior` -- the posterior of a batch, Eq. 9, chunked
  statistics;
* :mod:`~rimeo_ppl.inference.ohat` -- Eq. 7 statistics and the ``(o, g-hat)`` table;
* :mod:`~rimeo_ppl.inference.maxent_step` -- the MaxEnt observation step (Eq. 8);
* :mod:`~rimeo_ppl.inference.counts` -- RIFOM frequencies and the Beta statistics;
* :mod:`~rimeo_ppl.inference.mcmc` -- Pyro NUTS and ``infer_discrete`` (imported lazily).
"""

from .counts import (
    AgreementCounts,
    BetaReliability,
    FeatureFrequencyStats,
    confidence_moments,
    expected_agreement_counts,
)
from .forward_backward import (
    FilterResult,
    GroundTruthSamples,
    SmootherResult,
    backward_smoother,
    ffbs_sample,
    forward_filter,
)
from .maxent_step import (
    ObservationConstraints,
    ObservationStepResult,
    maxent_observation_step,
)
from .ohat import ConfidenceStats, ConstraintTable
from .posterior import (
    FeatureExpectations,
    GroundTruthPosterior,
    ground_truth_posterior,
    log_likelihood,
    posterior_from_hmm,
    posterior_statistics,
)

__all__ = [
    "AgreementCounts",
    "BetaReliability",
    "ConfidenceStats",
    "ConstraintTable",
    "FeatureExpectations",
    "FeatureFrequencyStats",
    "FilterResult",
    "GroundTruthPosterior",
    "GroundTruthSamples",
    "MCMCResult",
    "ObservationConstraints",
    "ObservationStepResult",
    "SmootherResult",
    "backward_smoother",
    "confidence_moments",
    "draw_ground_truth",
    "expected_agreement_counts",
    "ffbs_sample",
    "forward_filter",
    "ground_truth_posterior",
    "log_likelihood",
    "maxent_observation_step",
    "posterior_from_hmm",
    "posterior_statistics",
    "run_mcmc",
]

_LAZY = {"MCMCResult", "draw_ground_truth", "run_mcmc"}


def __getattr__(name):  # Pyro's MCMC machinery is imported on first use
    if name in _LAZY:
        from . import mcmc

        return getattr(mcmc, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
