"""Generative pieces: observation models, the pair-HMM, simulated perception and the Pyro
program."""

from .families import (
    AsymmetricFeatureNoise,
    CalibratedConfidence,
    Eq6,
    LearnableObservation,
)
from .observation import (
    ConfidenceEvidence,
    FeatureNoise,
    KnownObservation,
    ObservationModel,
    Perfect,
    pair_obs_features,
)
from .pair_hmm import PairHMM, pair_hmm
from .perception import sample_observations

__all__ = [
    "AsymmetricFeatureNoise",
    "CalibratedConfidence",
    "ConfidenceEvidence",
    "Eq6",
    "FeatureNoise",
    "KnownObservation",
    "LearnableObservation",
    "ObservationModel",
    "PairHMM",
    "Perfect",
    "pair_hmm",
    "pair_obs_features",
    "sample_observations",
]
