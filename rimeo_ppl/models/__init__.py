"""Generative pieces: observation models, the pair-HMM and the Pyro program."""

from .observation import (
    FeatureNoise,
    KnownObservation,
    ObservationModel,
    Perfect,
    feature_agreement,
    feature_kernel_log,
    pair_obs_features,
)
from .pair_hmm import ObservedBatch, PairHMM, observed_batch, pair_hmm

__all__ = [
    "FeatureNoise",
    "KnownObservation",
    "ObservationModel",
    "ObservedBatch",
    "PairHMM",
    "Perfect",
    "feature_agreement",
    "feature_kernel_log",
    "observed_batch",
    "pair_hmm",
    "pair_obs_features",
]
