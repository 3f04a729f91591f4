"""Generative pieces: observation models, the pair-HMM and the Pyro program."""

from .observation import (
    ConfidenceEvidence,
    FeatureNoise,
    KnownObservation,
    ObservationModel,
    Perfect,
    pair_obs_features,
)
from .pair_hmm import PairHMM, pair_hmm

__all__ = [
    "ConfidenceEvidence",
    "FeatureNoise",
    "KnownObservation",
    "ObservationModel",
    "PairHMM",
    "Perfect",
    "pair_hmm",
    "pair_obs_features",
]
